"""Partitioned runs against the monolithic one: wall time, where it goes, and the parallel lag.

For each problem, each way of running it goes in its own process (whole runs, compilation
included, nothing cached between them):

* ``monolithic``: the one jitted step (``cfddem_jax.rollout``);
* ``own-serial``: our own DEM as a separate side, in this process (the monolithic run to
  round-off: it shows what the cut costs);
* ``liggghts-serial``, ``liggghts-parallel``: LIGGGHTS 3.8 through its C library, in this process
  (the DEM on a worker thread);
* ``liggghts-serial-zmq``, ``liggghts-parallel-zmq``: LIGGGHTS in a child process over ZeroMQ.

Problems: ``small-cloud`` (150 spheres, 0.5 s, 250 fluid steps), ``hindered-settling`` (3000
spheres, 1 s, 100 fluid steps) and ``goldschmidt`` (24,750 spheres, ``--goldschmidt-time``
simulated seconds at 2e-5 s per fluid step, 12 DEM substeps). Reported: wall seconds, the split
of the coupling intervals' time (fluid, the DEM's own compute, the messages' transfer, building
the forcing), and the result beside the monolithic run's (the mean vertical particle velocity at
the end; hindered settling: the settling velocity of its uniform zone), the parallel scheme's
lag error included.

    python benchmarks/partitioned.py [--problems small-cloud,hindered-settling,goldschmidt]
        [--ways monolithic,own-serial,liggghts-serial,...] [--goldschmidt-time 0.01] [--out FILE.json] [--force]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time

WAYS = ("monolithic", "own-serial", "liggghts-serial", "liggghts-parallel", "liggghts-serial-zmq",
        "liggghts-parallel-zmq")
PROBLEMS = ("small-cloud", "hindered-settling", "goldschmidt")


def config(problem, goldschmidt_time):
    from cfddem_jax import cases
    from cfddem_jax.lab import bench

    if problem == "goldschmidt":
        return bench.goldschmidt_config(t_end=goldschmidt_time)
    return cases.get(problem)


def one(problem, way, goldschmidt_time):
    """Run ``problem`` one ``way`` in this process; a dict of figures."""
    t0 = time.perf_counter()
    import numpy as np

    import cfddem_jax as cd
    from cfddem_jax import cases, partitioned as pt

    cfg = config(problem, goldschmidt_time)
    save = cfg.save_every if problem == "hindered-settling" else cfg.n_steps
    timing = None
    if way == "monolithic":
        state, params = cd.init(cfg)
        final, frames = cd.rollout(cd.make_step(cfg), state, params, n_steps=cfg.n_steps, save_every=save)
    else:
        dem, scheme, *zmq = way.split("-")
        link = pt.spawn(dem, timeout=600.0) if zmq else pt.InProcess(pt.dem_factory(dem))
        with pt.Coupled(cfg, link, scheme=scheme) as c:
            final, frames = c.rollout(cfg.n_steps, save)
            tm = c.timing
            timing = dict(fluid_s=tm.fluid, dem_s=tm.dem, transfer_s=tm.transfer, wait_s=tm.wait,
                          exchange_s=tm.exchange, intervals=tm.intervals)
    wall = time.perf_counter() - t0
    out = dict(problem=problem, way=way, wall_s=wall, particles=int(final.position.shape[0]),
               fluid_steps=cfg.n_steps, mean_vz=float(np.asarray(final.velocity)[:, 2].mean()), timing=timing)
    if problem == "hindered-settling":
        out["settling_velocity"] = cases.hindered_settling_measurement(cfg, frames)["settling_velocity"]
    return out


def table(results):
    lines = ["| problem | way | wall s | vs monolithic | fluid s | DEM s | transfer s | forcing s | result | "
             "vs monolithic |", "|---|---|---|---|---|---|---|---|---|---|"]
    for problem in dict.fromkeys(r["problem"] for r in results):
        rows = [r for r in results if r["problem"] == problem]
        mono = next((r for r in rows if r["way"] == "monolithic"), None)
        for r in rows:
            value = r.get("settling_velocity", r["mean_vz"])
            ref = mono.get("settling_velocity", mono["mean_vz"]) if mono else None
            t = r["timing"] or {}
            cells = [problem, r["way"], f"{r['wall_s']:.1f}", f"{r['wall_s'] / mono['wall_s']:.2f}" if mono else "-",
                     *(f"{t[k]:.1f}" if k in t else "-" for k in ("fluid_s", "dem_s", "transfer_s", "exchange_s")),
                     f"{value:+.5f}", f"{value / ref - 1:+.2e}" if ref else "-"]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", default=",".join(PROBLEMS))
    ap.add_argument("--ways", default=",".join(WAYS))
    ap.add_argument("--goldschmidt-time", type=float, default=0.01, help="simulated seconds (default 0.01)")
    ap.add_argument("--out", help="also write the figures as JSON")
    ap.add_argument("--force", action="store_true", help="replace an existing --out")
    ap.add_argument("--one", nargs=2, metavar=("PROBLEM", "WAY"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(one(*a.one, a.goldschmidt_time)))
        return
    problems, ways = [p for p in a.problems.split(",") if p], [w for w in a.ways.split(",") if w]
    bad = [p for p in problems if p not in PROBLEMS] + [w for w in ways if w not in WAYS]
    if bad:
        raise SystemExit(f"partitioned: unknown {', '.join(bad)}; problems {', '.join(PROBLEMS)}; ways {', '.join(WAYS)}")
    if a.out and os.path.exists(a.out) and not a.force:
        raise SystemExit(f"partitioned: {a.out} exists; use --force to replace it")
    results = []
    for problem in problems:
        for way in ways:
            print(f"{problem} {way} ...", file=sys.stderr, flush=True)
            p = subprocess.run([sys.executable, __file__, "--one", problem, way, "--goldschmidt-time",
                                str(a.goldschmidt_time)], capture_output=True, text=True)
            if p.returncode != 0:
                raise SystemExit(f"partitioned: {problem} {way} failed:\n{p.stderr[-2000:]}")
            results.append(json.loads(p.stdout.strip().splitlines()[-1]))
            print(f"  {results[-1]['wall_s']:.1f} s", file=sys.stderr, flush=True)
    print(table(results))
    if a.out:
        from cfddem_jax.lab import bench  # this process's machine facts (its children ran on the same)

        with open(a.out, "w") as f:
            json.dump(dict(goldschmidt_time=a.goldschmidt_time, results=results, date=datetime.date.today().isoformat(),
                           machine=bench.machine()), f, indent=1)


if __name__ == "__main__":
    main()
