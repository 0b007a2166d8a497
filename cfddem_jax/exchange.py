"""Fluid–particle exchange: deposition, interpolation, the suspension force balance.

One cell-centred kernel serves both directions. ``deposit`` spreads a
per-particle quantity onto cells with weights w_ic (sum_c w_ic = 1);
``interpolate`` gathers a cell field with the same weights. Face fields
reach particles as their cell averages, and cell sources reach the faces
as face averages, so deposition and interpolation are exact transposes of
each other and the momentum exchanged balances to round-off in a periodic
box (see :mod:`cfddem_jax.step`).

Kernels: ``trilinear`` (cloud-in-cell over the 8 nearest cell centres,
continuous in position, so gradients with respect to positions exist) and
``centroid`` (the whole particle in the cell holding its centre). Next to a
bounded face the kernel coordinate is clamped to the outermost cell centre,
so no volume leaks out of the domain.

The drag laws are in :mod:`cfddem_jax.drag`; ``settling_velocity`` below is what a law predicts
for a uniform suspension (host side, plain numbers).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .correlations import bisect
from .drag import reynolds, sphere_volume  # noqa: F401  (reynolds: part of this module's interface)

# ---------------------------------------------------------------------------
# deposition kernel


class Stencil(NamedTuple):
    """Cell indices (N, K, 3) and weights (N, K) of each particle's kernel."""

    index: jax.Array
    weight: jax.Array


def stencil(position, shape, spacing, periodic, kernel="trilinear", open_cells=None) -> Stencil:
    """Kernel of each particle at ``position`` (N, 3), m. ``open_cells`` (cells, bool; the fluid's
    cells inside a cylinder): the trilinear weights on the others are moved onto the open ones in
    proportion (still summing to 1), so no particle volume or force lands outside the fluid."""
    n = jnp.asarray(shape)
    h = jnp.asarray(spacing, position.dtype)
    per = jnp.asarray(periodic)
    if kernel == "centroid":
        cell = jnp.floor(position / h).astype(jnp.int32)
        cell = jnp.where(per, jnp.mod(cell, n), jnp.clip(cell, 0, n - 1))
        return Stencil(cell[:, None, :], jnp.ones(position.shape[:1] + (1,), position.dtype))
    s = position / h - 0.5
    # Bounded axes: clamp to the outermost cell centres (no weight outside the box).
    s = jnp.where(per, s, jnp.clip(s, 0.0, (n - 1).astype(position.dtype)))
    i0 = jnp.floor(s)
    i0 = jnp.where(per, i0, jnp.minimum(i0, (n - 2).astype(position.dtype)))
    f = s - i0
    i0 = i0.astype(jnp.int32)
    idx, wts = [], []
    for corner in range(8):
        off = jnp.array([(corner >> a) & 1 for a in range(3)], jnp.int32)
        cell = i0 + off
        cell = jnp.where(per, jnp.mod(cell, n), cell)
        w = jnp.prod(jnp.where(off == 1, f, 1.0 - f), axis=-1)
        idx.append(cell)
        wts.append(w)
    index, weight = jnp.stack(idx, axis=1), jnp.stack(wts, axis=1)
    if open_cells is not None:
        weight = weight * jnp.asarray(open_cells)[index[..., 0], index[..., 1], index[..., 2]]
        total = jnp.sum(weight, axis=1, keepdims=True)
        weight = weight / jnp.where(total > 0, total, 1.0)
    return Stencil(index, weight)


def deposit(st: Stencil, values, shape):
    """Sum per-particle ``values`` (N,) or (N, C) onto cells -> shape or shape + (C,)."""
    extra = values.shape[1:]
    w = st.weight.reshape(st.weight.shape + (1,) * len(extra))
    contrib = w * values[:, None]
    out = jnp.zeros(tuple(shape) + extra, values.dtype)
    i = st.index
    return out.at[i[..., 0], i[..., 1], i[..., 2]].add(contrib)


def interpolate(st: Stencil, field):
    """Gather a cell field (shape or shape + (C,)) at the particles -> (N,) or (N, C)."""
    i = st.index
    vals = field[i[..., 0], i[..., 1], i[..., 2]]
    w = st.weight.reshape(st.weight.shape + (1,) * (vals.ndim - 2))
    return jnp.sum(w * vals, axis=1)


def voidage(st: Stencil, volume, shape, cell_volume, floor):
    """eps = 1 - sum_i w_ic V_i / dV, clamped at ``floor``; also the number of clamped cells."""
    raw = 1.0 - deposit(st, volume, shape) / cell_volume
    clamped = jnp.sum(raw < floor)
    return jnp.maximum(raw, floor), clamped


# The host-side helpers below call the law through these jitted functions: eagerly, each of the
# law's operations would be compiled on its own (about a hundred small compilations per process).
@jax.jit
def _force_along_z(law, speed, eps, radius, rho, mu):
    """z component of ``law``'s drag (N, (n,)) for slips ``speed`` (m/s, (n,)) along z at voidages ``eps``."""
    slip = jnp.zeros(speed.shape + (3,), speed.dtype).at[:, 2].set(speed)
    return law(slip, eps, jnp.full_like(speed, radius), rho, mu)[:, 2]


