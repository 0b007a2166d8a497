"""Peak memory of value + gradient through a coupled rollout of 20,000+ spheres and 10,000 DEM substeps.

The Goldschmidt column of ``cfddem bench goldschmidt`` (24,750 spheres, 12 DEM substeps per fluid
step) with the Di Felice drag, so that the gradient with respect to all five drag constants is not
zero; the value is the mean height of the spheres at the end. The rollout is checkpointed in
chunks of ``--save-every`` fluid steps and, inside a chunk, at every fluid step
(``rollout(..., checkpoint_steps=True)``), so reverse mode holds about (chunks + steps per chunk)
states and one fluid step's DEM residuals. Prints the time of the first value + gradient
(compilation included), the gradient, and the process's peak resident memory (CPU: that is the
device memory too).

    python benchmarks/gradient_memory.py                       # 840 fluid steps = 10,080 substeps
    python benchmarks/gradient_memory.py --fluid-steps 56      # a quick look (same chunk length)
    python benchmarks/gradient_memory.py --out benchmarks/gradient_memory.json   # the record of the figures
"""

import argparse
import datetime
import json
import resource
import time

import jax
import jax.numpy as jnp

import cfddem_jax as cd
from cfddem_jax.lab import bench
from cfddem_jax.paths import write_text


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fluid-steps", type=int, default=840)
    ap.add_argument("--save-every", type=int, default=28)
    ap.add_argument("--positions", default=None, help="centres CSV (default: the tutorial's lattice)")
    ap.add_argument("--out", default=None, help="also write the figures as JSON")
    args = ap.parse_args()
    cfg = bench.goldschmidt_config(args.positions)
    cfg = cd.with_updates(cfg, {"drag.law": "di_felice", "time.t_end": args.fluid_steps * cfg.time.dt})
    state, params = cd.init(cfg)
    step = cd.make_step(cfg)
    n = int(state.particles.position.shape[0])
    print(f"{n} spheres, {args.fluid_steps} fluid steps x {cfg.coupling.substeps} = "
          f"{args.fluid_steps * cfg.coupling.substeps} DEM substeps, chunks of {args.save_every} fluid steps",
          flush=True)

    def height(p):
        final, _ = cd.rollout(step, state, p, n_steps=args.fluid_steps, save_every=args.save_every,
                              checkpoint_steps=True)
        return jnp.mean(final.particles.position[:, 2])

    t0 = time.perf_counter()
    value, grad = jax.block_until_ready(jax.jit(jax.value_and_grad(height))(params))
    wall = time.perf_counter() - t0
    g = {k: float(v) for k, v in vars(grad.drag).items() if not isinstance(v, str)}  # the law's static fields are not
    print(f"value {float(value):.6g} m, gradient {g}")
    print(f"value + gradient {wall:.0f} s (compilation included)")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    print(f"peak RSS {peak:.2f} GiB")
    if args.out:
        write_text(args.out, json.dumps(dict(particles=n, fluid_steps=args.fluid_steps, substeps=cfg.coupling.substeps,
                                             save_every=args.save_every, value_and_grad_s=wall, peak_rss_gib=peak,
                                             gradient=g, date=datetime.date.today().isoformat(),
                                             machine=bench.machine()), indent=1))


if __name__ == "__main__":
    main()
