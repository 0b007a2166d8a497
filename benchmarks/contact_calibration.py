"""Contact constants calibrated against LIGGGHTS: our fit of its outputs, beside its inputs.

LIGGGHTS 3.8 (Debian's ``liggghts``; ``benchmarks/peers/liggghts/in.contact``) makes the
"measurements": one sphere (r = 5 mm, 2500 kg/m^3, Hertz with E = 5 MPa, nu = 0.45, tangential
history) against the floor, at restitution E_TRUE and friction MU_TRUE, dt = 1e-6 s:

* ``bounce``: dropped from z = 0.02 m at vz = -0.5, -1.0, -1.5 m/s; measured: the vertical velocity
  at t = 0.05 s, after the rebound (``final_fall_velocity`` = -vz). Fitted: ``contact.restitution``.
* ``slide``: placed on the floor moving at vx = 0.8, 1.0, 1.2 m/s without spin; measured: vx at
  t = 0.04 s, still sliding (the rolling point is at 2 vx / (7 mu g) = 0.093 s and later). Fitted:
  ``contact.wall_friction``.
* ``oblique``: thrown at the floor from z = 0.02 m with vx = 1.5 and vz = -0.4, -0.7, -1.0 m/s,
  sliding through the whole impact; measured: vx and -vz at t = 0.05 s. Fitted: both constants.

Our runs are the case file ``benchmarks/contact/sphere_on_plane.toml`` (the same sphere and
floor, 40 DEM substeps of 25 us per 1 ms step) with each run's velocity and position set by the
runs file; the fit is ``cfddem_jax.calibrate`` from restitution 0.7 and friction 0.3. Printed: each
fitted constant with its standard deviation beside LIGGGHTS' input, the fit's time and iterations.

    apt-get install liggghts
    python benchmarks/contact_calibration.py [--out docs/calibration_contact.json]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import cfddem_jax as cd  # noqa: E402
from cfddem_jax.lab.bench import machine  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPT = os.path.join(HERE, "peers", "liggghts", "in.contact")
CASE = os.path.join(HERE, "contact", "sphere_on_plane.toml")
E_TRUE, MU_TRUE = 0.62, 0.25
X0 = 0.1  # our sphere's x (LIGGGHTS' is 0): our box starts at the origin

EXPERIMENTS = {
    "bounce": dict(z0=0.02, T=0.05, velocities=[(0.0, -0.5), (0.0, -1.0), (0.0, -1.5)],
                   measured=("final_fall_velocity",), fit=("contact.restitution",)),
    "slide": dict(z0=0.005, T=0.04, velocities=[(0.8, 0.0), (1.0, 0.0), (1.2, 0.0)],
                  measured=("final_velocity_x",), fit=("contact.wall_friction",)),
    "oblique": dict(z0=0.02, T=0.05, velocities=[(1.5, -0.4), (1.5, -0.7), (1.5, -1.0)],
                    measured=("final_velocity_x", "final_fall_velocity"),
                    fit=("contact.restitution", "contact.wall_friction")),
}


def liggghts(z0, vx, vz, T, e=E_TRUE, mu=MU_TRUE, dt=1e-6):
    """LIGGGHTS' sphere at time T: (vx, vz) in m/s."""
    with tempfile.TemporaryDirectory() as work:
        out = subprocess.run(["liggghts", "-in", SCRIPT, "-log", "none", "-var", "z0", repr(z0), "-var", "vx",
                              repr(vx), "-var", "vz", repr(vz), "-var", "T", repr(T), "-var", "e", repr(e),
                              "-var", "mu", repr(mu), "-var", "dt", repr(dt)], cwd=work, capture_output=True,
                             text=True, check=True).stdout
    fields = re.search(r"RESULT (\S+) (\S+) (\S+) (\S+) (\S+)", out).groups()
    return float(fields[1]), float(fields[3])


def runs_file(name, path):
    ex = EXPERIMENTS[name]
    lines = [f"# LIGGGHTS 3.8, in.contact, e = {E_TRUE}, mu = {MU_TRUE}, dt = 1e-6 s: the sphere at t = {ex['T']} s "
             "(m/s)", ",".join(["set.particles.positions", "set.particles.velocities", "set.time.t_end",
                                "set.output.interval", *ex["measured"]])]
    for vx, vz in ex["velocities"]:
        ux, uz = liggghts(ex["z0"], vx, vz, ex["T"])
        values = {"final_fall_velocity": -uz, "final_velocity_x": ux}
        lines.append(f'"[[{X0}, 0.05, {ex["z0"]}]]","[[{vx}, 0.0, {vz}]]",{ex["T"]},{ex["T"]},'
                     + ",".join(repr(values[k]) for k in ex["measured"]))
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--experiments", default="bounce,slide,oblique")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    truth = {"contact.restitution": E_TRUE, "contact.wall_friction": MU_TRUE}
    results = {}
    with tempfile.TemporaryDirectory() as work:
        for name in args.experiments.split(","):
            path = os.path.join(work, f"{name}.csv")
            runs_file(name, path)
            t0 = time.perf_counter()
            result = cd.calibrate(CASE, EXPERIMENTS[name]["fit"], path)
            wall = time.perf_counter() - t0
            rows = {k: dict(fitted=result.params[k], std=result.params_std[k], liggghts=truth[k],
                            relative_error=result.params[k] / truth[k] - 1) for k in EXPERIMENTS[name]["fit"]}
            results[name] = dict(constants=rows, iterations=result.iterations, wall_s=wall, chi2=result.chi2,
                                 converged=result.converged, reason=result.reason,
                                 worst_row=max(abs(x) for x in result.row_residuals), data=open(path).read())
            for k, v in rows.items():
                print(f"{name}: {k} = {v['fitted']:.5f} +- {v['std']:.5f} (LIGGGHTS {v['liggghts']}: "
                      f"{v['relative_error'] * 100:+.2f} %)")
            print(f"{name}: {result.iterations} iterations, {wall:.1f} s with compilation, worst row "
                  f"{results[name]['worst_row'] * 100:.3f} %, converged {result.converged}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(experiments=results, e_true=E_TRUE, mu_true=MU_TRUE, **machine()), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
