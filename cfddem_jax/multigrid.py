"""A geometric multigrid V-cycle for the projection's Poisson problem, used as the CG's preconditioner.

The operator is the positive graph Laplacian of the cell grid,

    (L phi)_i = sum over the faces f of cell i of c_f (phi_i - phi_nb(f)),

with one conductance c_f (1/m^2, w_f / h^2 for the face weight w_f) per face: an interior face joins two
cells, a boundary face joins its cell to a ghost at phi = 0 (c_f = 0 on walls and inlets, where the
projection's gradient vanishes; 2 w_f / h^2 on outlets, half a cell from phi = 0); along a periodic
axis face i joins cell i - 1 to cell i. :func:`cfddem_jax.fluid.face_conductances` builds them.

Coarsening aggregates each pair of cells along every axis longer than one cell (an odd count
leaves the last cell alone), so any grid coarsens, 2 x 30 x 90 as well as 64^3. The coarse operator
is Galerkin's, P^T L P for the piecewise-constant prolongation P: a coarse face's conductance is the
sum of the fine faces it covers, faces inside an aggregate drop out, and the boundary conditions
carry over without being restated. Restriction is P^T (the sum over an aggregate). Damped Jacobi
smooths, the same sweeps before and after the coarse correction, so the V-cycle is a symmetric
positive definite operator and CG may use it. Where L is singular (no outlet: the all-Neumann
problem) the caller projects the constants out of the V-cycle's input and output
(:func:`cfddem_jax.fluid.pressure_preconditioner`).
"""

from __future__ import annotations

import dataclasses
from typing import List, Sequence, Tuple

import jax.numpy as jnp
from jax import lax

Conductances = Tuple  # three face arrays, one per axis

_OMEGA = 0.8  # Jacobi damping, a little under the isotropic 7-point optimum 6/7 (design.md)
_SWEEPS = 2  # before and after each coarse correction


@dataclasses.dataclass(frozen=True)
class _Level:
    """One grid of the hierarchy: its shape, each cell's lower and upper face conductance per axis,
    the diagonal of L and its safe inverse."""

    shape: Tuple[int, int, int]
    lower: tuple
    upper: tuple
    diag: jnp.ndarray
    inv: jnp.ndarray


def _pair_sum(a, axis):
    """Sum of each pair of entries along ``axis`` (the last entry alone when the count is odd)."""
    n = a.shape[axis]
    m = (n + 1) // 2
    if 2 * m != n:
        pad = [(0, 0)] * a.ndim
        pad[axis] = (0, 1)
        a = jnp.pad(a, pad)
    shape = a.shape[:axis] + (m, 2) + a.shape[axis + 1:]
    return a.reshape(shape).sum(axis=axis + 1)


def _repeat(a, axis, n):
    """Each coarse entry along ``axis`` copied onto its aggregate of the ``n`` fine cells."""
    return jnp.repeat(a, 2, axis=axis)[(slice(None),) * axis + (slice(0, n),)]


def _coarse_faces(c, d, n, periodic):
    """The faces of axis d that bound aggregates along d: every second face, and the last
    boundary face of a bounded axis."""
    m = (n + 1) // 2
    every_second = c[(slice(None),) * d + (slice(0, 2 * m - 1, 2),)]
    if periodic:
        return every_second
    return jnp.concatenate([every_second, c[(slice(None),) * d + (slice(n, n + 1),)]], axis=d)


