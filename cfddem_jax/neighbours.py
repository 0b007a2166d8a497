"""The dense neighbour list: its allocation on the host, and its rebuild in JAX (what a GPU runs, and
a CPU without the compiled kernels).

The list is jax-md's ``Dense`` one (``dem.allocate_neighbours``): ``idx`` (N, K),
each row the j != i within ``reach`` (cutoff + skin, m) of i from the front, empty slots = N. Its
``cell_list_capacity`` C (static) bounds the particles of one cell of jax-md's grid (cells at least
``reach`` wide over ``Box.sides()``), or is None where that grid has fewer than three cells a side
and every particle is a candidate.

jax-md's own rebuild gathers the 27 cells' C slots, measures every candidate twice and compacts
each row by a scatter as wide as its candidates; here each candidate is measured once and the
scatter writes the K slots. Same set per row, another order within it (the histories follow
their partners, not their slots), so forces agree to round-off.

``allocate`` makes the list jax-md's allocation makes, with the same capacities (K and C from the
largest row and the fullest cell, times the capacity multiplier), from a k-d tree on the host:
jax-md's allocation runs eagerly, op by op, compiling dozens of small programs in every process
(docs/design.md, "Neighbour lists", has the times).
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

import jax
import jax.numpy as jnp

from ._jax_md import load


def _grid(sides, reach: float):
    """jax-md's cell grid: cells per side (at least ``reach`` wide) and their size (m)."""
    sides = np.asarray(sides, float)
    per_side = np.floor(sides / reach).astype(np.int64)
    return per_side, sides / per_side


def _cells(xp, sides, reach: float, position):
    """Each particle's cell of jax-md's grid as jax-md assigns it (truncated, wrapped): its three
    indices and its flat index (x fastest), with the cells per side; ``xp`` numpy or jax.numpy, so
    that the host's capacity and the JAX build count the same cells."""
    per_side, size = _grid(sides, reach)
    cell = xp.mod((position / xp.asarray(size, position.dtype)).astype(xp.int32), xp.asarray(per_side, xp.int32))
    stride = xp.asarray([1, per_side[0], per_side[0] * per_side[1]], xp.int32)
    return cell, xp.sum(cell * stride, axis=1), per_side, stride


_SHIFTS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), np.int64)  # (27, 3)


def candidates(sides, reach: float, cell_capacity, position):
    """(N, M) indices that may lie within ``reach`` of each particle (N where none) and whether a
    cell held more than ``cell_capacity`` particles (then some were missed: an overflow)."""
    n = position.shape[0]
    if cell_capacity is None:
        return jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[None], (n, n)), jnp.asarray(False)
    cell, flat, per_side, stride = _cells(jnp, sides, reach, position)
    order = jnp.argsort(flat).astype(jnp.int32)
    count = jnp.zeros(int(np.prod(per_side)), jnp.int32).at[flat].add(1)
    start = jnp.cumsum(count) - count
    # jax-md's grid wraps every axis (bounded ones are padded by 2 reach, so nothing is found across
    # them); at three or more cells a side the 27 shifted cells are distinct.
    around = jnp.mod(cell[:, None, :] + jnp.asarray(_SHIFTS, jnp.int32), jnp.asarray(per_side, jnp.int32))
    around = jnp.sum(around * stride, axis=-1)  # (N, 27)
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


def uses_cells(sides, reach: float) -> bool:
    """Whether jax-md's list has a cell list for this box: at least three cells a side."""
    return bool(np.all(reach < np.asarray(sides, float) / 3.0))


def _fullest_cell(sides, reach: float, x: np.ndarray) -> int:
    return int(np.bincount(_cells(np, sides, reach, x)[1]).max()) if len(x) else 0


def _pairs(sides, reach: float, x: np.ndarray):
    """Every pair i < j closer than ``reach`` (m) on jax-md's periodic space (bounded axes are padded
    in ``sides``): candidates from a k-d tree, kept by the squared distance in ``x``'s precision
    as jax-md's build measures it (so the same pairs at the edge)."""
    sides = np.asarray(sides, float)
    # The tree wants coordinates in [0, side): the second mod takes a value that rounded up to the
    # side itself back to 0.
    tree = cKDTree(np.mod(x.astype(float), sides) % sides, boxsize=sides)
    ij = tree.query_pairs(reach * (1.0 + 1e-4), output_type="ndarray")
    d = x[ij[:, 1]] - x[ij[:, 0]]
    half = (0.5 * sides).astype(x.dtype)
    d = np.mod(d + half, sides.astype(x.dtype)) - half  # jax-md's periodic displacement
    near = np.sum(d * d, axis=1) < np.asarray(reach * reach, x.dtype)
    return ij[near, 0], ij[near, 1]


def allocate(sides, reach: float, capacity_multiplier: float, update_fn, position, extra_capacity: int = 0,
             capacities=None):
    """The list for ``position`` (m) as jax-md's ``allocate`` makes it, built on the host.

    ``update_fn``: the list's rebuild (jax-md's ``neighbor_list(...).update``); ``extra_capacity``
    more (empty) slots a row. ``capacities`` (K, C): keep those slots a row and that cell capacity
    instead of sizing them from ``position``; the list then says whether they overflow.
    """
    partition = load("partition")[0]
    x = np.asarray(position)
    n = x.shape[0]
    cells = uses_cells(sides, reach)
    i, j = _pairs(sides, reach, x)
    rows, cols = np.concatenate([i, j]), np.concatenate([j, i])
    order = np.lexsort((cols, rows))
    rows, cols = rows[order], cols[order]
    count = np.bincount(rows, minlength=n)
    occupancy = int(count.max()) if n else 0
    fullest = _fullest_cell(sides, reach, x) if cells else 0
    if capacities is None:
        cell_capacity = int(fullest * capacity_multiplier) if cells else None
        width = 27 * cell_capacity if cells else n  # jax-md keeps no more slots than it has candidates
        k = min(int(occupancy * capacity_multiplier), width, n - 1) + extra_capacity
    else:
        k, cell_capacity = capacities
    slot = np.arange(len(rows)) - (np.cumsum(count) - count)[rows]
    keep = slot < k
    idx = np.full((n, k), n, np.int32)
    idx[rows[keep], slot[keep]] = cols[keep]
    error = partition.PartitionError(jnp.zeros((), jnp.uint8))
    error = error.update(partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW, jnp.asarray(occupancy > k))
    if cells:
        error = error.update(partition.PartitionErrorCode.CELL_LIST_OVERFLOW, jnp.asarray(fullest > cell_capacity))
    cell_list_fn = partition.cell_list(jnp.asarray(sides), reach, capacity_multiplier) if cells else None
    return partition.NeighborList(jnp.asarray(idx), jnp.asarray(position), error, cell_capacity, k,
                                  partition.NeighborListFormat.Dense, reach, cell_list_fn, update_fn)
