"""The drag constants fitted to published sedimentation data at two Reynolds numbers, checked on
data the fit did not see, and what they change in the hindered-settling exponent.

Fit: Richardson & Zaki (1954) runs 16 (Re 6.5) and 4 (Re 38), a and b together (8 rows). Cross-check,
not used in the fit: their run 5 (Re 18), run C (Re 0.08) and the fluidisation of 1 mm ballotini by
water (Re 171). Each row's speed is simulated (the calibration boxes) with the default and the
fitted constants. The exponent n of u / u_t = eps^n over eps = 0.6-0.9 from the model's force
balance, default and fitted, beside Garside & Al-Dibouni's (1977) correlation at each Re.
Also timed: the 4-row fit of a and b to run 4 alone, compilation included.

    python benchmarks/calibration_real_data.py [--out docs/calibration_fits.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from cfddem_jax import exchange  # noqa: E402
from cfddem_jax import calibration as cal  # noqa: E402
from cfddem_jax.correlations import garside_al_dibouni_n  # noqa: E402
from cfddem_jax.drag import DiFelice  # noqa: E402
from cfddem_jax.lab.validation import fit_exponent  # noqa: E402

DATA = os.path.join(os.path.dirname(__file__), "..", "calibrate", "data")
FIT = ("richardson_zaki_1954_run16.csv", "richardson_zaki_1954_run4.csv")
CHECK = ("richardson_zaki_1954_run5.csv", "richardson_zaki_1954_runC.csv", "richardson_zaki_1954_water_ballotini.csv")


def rows_of(names):
    return [r for name in names for r in cal.read_csv(os.path.join(DATA, name))]


def reynolds(r, law) -> float:
    u = exchange.settling_velocity(law, r.radius, r.rho_p, r.rho_f, r.mu, cal.GRAVITY, 1.0)
    return r.rho_f * u * 2 * r.radius / r.mu


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    defaults = {k: getattr(cal.DragConfig(), k) for k in cal.CONSTANTS}
    out = {}

    t0 = time.perf_counter()
    prob = cal.problem(cal.read_csv(os.path.join(DATA, FIT[1])), fit=("a", "b"))
    small = cal.fit(prob)
    out["four_row_fit"] = dict(data=FIT[1], wall_s=time.perf_counter() - t0, params=small.params,
                               params_std=small.params_std, iterations=small.iterations,
                               evaluations=small.evaluations, undetermined=small.undetermined)
    print(f"4-row fit of a, b to {FIT[1]}: {out['four_row_fit']['wall_s']:.0f} s, compile included; "
          f"a = {small.params['a']:.4g} +- {small.params_std['a']:.2g}, b = {small.params['b']:.4g} "
          f"+- {small.params_std['b']:.2g}, undetermined {small.undetermined}", flush=True)

    rows = rows_of(FIT)
    t0 = time.perf_counter()
    prob = cal.problem(rows, fit=("a", "b"))
    result = cal.fit(prob, callback=lambda it, loss, v: print(f"  it {it} loss {loss:.4g} a {v['a']:.4f} "
                                                                f"b {v['b']:.4f}", flush=True))
    wall = time.perf_counter() - t0
    out["fit"] = dict(result.to_json(), data=list(FIT), wall_s=wall,
                      voidage=[r.voidage for r in rows], measured=[r.settling_velocity for r in rows],
                      reynolds=[reynolds(r, DiFelice(**defaults)) for r in rows])
    print(f"fit of a, b to {', '.join(FIT)}: {wall:.0f} s, {result.iterations} iterations; "
          f"a = {result.params['a']:.4f} +- {result.params_std.get('a', 0):.3f}, "
          f"b = {result.params['b']:.4f} +- {result.params_std.get('b', 0):.3f}; consistent {result.consistent}; "
          f"chi2 {result.chi2:.3g} / dof {result.dof}", flush=True)
    for r, u0, u1, unc in zip(rows, result.initial_speeds, result.speeds, result.row_uncertainty):
        print(f"  eps {r.voidage:.2f}  measured {r.settling_velocity:.5g}  default {u0 / r.settling_velocity - 1:+.3f}"
              f"  fitted {u1 / r.settling_velocity - 1:+.3f}  (uncertainty {unc:.3f})")

    check = []
    for name in CHECK:
        data = cal.read_csv(os.path.join(DATA, name))
        before = cal.synthesize(data, defaults)
        after = cal.synthesize(data, result.params)
        errs0 = [b.settling_velocity / d.settling_velocity - 1 for b, d in zip(before, data)]
        errs1 = [a.settling_velocity / d.settling_velocity - 1 for a, d in zip(after, data)]
        re = reynolds(data[0], DiFelice(**defaults))
        check.append(dict(data=name, reynolds=re, voidage=[d.voidage for d in data], default_error=errs0,
                          fitted_error=errs1,
                          uncertainty=[d.settling_velocity_err / d.settling_velocity for d in data]))
        print(f"cross-check {name} (Re {re:.3g}): rms error default {np.sqrt(np.mean(np.square(errs0))):.3f}, "
              f"fitted {np.sqrt(np.mean(np.square(errs1))):.3f}; rows default {np.round(errs0, 3)}, "
              f"fitted {np.round(errs1, 3)}", flush=True)
    out["cross_check"] = check

    # n of each dataset, and of the hindered-settling validation case (cfddem validate), before and after.
    from cfddem_jax import cases

    eps = np.array([0.6, 0.7, 0.8, 0.9])
    cfg = cases.get("hindered-settling")
    case = cal.DataRow(voidage=0.6, settling_velocity=1.0, radius=cfg.particles.radius, rho_p=cfg.particles.rho,
                       rho_f=cfg.fluid.rho, mu=cfg.fluid.mu)
    systems = [(name, cal.read_csv(os.path.join(DATA, name))) for name in FIT + CHECK]
    exponents = []
    for name, data in systems + [("the hindered-settling validation case", [case])]:
        r = data[0]
        ns = {}
        for label, values in (("default", defaults), ("fitted", result.params)):
            law = DiFelice(**{k: values[k] for k in cal.CONSTANTS})
            u = [exchange.settling_velocity(law, r.radius, r.rho_p, r.rho_f, r.mu, cal.GRAVITY, e) for e in (1.0, *eps)]
            ns[label] = fit_exponent(eps, np.array(u[1:]) / u[0])[0]
        re = reynolds(r, DiFelice(**defaults))
        n_data = (float(np.polyfit(np.log(eps), np.log([d.settling_velocity for d in data]), 1)[0])
                  if len(data) == len(eps) else None)
        exponents.append(dict(data=name, reynolds=re, n_default=ns["default"], n_fitted=ns["fitted"],
                              n_garside_al_dibouni=garside_al_dibouni_n(re), n_data=n_data))
        print(f"n at Re {re:7.3g} ({name}): default {ns['default']:.3f}, fitted {ns['fitted']:.3f}, "
              f"Garside & Al-Dibouni {garside_al_dibouni_n(re):.3f}"
              + (f", data {n_data:.3f}" if n_data is not None else ""), flush=True)
    out["exponents"] = exponents
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