def coarsen(conductances: Conductances, shape, periodic) -> Tuple[Conductances, Tuple[int, int, int]]:
    """Galerkin coarse conductances of the next level and its shape."""
    coarse = list(conductances)
    for a in range(3):
        n = shape[a]
        if n == 1:
            continue
        for d in range(3):
            coarse[d] = _coarse_faces(coarse[d], d, n, periodic[d]) if d == a else _pair_sum(coarse[d], a)
    new_shape = tuple((n + 1) // 2 for n in shape)
    return tuple(coarse), new_shape


def _neighbour_weights(conductances: Conductances, shape, periodic):
    """Per axis, the conductance of each cell's lower and upper face (cell-shaped arrays; zero for
    a one-cell periodic axis, whose faces join the cell to itself)."""
    lower, upper = [], []
    for d in range(3):
        c = conductances[d]
        n = shape[d]
        if periodic[d]:
            lo, hi = (c, jnp.roll(c, -1, d)) if n > 1 else (jnp.zeros_like(c), jnp.zeros_like(c))
        else:
            lo = c[(slice(None),) * d + (slice(0, n),)]
            hi = c[(slice(None),) * d + (slice(1, n + 1),)]
        lower.append(lo)
        upper.append(hi)
    return tuple(lower), tuple(upper)


def _padded(phi, periodic):
    """phi with one ghost layer per side: its periodic image, or 0 beyond a bounded axis."""
    for d in range(3):
        pad = [(0, 0)] * 3
        pad[d] = (1, 1)
        phi = jnp.pad(phi, pad, mode="wrap" if periodic[d] else "constant")
    return phi


def _level(conductances: Conductances, shape, periodic) -> _Level:
    lower, upper = _neighbour_weights(conductances, shape, periodic)
    diag = sum(lower) + sum(upper)
    return _Level(tuple(shape), lower, upper, diag, jnp.where(diag > 0, 1.0 / jnp.where(diag > 0, diag, 1.0), 0.0))


def _apply(lv: _Level, phi, periodic):
    p = _padded(phi, periodic)
    n = phi.shape
    out = lv.diag * phi
    for d in range(3):
        def shifted(k):
            return p[tuple(slice(k, k + n[a]) if a == d else slice(1, 1 + n[a]) for a in range(3))]
        out = out - lv.lower[d] * shifted(0) - lv.upper[d] * shifted(2)
    return out


def apply(conductances: Conductances, phi, periodic):
    """L phi, the positive operator of the module docstring."""
    return _apply(_level(conductances, phi.shape, periodic), phi, periodic)


def diagonal(conductances: Conductances, shape, periodic):
    """The diagonal of L: the sum of the conductances of each cell's faces."""
    return _level(conductances, shape, periodic).diag


def inverse_diagonal(conductances: Conductances, shape, periodic):
    """1 / diag(L), and 0 for a cell with no conductance at all (the Jacobi preconditioner)."""
    return _level(conductances, shape, periodic).inv


def restrict(r, shape):
    """P^T r: the sum over each aggregate of the grid ``shape`` (the next level's right-hand side)."""
    for a in range(3):
        if shape[a] > 1:
            r = _pair_sum(r, a)
    return r


def prolong(e, shape):
    """P e: each coarse value copied onto its aggregate of the grid ``shape``."""
    for a in range(3):
        if shape[a] > 1:
            e = _repeat(e, a, shape[a])
    return e


def hierarchy(conductances: Conductances, shape, periodic) -> List[_Level]:
    """The levels, finest first, down to a single cell."""
    levels = [_level(conductances, shape, periodic)]
    while any(n > 1 for n in levels[-1].shape):
        conductances, shape = coarsen(conductances, levels[-1].shape, periodic)
        levels.append(_level(conductances, shape, periodic))
    return levels


def _smooth(lv, b, x, periodic, sweeps):
    """``sweeps`` damped Jacobi sweeps on L x = b. A loop, not unrolled: its result is written out,
    where XLA would otherwise fuse each sweep's stencil into every consumer and recompute it
    there, level after level (docs/design.md)."""
    def sweep(_, x):
        return x + _OMEGA * lv.inv * (b - _apply(lv, x, periodic))

    return lax.fori_loop(0, sweeps, sweep, x)


def v_cycle(levels: Sequence[_Level], b, periodic, level: int = 0):
    """One V-cycle from x = 0 for L x = b: an approximation of L^{-1} b (SPD in b)."""
    lv = levels[level]
    if level == len(levels) - 1:
        return lv.inv * b  # one cell: L is its diagonal (0 where singular, the all-Neumann case)
    x = _smooth(lv, b, _OMEGA * lv.inv * b, periodic, _SWEEPS - 1)
    ec = v_cycle(levels, restrict(b - _apply(lv, x, periodic), lv.shape), periodic, level + 1)
    return _smooth(lv, b, x + prolong(ec, lv.shape), periodic, _SWEEPS)
