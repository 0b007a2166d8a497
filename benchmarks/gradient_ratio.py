"""Value + gradient over value of a coupled rollout, at two cloud sizes and for both sets of constants.

``cfddem bench grad`` at each ``--particles`` count (the small-cloud case, 150 spheres, and the
same cloud at 20,000 spheres with its radii scaled to keep its solid fraction: see
``bench.gradient_cloud``) and each ``--wrt`` (the five drag constants; every constant), 1,000
DEM substeps, medians of ``--repeats`` alternating runs after a compiled warm-up. Each case runs
in its own process, one after the other (the machine otherwise idle), with every core.

    python benchmarks/gradient_ratio.py                          # prints the table
    python benchmarks/gradient_ratio.py --out benchmarks/gradient_ratio.json   # the record
"""

import argparse
import datetime
import json
import subprocess
import sys

from cfddem_jax.paths import write_text


def run(particles, wrt, substeps, repeats):
    cmd = [sys.executable, "-m", "cfddem_jax.cli", "bench", "grad", "--particles", str(particles), "--wrt", wrt,
           "--substeps", str(substeps), "--repeats", str(repeats), "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"{' '.join(cmd[2:])} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", default="150,20000", help="comma-separated cloud sizes (default 150,20000)")
    ap.add_argument("--wrt", default="drag,all", help="comma-separated: drag, all (default both)")
    ap.add_argument("--substeps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None, help="also write the figures as JSON")
    args = ap.parse_args()
    rows = []
    for n in (int(x) for x in args.particles.split(",")):
        for wrt in args.wrt.split(","):
            r = run(n, wrt, args.substeps, args.repeats)
            rows.append(r)
            print(f"{r['particles']:>6} spheres, w.r.t. {wrt:4s}: value {r['value_s']:.3f} s, value + gradient "
                  f"{r['value_and_grad_s']:.3f} s, ratio {r['ratio']:.2f} (compile {r['compile_value_s']:.0f} s + "
                  f"{r['compile_value_and_grad_s']:.0f} s)", flush=True)
    if args.out:
        machine = {k: rows[0][k] for k in ("cpu", "cores", "machine_cores", "jax", "device", "native_kernels")}
        write_text(args.out, json.dumps(dict(rows=rows, substeps=args.substeps, repeats=args.repeats, machine=machine,
                                             date=datetime.date.today().isoformat()), indent=1))


if __name__ == "__main__":
    main()
