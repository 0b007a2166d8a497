"""Convergence of the calibration's settling measurement: a box's speed against the force balance.

Each row is a uniform suspension of glass-like spheres (rho_p / rho_f = 2.5, r = 0.5 mm) whose
viscosity sets the single-sphere Reynolds number Re_t; the reference is the same Di Felice law's
uniform-suspension force balance (``exchange.settling_velocity``), a number no box computes. The
box's numerical error is (box - balance) / balance, with the box's standard error (replicas and
time series). Varied one at a time from the default ``SettlingBox``: spheres per box, cells per
side, the simulated time (relaxation times; the second half is the window) and replicas.

    python benchmarks/calibration_convergence.py [--out docs/calibration_convergence.json]
        [--re 0.1,1,10,100,500] [--voidage 0.6,0.8,0.95] [--variants default,spheres=32,...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from cfddem_jax import calibration as cal  # noqa: E402
from cfddem_jax import exchange  # noqa: E402
from cfddem_jax.drag import DiFelice  # noqa: E402

VARIANTS = ("default", "spheres=8", "spheres=512", "cells=3+spheres=216", "relaxation_times=4", "relaxation_times=16",
            "replicas=1", "tiled=false+replicas=4", "tiled=false+spheres=512+replicas=4",
            "tiled=false+spheres=1024+replicas=4")
RADIUS, RHO_P, RHO_F = 5e-4, 2500.0, 1000.0


def viscosity_for(re: float, law) -> float:
    """mu (Pa s) at which the single sphere's terminal Reynolds number is ``re`` (bisection in log mu)."""
    lo, hi = 1e-5, 10.0
    for _ in range(100):
        mu = (lo * hi) ** 0.5
        u = exchange.settling_velocity(law, RADIUS, RHO_P, RHO_F, mu, cal.GRAVITY, 1.0)
        if RHO_F * u * 2 * RADIUS / mu > re:
            lo = mu
        else:
            hi = mu
    return (lo * hi) ** 0.5


def parse_variant(text: str) -> dict:
    """``default`` or ``key=value[+key=value...]`` of SettlingBox fields."""
    if text == "default":
        return {}
    out = {}
    for item in text.split("+"):
        key, _, value = item.partition("=")
        kind = type(getattr(cal.SettlingBox(), key))
        out[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--re", default="0.1,1,10,100,500")
    p.add_argument("--voidage", default="0.6,0.8,0.95")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--out", default=None, help="JSON of every row (default: print only)")
    args = p.parse_args(argv)
    law = DiFelice(*(getattr(cal.DragConfig(), k) for k in cal.CONSTANTS))
    res = [float(x) for x in args.re.split(",")]
    voidages = [float(x) for x in args.voidage.split(",")]
    rows, balance = [], []
    for re in res:
        mu = viscosity_for(re, law)
        for eps in voidages:
            rows.append(cal.DataRow(voidage=eps, settling_velocity=1.0, radius=RADIUS, rho_p=RHO_P, rho_f=RHO_F, mu=mu))
            balance.append(exchange.settling_velocity(law, RADIUS, RHO_P, RHO_F, mu, cal.GRAVITY, eps))
    balance = np.array(balance)
    results = []
    for text in args.variants.split(","):
        box = dataclasses.replace(cal.SettlingBox(), **parse_variant(text))
        t0 = time.perf_counter()
        prob = cal.problem(rows, fit=(), box=box)
        s, final = cal.series(prob, cal._to_law(prob.fixed, prob.dtype))
        cal.check_runs(prob, final.diagnostics, final)
        means, se = cal.row_statistics(np.asarray(s).reshape(len(rows), box.replicas, -1))
        wall = time.perf_counter() - t0
        err, rel_se = means / balance - 1.0, se / balance
        results.append(dict(variant=text, box=dataclasses.asdict(box), steps=prob.scaled[0].n_steps, wall_s=wall,
                            rows=[dict(re=re, voidage=r.voidage, error=float(e), se=float(u))
                                  for re, r, e, u in zip(np.repeat(res, len(voidages)), rows, err, rel_se)]))
        worst = int(np.argmax(np.abs(err)))
        print(f"{text:22s} steps {prob.scaled[0].n_steps:4d}  max |error| {abs(err[worst]):.4f} "
              f"(Re {np.repeat(res, len(voidages))[worst]:g}, eps {rows[worst].voidage:g})  "
              f"rms {np.sqrt(np.mean(err**2)):.4f}  median se {np.median(rel_se):.4f}  {wall:.0f} s", flush=True)
        for re_k, re in enumerate(res):
            line = "  ".join(f"{err[re_k * len(voidages) + j]:+.4f}+-{rel_se[re_k * len(voidages) + j]:.4f}"
                             for j in range(len(voidages)))
            print(f"    Re {re:6g}: {line}", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(re=res, voidage=voidages, reference="uniform-suspension force balance (Di Felice, "
                           "default constants)", results=results), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
