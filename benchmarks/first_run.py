"""The wait before a user's first result: the compiled contact kernels' build, and the default
case's whole run on an empty cache and again on a warm one.

    python benchmarks/first_run.py [--rounds 3] [--out benchmarks/first_run.json]

Each figure is a whole process's wall time. The kernels are built into an empty cache
(``native.build``, what a first use does where the install did not compile them); ``cfddem run``
(the default case) runs with an empty ``CFDDEM_CACHE``, using the kernels the install compiled
into the package (``pip install .`` or ``-e .``), then once more on that cache. About 2 minutes
at the defaults on 2 cores.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

from cfddem_jax.paths import write_text

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The library compiled at install is passed over, so that this is the compiler's work.
BUILD = "import cfddem_jax.native as n; n.installed = lambda stem='contact': None; n.build()"


def timed(cmd, env):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=env["CFDDEM_CACHE"])
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "first_run.json"))
    args = ap.parse_args(argv)
    rows = {"kernel_build_s": [], "first_run_s": [], "warm_run_s": []}
    for k in range(args.rounds):
        print(f"round {k + 1}/{args.rounds}", file=sys.stderr, flush=True)
        cache = tempfile.mkdtemp(prefix="cfddem-first-run-")
        env = dict(os.environ, CFDDEM_CACHE=cache)
        try:
            rows["kernel_build_s"].append(timed([sys.executable, "-c", BUILD], env))
            shutil.rmtree(cache)
            os.makedirs(cache)
            run = [sys.executable, "-m", "cfddem_jax.cli", "run", "--quiet", "--out", os.path.join(cache, "a.h5")]
            rows["first_run_s"].append(timed(run, env))
            rows["warm_run_s"].append(timed([*run[:-1], os.path.join(cache, "b.h5")], env))
        finally:
            shutil.rmtree(cache, ignore_errors=True)
    from cfddem_jax.lab import bench  # the machine's facts, as every benchmark records them

    result = dict(rows, rounds=args.rounds, date=datetime.date.today().isoformat(), machine=bench.machine())
    write_text(args.out, json.dumps(result, indent=1))
    print(" ".join(f"{k}: {', '.join(f'{v:.1f}' for v in vs)}" for k, vs in rows.items()))
    print(args.out)


if __name__ == "__main__":
    main()
