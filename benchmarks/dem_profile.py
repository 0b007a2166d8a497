"""Where the DEM substep of the packed settling column spends its time.

    python benchmarks/dem_profile.py [--particles 20000] [--steps 20000]

Settles ``cfddem bench dem``'s column for ``--steps`` DEM steps (the full settle packs it), then
times on the packed state: the whole substep (a fluid step of 100 substeps, divided), the contact
kernel alone with one and with two threads, the neighbour update without and with a rebuild (the
history remapped), each in a loop as the substep runs it, and counts the rebuilds over the next
2,000 substeps. About 2 minutes at the
defaults on a 2-core machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from cfddem_jax import dem
from cfddem_jax.lab import bench
from cfddem_jax.simulation import init, make_step
from cfddem_jax.step import advance_chunk, with_mass


def ms_per_call(fn, *args, repeats=50):
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return 1e3 * (time.perf_counter() - t0) / repeats


def ms_per_iteration(body, carry, iterations=50):
    """``body(carry) -> carry`` timed inside a loop, as the substep runs it: there XLA updates the
    histories and the list in place, where a call of its own copies its inputs first."""
    loop = jax.jit(lambda c: jax.lax.fori_loop(0, iterations, lambda _, c: body(c), c))
    jax.block_until_ready(loop(carry))
    t0 = time.perf_counter()
    jax.block_until_ready(loop(carry))
    return 1e3 * (time.perf_counter() - t0) / iterations


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--particles", type=int, default=20000)
    ap.add_argument("--steps", type=int, default=20000, help="DEM steps of settling before the timings")
    args = ap.parse_args(argv)
    print(f"# {bench.machine()}")
    cfg = bench.dem_config(args.particles, 100)
    state, params = init(cfg)
    step = make_step(cfg)
    t0 = time.perf_counter()
    state = jax.block_until_ready(advance_chunk(step, state, params, max(1, args.steps // 100)))
    print(f"settled {args.steps} steps in {time.perf_counter() - t0:.1f} s")
    s = step.static
    ps, nbrs = with_mass(state.particles, params), state.neighbors

    whole = jax.jit(lambda st: step.raw(st, params))
    print(f"substep: {ms_per_call(whole, state, repeats=5) / 100:.3f} ms (a fluid step of 100, divided)")
    user_threads = os.environ.get("CFDDEM_NATIVE_THREADS")
    for threads in ("1", "2"):
        os.environ["CFDDEM_NATIVE_THREADS"] = threads  # read when the kernel's call is traced

        def contacts(p):
            _, _, history, wall_history = dem.contact_forces(s.box, params.contact, p, nbrs, p.velocity, p.omega,
                                                             s.dt_dem)
            return dataclasses.replace(p, history=history, wall_history=wall_history)

        print(f"contact kernel, {threads} thread(s): {ms_per_iteration(contacts, ps):.3f} ms")
    if user_threads is None:
        os.environ.pop("CFDDEM_NATIVE_THREADS")
    else:
        os.environ["CFDDEM_NATIVE_THREADS"] = user_threads

    def update(carry, stale=False):
        nb, h = carry
        if stale:  # forces a rebuild
            nb = dataclasses.replace(nb, reference_position=nb.reference_position + 1.0)
        return dem.update_neighbours(s.box, nb, ps.position, h)

    print(f"neighbour update, no rebuild: {ms_per_iteration(update, (nbrs, ps.history)):.3f} ms")
    print(f"neighbour update, rebuild and history remap: "
          f"{ms_per_iteration(lambda c: update(c, stale=True), (nbrs, ps.history), iterations=10):.3f} ms")

    gravity = ps.mass[:, None] * params.gravity
    still = jnp.zeros_like(ps.velocity)

    def body(carry, _):
        p, nb = carry
        p, new, _ = dem.substep(s.box, params.contact, p, nb, s.dt_dem, gravity, lambda v: jnp.zeros_like(p.radius),
                                still)
        return (p, new), jnp.any(new.reference_position != nb.reference_position)

    _, rebuilt = jax.jit(lambda p, nb: jax.lax.scan(body, (p, nb), None, length=2000))(ps, nbrs)
    idx = np.asarray(nbrs.idx)
    n = idx.shape[0]
    print(f"rebuilds in the next 2,000 substeps: {int(rebuilt.sum())}")
    print(f"list: {n} x {idx.shape[1]} slots, {int((idx < n).sum())} entries, "
          f"{int(((idx < n) & (idx > np.arange(n)[:, None])).sum())} pairs")


if __name__ == "__main__":
    main()
