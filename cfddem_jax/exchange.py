"""Fluid–particle exchange: deposition, interpolation, drag laws, coupling forces.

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

Drag laws share one signature ``law(slip, eps, radius, rho, mu, params) ->
force`` with ``slip = u_fluid - v_particle`` (interstitial, m/s, shape
(N, 3)), ``eps`` the voidage at the particle, ``radius`` (m) and the fluid
density and viscosity; the force (N) is on the particle. All of them are
safe at zero slip: value and gradient are finite (the "double where" form).
"""

from __future__ import annotations

import math
from typing import Callable, Dict, NamedTuple

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass
from ._safe import safe_norm, safe_pow
from .config import Config
from .dem import sphere_volume


@pytree_dataclass
class DragParams:
    """Traced drag constants: Di Felice chi = a - b exp(-(c - log10 Re)^2/2), C_D = (d + e/sqrt(Re))^2."""

    a: jax.Array
    b: jax.Array
    c: jax.Array
    d: jax.Array
    e: jax.Array


@pytree_dataclass
class Params:
    """Everything a gradient may flow through."""

    drag: DragParams


def params_from_config(cfg: Config, dtype) -> Params:
    g = cfg.drag
    return Params(drag=DragParams(*(jnp.asarray(getattr(g, k), dtype) for k in "abcde")))


# ---------------------------------------------------------------------------
# deposition kernel


class Stencil(NamedTuple):
    """Cell indices (N, K, 3) and weights (N, K) of each particle's kernel."""

    index: jax.Array
    weight: jax.Array


def stencil(position, shape, spacing, periodic, kernel="trilinear") -> Stencil:
    """Kernel of each particle at ``position`` (N, 3), m."""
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
    return Stencil(jnp.stack(idx, axis=1), jnp.stack(wts, axis=1))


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


def reynolds(speed, radius, rho, mu):
    """Particle Reynolds number Re_p = 2 rho r |U| / mu."""
    return 2.0 * rho * radius * speed / mu


# ---------------------------------------------------------------------------
# drag laws


def di_felice_chi(re, p: DragParams):
    """chi = a - b exp(-(c - log10 Re)^2 / 2); chi -> a as Re -> 0."""
    pos = re > 0
    log_re = jnp.log10(jnp.where(pos, re, 1.0))
    return jnp.where(pos, p.a - p.b * jnp.exp(-0.5 * (p.c - log_re) ** 2), p.a)


def _di_felice(slip_kind):
    def law(slip, eps, radius, rho, mu, params: Params):
        p = params.drag
        u = slip * eps[:, None] if slip_kind == "superficial" else slip
        speed = safe_norm(u)
        re = reynolds(speed, radius, rho, mu)
        # C_D |U| = (d sqrt|U| + e sqrt(mu / (2 rho r)))^2: finite as |U| -> 0.
        root = safe_pow(speed, 0.5)
        cd_speed = (p.d * root + p.e * jnp.sqrt(mu / (2.0 * rho * radius))) ** 2
        chi = di_felice_chi(re, p)
        coeff = 0.5 * rho * math.pi * radius**2 * cd_speed * eps ** (-chi)
        return coeff[:, None] * u

    law.__doc__ = (f"Di Felice (1994), {slip_kind} slip: F = 1/2 rho C_D pi r^2 |U| U eps^-chi, "
                   "C_D = (d + e/sqrt(Re))^2, Re = 2 rho r |U| / mu.")
    return law


def stokes(slip, eps, radius, rho, mu, params):
    """Stokes drag F = 6 pi mu r (u - v) (no voidage correction)."""
    return (6.0 * math.pi * mu * radius)[:, None] * slip


def _schiller_naumann_cd_speed(speed, radius, rho, mu):
    """C_D |U| for Schiller–Naumann (1933): C_D = 24/Re (1 + 0.15 Re^0.687) for Re < 1000, else 0.44."""
    re = reynolds(speed, radius, rho, mu)
    low = 24.0 * mu / (2.0 * rho * radius) * (1.0 + 0.15 * safe_pow(re, 0.687))
    return jnp.where(re < 1000.0, low, 0.44 * speed)


def schiller_naumann(slip, eps, radius, rho, mu, params):
    """Schiller–Naumann single-sphere drag, F = 1/2 rho C_D pi r^2 |U| U (no voidage correction)."""
    speed = safe_norm(slip)
    coeff = 0.5 * rho * math.pi * radius**2 * _schiller_naumann_cd_speed(speed, radius, rho, mu)
    return coeff[:, None] * slip


