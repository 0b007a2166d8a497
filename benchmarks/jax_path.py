"""The DEM's two contact paths side by side: the compiled CPU kernels and the JAX version (what a
GPU runs, and a CPU without a compiler).

    python benchmarks/jax_path.py [--cores 1] [--steps 2000] [--rounds 1] [--out benchmarks/jax_path.json]

Runs ``cfddem bench dem`` on the 20,216-sphere settling column (``--steps`` DEM steps from the
start) with the kernels and with ``CFDDEM_NATIVE=0``, each in its own process under ``taskset`` on
``--cores`` cores, alternating. Writes the rows (loop rates, compilation excluded; each row also
has its process's whole wall time) and the ratio of the medians' loop rates to ``--out``. About 2 minutes a round on one core.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys

from compare import ROOT, median, ours  # a sibling script

from cfddem_jax.paths import write_text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cores", type=int, default=1)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "jax_path.json"))
    args = ap.parse_args(argv)
    rows = {"kernels": [], "jax": []}
    for k in range(args.rounds):
        for path, value in (("kernels", "1"), ("jax", "0")):
            print(f"round {k + 1}/{args.rounds}: {path}", file=sys.stderr, flush=True)
            os.environ["CFDDEM_NATIVE"] = value
            rows[path].append(ours("dem", "--particles", "20000", "--steps", str(args.steps), cores=args.cores))
    os.environ.pop("CFDDEM_NATIVE")
    rate = {path: median(rs, "particle_steps_per_s") for path, rs in rows.items()}
    result = dict(rows=rows, cores=args.cores, steps=args.steps, rounds=args.rounds,
                  date=datetime.date.today().isoformat(), ratio=rate["kernels"] / rate["jax"],
                  machine={k: rows["jax"][0].get(k) for k in ("cpu", "machine_cores", "jax", "device")})
    write_text(args.out, json.dumps(result, indent=1))
    print(f"{rows['jax'][0]['particles']} spheres, {args.steps} steps on {args.cores} core(s): kernels "
          f"{rate['kernels']:.3g}, JAX {rate['jax']:.3g} particle-steps/s; the kernels {result['ratio']:.2f}x")
    print(args.out)


if __name__ == "__main__":
    main()
