"""The fit through the settling boxes where the optimum lies on a bound, against SciPy's TRF on the same boxes.

Hindered-settling data from Garside & Al-Dibouni's (1977) correlation of the Richardson-Zaki exponent
at Re_t = 0.08 (u_t from Schiller & Naumann's drag curve; 2 % uncertainty per row): fitted with
Di Felice's a and b, the optimum holds b on its lower bound 0. ``cfddem_jax.calibration.fit`` (3 starts)
and ``scipy.optimize.least_squares(method="trf")`` minimise the same chi^2 through the same batched boxes
(one start per evaluation; the boxes' standard errors held as the fit holds them); printed: both
optima, their chi^2, the worst row, the fit's wall time, and SciPy's evaluation count.

    python benchmarks/calibration_bounds.py [--out bounds.json]
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import brentq, least_squares

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from cfddem_jax import fitting  # noqa: E402
from cfddem_jax import calibration as cal  # noqa: E402
from cfddem_jax.lab.bench import machine  # noqa: E402


def garside_al_dibouni(radius, rho_p, rho_f, mu, voidages=(0.6, 0.7, 0.8, 0.9), err=0.02):
    d, g = 2 * radius, 9.81

    def imbalance(u):
        re = rho_f * u * d / mu
        return (24 / re * (1 + 0.15 * re**0.687) * 0.5 * rho_f * u * u * math.pi * radius**2
                - (rho_p - rho_f) * g * 4 / 3 * math.pi * radius**3)

    ut = brentq(imbalance, 1e-9, 100.0, xtol=1e-15, rtol=1e-14)
    re = rho_f * ut * d / mu
    n = (5.1 + 0.27 * re**0.9) / (1 + 0.1 * re**0.9)
    return tuple(cal.DataRow(voidage=e, settling_velocity=ut * e**n, radius=radius, rho_p=rho_p, rho_f=rho_f, mu=mu,
                             settling_velocity_err=err * ut * e**n) for e in voidages), re, n


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows, re, n = garside_al_dibouni(5e-4, 2500.0, 1000.0, 0.1)
    names = ("a", "b")
    t0 = time.perf_counter()
    prob = cal.problem(rows, fit=names)
    result = cal.fit(prob, starts=3)
    fit_s = time.perf_counter() - t0
    print(f"fit: a = {result.params['a']:.6f}, b = {result.params['b']:.6g}, at_bound {result.at_bound}, "
          f"chi2 {result.chi2:.6g}, worst row {max(map(abs, result.row_residuals)):.4f}, {result.iterations} "
          f"iterations, {fit_s:.1f} s; {result.reason}")
    # SciPy on the same boxes: one start, the standard errors of the first evaluation held.
    model = cal.settling_model(prob, 1)
    obs = cal.observations(rows)
    x0 = np.array([3.7, 0.65])
    first = model(x0[None])
    sigma = np.sqrt(obs.errors**2 + first.errors[0] ** 2 + (cal.BOX_ERROR * obs.values) ** 2)
    lower, upper, lo_open, hi_open = cal.bounds([f"drag.{k}" for k in names])
    lo, hi = fitting.effective_bounds(lower, upper, lo_open, hi_open, fitting.scales(x0, lower, upper))
    calls = [0]

    def evaluate(x):
        calls[0] += 1
        return model(np.asarray(x)[None])

    t0 = time.perf_counter()
    ref = least_squares(lambda x: (evaluate(x).means[0] - obs.values) / sigma, x0,
                        jac=lambda x: evaluate(x).jacobian[0] / sigma[:, None], bounds=(lo, hi), method="trf",
                        x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12)
    trf_s = time.perf_counter() - t0
    print(f"trf: a = {ref.x[0]:.6f}, b = {ref.x[1]:.6g}, chi2 {2 * ref.cost:.6g}, {calls[0]} evaluations, "
          f"{trf_s:.1f} s ({ref.message})")
    ours = np.array([result.params[k] for k in names])
    diff = np.abs(ours - ref.x) / np.maximum(np.abs(ref.x), np.array([3.7, 0.65]))
    print(f"difference relative to each constant's scale: {', '.join(f'{k} {d:.1e}' for k, d in zip(names, diff))}")
    out = dict(reynolds=re, n=n, fit=result.to_json(), fit_s=fit_s, trf=dict(x=ref.x.tolist(), chi2=2 * ref.cost,
               evaluations=calls[0], wall_s=trf_s), relative_difference=diff.tolist(), **machine())
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