@jax.jit
def _slope_along_z(law, speed, eps, radius, rho, mu):
    """d F_z / d slip_z (kg/s, (n,)) of ``law`` at slips ``speed`` along z and voidages ``eps``."""
    _, slope = jax.jvp(lambda v: _force_along_z(law, v, eps, radius, rho, mu), (speed,), (jnp.ones_like(speed),))
    return slope


def host_dtype():
    """The dtype of host-side evaluations: float64 where JAX has it enabled."""
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def uniform_balance(law, u, eps, radius, rho_p, rho_f, mu, gravity):
    """Traced: F_drag(slip = u / eps, eps) - eps V g |rho_p - rho_f| (N) for one sphere of ``radius``
    (m) at voidage ``eps``, ``u`` the superficial slip (m/s), ``gravity`` its magnitude (m/s^2).

    Zero where ``law`` holds a uniform suspension with the pressure gradient carrying the mixture's
    weight: spheres settling at ``u`` in a closed vessel (no net volume flux, so the fluid's
    interstitial slip is u / eps), or a bed at rest in a superficial flow ``u`` (its expansion)."""
    eps = jnp.asarray(eps)
    speed = jnp.reshape(u / eps, (1,))
    drag = _force_along_z(law, speed, jnp.reshape(eps, (1,)).astype(speed.dtype), radius, rho_f, mu)[0]
    return drag - eps * sphere_volume(radius) * gravity * jnp.abs(rho_p - rho_f)


_uniform_balance_host = jax.jit(uniform_balance)


def uniform_balance_host(law, u: float, eps: float, radius: float, rho_p: float, rho_f: float, mu: float,
                         gravity: float) -> float:
    """:func:`uniform_balance` evaluated on the host (N)."""
    dtype = host_dtype()
    return float(_uniform_balance_host(law, jnp.asarray(u, dtype), jnp.asarray(eps, dtype), radius,
                                       jnp.asarray(rho_p, dtype), jnp.asarray(rho_f, dtype), jnp.asarray(mu, dtype),
                                       jnp.asarray(gravity, dtype)))


def drag_along_slip(law, slip: float, eps: float, radius: float, rho: float, mu: float) -> float:
    """Magnitude of ``law``'s drag for a slip ``slip`` (m/s) along z at voidage ``eps`` (N, host side)."""
    dtype = host_dtype()
    force = _force_along_z(law, jnp.asarray([slip], dtype), jnp.asarray([eps], dtype), radius, rho, mu)
    return float(np.asarray(force)[0])


def drag_slopes(law, radius: float, rho: float, mu: float, eps, slips) -> np.ndarray:
    """d|F|/d|u - v| (kg/s) of ``law`` for a sphere of ``radius`` at each voidage of ``eps`` (rows)
    and slip speed of ``slips`` (m/s, columns), host side: the rates m / tau at which drag relaxes
    a slip."""
    dtype = host_dtype()
    e, u = (np.ravel(x) for x in np.meshgrid(np.asarray(eps, float), np.asarray(slips, float), indexing="ij"))
    slope = _slope_along_z(law, jnp.asarray(u, dtype), jnp.asarray(e, dtype), radius, rho, mu)
    return np.asarray(slope, float).reshape(len(eps), len(slips))


def drag_coefficient(law, speed: float, radius: float, rho: float, mu: float) -> float:
    """C_D of a single sphere (eps = 1) at ``speed`` (m/s) for ``law`` (host side)."""
    return drag_along_slip(law, speed, 1.0, radius, rho, mu) / (0.5 * rho * math.pi * radius**2 * speed**2)


def settling_velocity(law, radius: float, rho_p: float, rho_f: float, mu: float, gravity: float, eps: float = 1.0,
                      iterations: int = 200) -> float:
    """Steady settling speed u (m/s) of a uniform suspension at voidage ``eps`` in a closed vessel,
    for spheres of ``radius`` (m) and density ``rho_p`` in a fluid of ``rho_f``, ``mu`` under
    gravity of magnitude ``gravity`` (m/s^2).

    With no net volume flux the fluid rises at (1 - eps) u / eps, so the slip is u / eps, and
    the pressure gradient carries the mixture's weight, so drag balances eps V g (rho_p - rho_f):

        F_drag(slip = u / eps, eps) = eps V g (rho_p - rho_f).

    At eps = 1 this is the single-sphere terminal velocity,
    v_t = sqrt(4 g D (rho_p - rho_f) / (3 rho_f C_D(Re))). Solved by bisection with ``law`` (and
    its slip convention), so it is the prediction of the model, whatever the closure.
    """
    def residual(u):
        return uniform_balance_host(law, u, eps, radius, rho_p, rho_f, mu, gravity)

    return bisect(residual, 0.0, 1.0, grow=True, iterations=iterations)
