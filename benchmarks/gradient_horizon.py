"""How far a gradient through a colliding bed can be trusted: its spread over packings and its
agreement with finite differences, against the horizon.

The ``fluidized-bed`` case (1000 spheres poured onto the distributor, colliding from the first
step; U = 2 U_mf) runs to each horizon for ``--replicas`` packings (``particles.seed`` 0, 1, ...: one
batched ensemble). For ``bed_height`` and ``pressure_drop`` (averaged over the run's second half,
as the summary does) and their derivative with respect to ``domain.inlet_velocity``:
the reverse-mode derivative's mean and spread over the packings, and central differences 1e-7 and
1e-3 of the velocity apart (their mean over the packings: the trend a fit follows). Printed per
horizon and written as JSON.

    python benchmarks/gradient_horizon.py [--horizons 0.01,0.02,0.05,0.1,0.2] [--replicas 4] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

from cfddem_jax import case_calibration as cc  # noqa: E402
from cfddem_jax.lab.bench import machine  # noqa: E402

KEYS = ("bed_height", "pressure_drop")
CONSTANT = "domain.inlet_velocity"


def horizon(t_end, replicas, log):
    interval = t_end / 10 if t_end >= 0.02 else t_end / 2
    runs = [cc.Run(sets=(("particles.seed", str(k)), ("time.t_end", repr(t_end)), ("output.interval", repr(interval))),
                   measured=tuple((key, 1.0) for key in KEYS)) for k in range(replicas)]
    prob = cc.problem("fluidized-bed", (CONSTANT,), runs)
    f = cc.observables_function(prob, 1)
    x = prob.start[CONSTANT]
    t0 = time.perf_counter()
    values, jac, _ = f(np.array([[x]]))
    first_s = time.perf_counter() - t0
    values, ad = np.asarray(values)[0], np.asarray(jac)[0, :, :, 0]  # (replicas, keys)
    fd = {}
    for rel in (1e-7, 1e-3):
        h = rel * x
        up, _, _ = f(np.array([[x + h]]))
        down, _, _ = f(np.array([[x - h]]))
        fd[rel] = (np.asarray(up)[0] - np.asarray(down)[0]) / (2 * h)
    out = dict(t_end=t_end, fluid_steps=prob.configs[0].n_steps, substeps=prob.configs[0].coupling.substeps,
               first_call_s=first_s, keys={})
    for j, key in enumerate(KEYS):
        row = dict(value_mean=float(values[:, j].mean()), ad=ad[:, j].tolist(), ad_mean=float(ad[:, j].mean()),
                   ad_std=float(ad[:, j].std(ddof=1)) if replicas > 1 else 0.0,
                   fd_1e7=fd[1e-7][:, j].tolist(), fd_1e3=fd[1e-3][:, j].tolist(),
                   fd_1e3_mean=float(fd[1e-3][:, j].mean()),
                   ad_vs_fd_1e7=float(np.max(np.abs(ad[:, j] - fd[1e-7][:, j]) / np.maximum(np.abs(fd[1e-7][:, j]),
                                                                                            1e-300))))
        out["keys"][key] = row
        log(f"t = {t_end:5.3f} s ({out['fluid_steps']} steps) {key:14s}: d/dU reverse mode {row['ad_mean']:+.4g} "
            f"+- {row['ad_std']:.3g} over {replicas} packings; differences 1e-7 apart within "
            f"{row['ad_vs_fd_1e7']:.1e} of it; 1e-3 apart {row['fd_1e3_mean']:+.4g} (mean)")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--horizons", default="0.01,0.02,0.05,0.1,0.2")
    p.add_argument("--replicas", type=int, default=4)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    results = [horizon(float(t), args.replicas, print) for t in args.horizons.split(",")]
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(constant=CONSTANT, replicas=args.replicas, horizons=results, **machine()), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
