"""The neighbour list's rebuild in JAX (``neighbours.build``, the GPU's path) against jax-md's.

    CFDDEM_NATIVE=0 taskset -c 0 python benchmarks/neighbour_rebuild.py [--particles 20000]

Times one forced rebuild of ``cfddem bench dem``'s column at its start, with the histories'
remap, each in a jitted loop as the substep runs it; the list is the run's (its cell capacity and
slots). Prints milliseconds per rebuild. About a minute on one core.
"""

from __future__ import annotations

import argparse
import dataclasses

from dem_profile import ms_per_iteration  # a sibling script: the same timing as the substep's profile

from cfddem_jax import dem
from cfddem_jax.lab import bench
from cfddem_jax.simulation import init, make_step


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--particles", type=int, default=20000)
    args = ap.parse_args(argv)
    print(f"# {bench.machine()}")
    cfg = bench.dem_config(args.particles, 100)
    state, _ = init(cfg)
    box = make_step(cfg).static.box
    x, nbrs = state.particles.position, state.neighbors
    n = x.shape[0]
    print(f"{n} spheres, list {nbrs.idx.shape[1]} slots a row, cell capacity {nbrs.cell_list_capacity}")

    def stale(nb):  # a reference this far away forces the rebuild
        return dataclasses.replace(nb, reference_position=nb.reference_position + 1.0)

    def jax_md(carry):
        nb, h = carry
        new = stale(nb).update(x)
        return new, dem.remap_history(nb.idx, new.idx, h, n)

    ours = ms_per_iteration(lambda c: dem._update_in_jax(box, stale(c[0]), x, c[1]), (nbrs, state.particles.history),
                            iterations=5)
    theirs = ms_per_iteration(jax_md, (nbrs, state.particles.history), iterations=5)
    print(f"rebuild + history remap: neighbours.build {ours:.1f} ms, jax-md's {theirs:.1f} ms ({theirs / ours:.2f}x)")


if __name__ == "__main__":
    main()
