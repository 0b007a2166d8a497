"""A 16-member sweep of the small cloud as one ensemble against 16 separate runs.

    python benchmarks/sweep.py [--members 16] [--t-end 0.1] [--out benchmarks/sweep.json]

Prints wall seconds of ``cfddem sweep small-cloud --set fluid.mu=...`` on 1 and on 4 (virtual, the
same cores) devices, of the same members as separate ``cfddem run`` processes (what a user ran
before ensembles), and members per second; every figure is a whole command, start-up and
compilation included. The last line is JSON.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time

from cfddem_jax.paths import write_text


def _cli(args, devices=None):
    env = dict(os.environ)
    if devices:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "cfddem_jax.cli", *args], capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise SystemExit(f"benchmarks/sweep.py: {' '.join(args[:2])} failed: {res.stderr.strip().splitlines()[-1]}")
    return time.perf_counter() - t0, json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--members", type=int, default=16)
    p.add_argument("--t-end", type=float, default=0.1)
    p.add_argument("--out", default=None, help="also write the figures as JSON")
    args = p.parse_args(argv)
    values = [f"{1e-3 * (1 + 0.25 * k):.6g}" for k in range(args.members)]
    common = ["--t-end", str(args.t_end), "--json", "--quiet"]
    out = {"members": args.members, "t_end": args.t_end}
    with tempfile.TemporaryDirectory() as tmp:
        for devices in (1, 4):
            wall, r = _cli(["sweep", "small-cloud", "--set", "fluid.mu=" + ",".join(values), *common,
                            "--out", os.path.join(tmp, f"sweep{devices}")], devices=devices)
            out[f"sweep_{devices}dev_s"] = wall
            out[f"sweep_{devices}dev_members_per_s"] = args.members / wall
            out[f"sweep_{devices}dev_compile_s"] = r["compile_s"]
        t0 = time.perf_counter()
        for k, v in enumerate(values):
            _cli(["run", "small-cloud", "--set", f"fluid.mu={v}", *common, "--out", os.path.join(tmp, f"{k}.h5")])
        out["separate_s"] = time.perf_counter() - t0
    out["ratio_1dev"] = out["sweep_1dev_s"] / out["separate_s"]
    out["ratio_4dev"] = out["sweep_4dev_s"] / out["separate_s"]
    print(f"{args.members} members of small-cloud to t = {args.t_end} s: sweep {out['sweep_1dev_s']:.1f} s on 1 device, "
          f"{out['sweep_4dev_s']:.1f} s on 4; separate runs {out['separate_s']:.1f} s; "
          f"ratio {out['ratio_1dev']:.3f} (1 device), {out['ratio_4dev']:.3f} (4)")
    print(json.dumps(out))
    if args.out:
        from cfddem_jax.lab import bench

        write_text(args.out, json.dumps(dict(out, date=datetime.date.today().isoformat(), machine=bench.machine()),
                                        indent=1))


if __name__ == "__main__":
    main()