def gidaspow(slip, eps, radius, rho, mu, params):
    """Gidaspow (1994): Ergun for eps < 0.8, Wen–Yu above; F = V_p beta (u - v) / (1 - eps).

    Ergun:  beta = 150 (1-eps)^2 mu / (eps d^2) + 1.75 (1-eps) rho |u-v| / d
    Wen–Yu: beta = 3/4 C_D eps (1-eps) rho |u-v| / d eps^-2.65,
            C_D = 24/(eps Re)(1 + 0.15 (eps Re)^0.687) (eps Re < 1000), 0.44 above.
    Dividing by (1 - eps) first keeps the single-particle limit eps -> 1 finite.
    """
    d = 2.0 * radius
    speed = safe_norm(slip)
    volume = sphere_volume(radius)
    beta_ergun = 150.0 * (1.0 - eps) * mu / (eps * d**2) + 1.75 * rho * speed / d
    cd_speed = _schiller_naumann_cd_speed(eps * speed, radius, rho, mu) / eps  # C_D(eps Re) |u - v|
    beta_wen_yu = 0.75 * cd_speed * eps * rho / d * eps ** (-2.65)
    beta = jnp.where(eps < 0.8, beta_ergun, beta_wen_yu)  # both already divided by (1 - eps)
    return (volume * beta)[:, None] * slip


DRAG_LAWS: Dict[str, Callable] = {
    "di_felice_superficial": _di_felice("superficial"),
    "di_felice_interstitial": _di_felice("interstitial"),
    "stokes": stokes,
    "schiller_naumann": schiller_naumann,
    "gidaspow": gidaspow,
}


def drag_law(name: str, slip_convention: str = "superficial") -> Callable:
    """The registered law ``name``; ``di_felice`` comes in the two slip conventions."""
    return DRAG_LAWS[f"di_felice_{slip_convention}" if name == "di_felice" else name]


def _drag_along_slip(cfg: Config, slip: float, eps: float, params: Params | None) -> float:
    """Magnitude of the configured law's drag for a slip ``slip`` (m/s) along z at voidage ``eps`` (N)."""
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    params = params or params_from_config(cfg, dtype)
    law = drag_law(cfg.drag.law, cfg.drag.slip)
    f = law(jnp.array([[0.0, 0.0, slip]], dtype), jnp.array([eps], dtype), jnp.array([cfg.particles.radius], dtype),
            cfg.fluid.rho, cfg.fluid.mu, params)
    return float(f[0, 2])


def drag_coefficient(cfg: Config, speed: float, params: Params | None = None) -> float:
    """C_D of a single sphere (eps = 1) at ``speed`` (m/s) for the configured law (host side)."""
    r = float(cfg.particles.radius)
    return _drag_along_slip(cfg, speed, 1.0, params) / (0.5 * cfg.fluid.rho * math.pi * r**2 * speed**2)


def settling_velocity(cfg: Config, eps: float = 1.0, params: Params | None = None, iterations: int = 200) -> float:
    """Steady settling speed u (m/s) of a uniform suspension at voidage ``eps`` in a closed vessel.

    With no net volume flux the fluid rises at (1 - eps) u / eps, so the slip is u / eps, and
    the pressure gradient carries the mixture's weight, so drag balances eps V g (rho_p - rho_f):

        F_drag(slip = u / eps, eps) = eps V g (rho_p - rho_f).

    At eps = 1 this is the single-sphere terminal velocity,
    v_t = sqrt(4 g D (rho_p - rho_f) / (3 rho_f C_D(Re))). Solved by bisection with the
    configured law (and convention), so it is the prediction of the model, whatever the closure.
    """
    g = math.sqrt(sum(x * x for x in cfg.gravity))
    r = cfg.particles.radius
    weight = eps * sphere_volume(r) * g * abs(cfg.particles.rho - cfg.fluid.rho)

    def residual(u):
        return _drag_along_slip(cfg, u / eps, eps, params) - weight

    lo, hi = 0.0, 1.0
    while residual(hi) < 0:
        hi *= 2.0
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if residual(mid) < 0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def terminal_velocity(cfg: Config, params: Params | None = None) -> float:
    """Single-sphere terminal speed (m/s) with the configured drag law: ``settling_velocity`` at eps = 1."""
    return settling_velocity(cfg, 1.0, params)
