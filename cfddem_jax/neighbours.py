"""The dense neighbour list's rebuild in JAX: what a GPU runs (and a CPU without the compiled kernels).

The list is jax-md's ``Dense`` one, allocated by jax-md (``dem.allocate_neighbours``): ``idx`` (N, K),
each row the j != i within ``reach`` (cutoff + skin, m) of i from the front, empty slots = N. Its
``cell_list_capacity`` C (static) bounds the particles of one cell of jax-md's grid (cells at least
``reach`` wide over ``Box.sides()``), or is None where that grid has fewer than three cells a side
and every particle is a candidate.

jax-md's own rebuild gathers the 27 cells' C slots, measures every candidate twice and compacts
each row by a scatter as wide as its candidates; here each candidate is measured once and the
scatter writes the K slots. Same set per row, another order within it (the histories follow
their partners, not their slots), so forces agree to round-off.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np


def _grid(sides, reach: float):
    """jax-md's cell grid: cells per side (at least ``reach`` wide) and their size (m)."""
    sides = np.asarray(sides, float)
    per_side = np.floor(sides / reach).astype(np.int64)
    return per_side, sides / per_side


_SHIFTS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), np.int64)  # (27, 3)


def candidates(sides, reach: float, cell_capacity, position):
    """(N, M) indices that may lie within ``reach`` of each particle (N where none) and whether a
    cell held more than ``cell_capacity`` particles (then some were missed: an overflow)."""
    n = position.shape[0]
    if cell_capacity is None:
        return jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[None], (n, n)), jnp.asarray(False)
    per_side, size = _grid(sides, reach)
    cell = jnp.floor(jnp.mod(position, jnp.asarray(sides, position.dtype)) / jnp.asarray(size, position.dtype))
    cell = jnp.clip(cell.astype(jnp.int32), 0, jnp.asarray(per_side - 1, jnp.int32))
    stride = np.array([1, per_side[0], per_side[0] * per_side[1]], np.int64)
    flat = jnp.sum(cell * jnp.asarray(stride, jnp.int32), axis=1)
    order = jnp.argsort(flat).astype(jnp.int32)
    count = jnp.zeros(int(np.prod(per_side)), jnp.int32).at[flat].add(1)
    start = jnp.cumsum(count) - count
    # jax-md's grid wraps every axis (bounded ones are padded by 2 reach, so nothing is found across
    # them); at three or more cells a side the 27 shifted cells are distinct.
    around = jnp.mod(cell[:, None, :] + jnp.asarray(_SHIFTS, jnp.int32), jnp.asarray(per_side, jnp.int32))
    around = jnp.sum(around * jnp.asarray(stride, jnp.int32), axis=-1)  # (N, 27)
    slot = jnp.arange(cell_capacity, dtype=jnp.int32)
    held = slot < count[around][..., None]  # (N, 27, C)
    where = jnp.minimum(start[around][..., None] + slot, n - 1)
    found = jnp.where(held, order[where], n).reshape(n, -1)
    return found, jnp.max(count) > cell_capacity


def build(sides, reach: float, cell_capacity, min_image, position, k: int):
    """The (N, k) list for ``position`` (m) and the largest row count (> k: the rows were cut).

    ``min_image(dr)``: the separation on the box's periodic axes. Returns (idx, occupancy, cell
    overflow)."""
    position = jax.lax.stop_gradient(position)
    n = position.shape[0]
    found, cell_overflow = candidates(sides, reach, cell_capacity, position)
    dr = min_image(position[jnp.minimum(found, n - 1)] - position[:, None, :])
    own = jnp.arange(n, dtype=jnp.int32)[:, None]
    near = (found < n) & (found != own) & (jnp.sum(dr * dr, axis=-1) < reach * reach)
    rank = jnp.cumsum(near, axis=1, dtype=jnp.int32)
    slot = jnp.where(near & (rank <= k), rank - 1, k)  # slot k: the discarded column
    idx = jnp.full((n, k + 1), n, jnp.int32).at[own, slot].set(found.astype(jnp.int32), mode="drop")[:, :k]
    return idx, rank[:, -1].max(), cell_overflow
