"""Dense random packings of equal spheres made before a run (outside jit, once per case).

``relaxed_random`` is the protocol of O'Hern et al. (2003, Phys. Rev. E 68, 011306) below
jamming: centres drawn uniformly in the region at the requested solid fraction, then the
overlaps removed by FIRE minimisation (Bitzek et al. 2006) of a harmonic overlap energy with
jax-md. Below random close packing (~0.64) the minimum has zero energy, so the result has no
overlaps and exactly the solid fraction asked for, with a liquid-like (random) structure.
"""

from __future__ import annotations

import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._jax_md import load
from .config import Config, ConfigError


def _key(cfg: Config):
    """The packing problem in units of the diameter (12 significant digits), so that boxes of the
    same shape in diameters (e.g. the calibration boxes of two particle sizes) share one packing."""
    p, d = cfg.particles, cfg.domain
    diameter = 2.0 * p.radius
    size = np.asarray(d.size, float)
    lo, hi = (np.zeros(3), size) if p.region is None else (np.asarray(p.region[0], float),
                                                           np.asarray(p.region[1], float))

    def scaled(x):
        return tuple(float(f"{v / diameter:.12g}") for v in x)

    cylinder = None if d.shape != "cylinder" else scaled((0.5 * d.diameter, 0.5 * d.size[0], 0.5 * d.size[1]))
    return (p.solid_fraction, p.seed, scaled(lo), scaled(hi), scaled(size), tuple(d.periodic), cylinder)


def _count(key) -> int:
    solid_fraction, _, lo, hi, _, _, cylinder = key
    return int(round(solid_fraction * _volume(lo, hi, cylinder) / (math.pi / 6.0)))


def _volume(lo, hi, cylinder, samples: int = 2000) -> float:
    """The region's volume, inside the cylinder (radius, centre x, centre y) where there is one: its
    cross-section summed on a ``samples``^2 grid of midpoints (relative error about 1e-4)."""
    box = float(np.prod(np.subtract(hi, lo)))
    if cylinder is None:
        return box
    radius, cx, cy = cylinder
    x = lo[0] + (np.arange(samples) + 0.5) * (hi[0] - lo[0]) / samples
    y = lo[1] + (np.arange(samples) + 0.5) * (hi[1] - lo[1]) / samples
    inside = np.hypot(x[:, None] - cx, y[None, :] - cy) < radius
    return box * float(inside.mean())


def relaxed_count(cfg: Config) -> int:
    """Number of spheres that fill ``particles.region`` at ``particles.solid_fraction``."""
    return _count(_key(cfg))


def relaxed_random(cfg: Config, max_iterations: int = 20000, chunk: int = 100):
    """Centres (N, 3) of a random packing of ``particles.radius`` spheres at ``particles.solid_fraction``.

    Centres stay inside ``particles.region`` (and a radius clear of bounded walls, and of a
    cylinder's wall, where the solid fraction is of the region's part inside the cylinder);
    periodic axes wrap. Raises ConfigError if the overlaps cannot be removed (solid fraction too
    high).
    """
    with warnings.catch_warnings():
        # jax-md's FIRE asks for float64 sums; without x64 they are float32, which is enough here.
        warnings.filterwarnings("ignore", message="Explicitly requested dtype", category=UserWarning)
        return _relaxed_random(_key(cfg), max_iterations, chunk) * (2.0 * cfg.particles.radius)


@functools.lru_cache(maxsize=8)
def _relaxed_random(key, max_iterations, chunk):
    """Centres in diameters (sigma = 1) for ``_key``'s problem."""
    energy, minimize, space = load("energy", "minimize", "space")

    solid_fraction, seed, lo, hi, size, periodic, cylinder = key
    lo, hi, size = np.asarray(lo), np.asarray(hi), np.asarray(size)
    radius = 0.5
    n = _count(key)
    per = np.asarray(periodic, bool)
    # Work in units of the diameter (sigma = 1). A periodic axis the region spans is free;
    # elsewhere centres are held in [a, b] by a harmonic wall on the centre.
    free = per & np.isclose(lo, 0.0) & np.isclose(hi, size)
    a = np.where(per, lo, np.maximum(lo, radius))
    b = np.where(per, hi, np.minimum(hi, size - radius))
    sides = np.where(per, size, size + 2.0 + 1e-9)
    displacement, shift = space.periodic(jnp.asarray(sides))
    neighbor_fn, pair_energy = energy.soft_sphere_neighbor_list(
        displacement, jnp.asarray(sides), sigma=1.0, dr_threshold=0.3, capacity_multiplier=1.5)
    a_, b_, bound = jnp.asarray(a), jnp.asarray(b), jnp.asarray(~free)
    # A cylinder holds the centres within R - 1/2 of its axis by the same harmonic wall, radially.
    reach, axis = (None, None) if cylinder is None else (cylinder[0] - radius, np.asarray(cylinder[1:]))

    def total_energy(x, neighbor):
        outside = jnp.where(bound, jnp.maximum(a_ - x, 0.0) + jnp.maximum(x - b_, 0.0), 0.0)
        e = pair_energy(x, neighbor) + 0.5 * jnp.sum(outside**2)
        if reach is not None:
            off = x[:, :2] - jnp.asarray(axis)
            rho = jnp.sqrt(jnp.sum(off * off, axis=-1) + 1e-30)
            e = e + 0.5 * jnp.sum(jnp.maximum(rho - reach, 0.0) ** 2)
        return e

    def plain(nbrs):
        # jax-md keeps the cell size as an Array among the list's static fields; jax-md's inner
        # jit then compares it with the one cached by an earlier packing (Array == Array is no
        # bool) and the second packing in a process failed. A float compares.
        return nbrs.set(cell_size=float(nbrs.cell_size))

    init_fn, apply_fn = minimize.fire_descent(total_energy, shift, dt_start=0.05, dt_max=0.2)
    rng = np.random.default_rng(seed)
    if reach is None:
        start = rng.uniform(a, b, size=(n, 3))
    else:  # uniform in the region's part inside the cylinder, by rejection
        start = np.zeros((0, 3))
        while len(start) < n:
            draw = rng.uniform(a, b, size=(2 * n + 16, 3))
            start = np.concatenate([start, draw[np.hypot(*(draw[:, :2] - axis).T) <= reach]])[:n]
    x = jnp.asarray(start)
    nbrs = plain(neighbor_fn.allocate(x))

    @jax.jit
    def run(state, nbrs):
        def body(_, carry):
            state, nbrs = carry
            nbrs = plain(nbrs.update(state.position))
            return apply_fn(state, neighbor=nbrs), nbrs

        state, nbrs = jax.lax.fori_loop(0, chunk, body, (state, nbrs))
        return state, nbrs, total_energy(state.position, nbrs)

    state = jax.jit(init_fn)(x, neighbor=nbrs)  # one compilation, not one per eager operation
    # Stop when even a single pair would overlap by less than 1e-4 of a diameter.
    tolerance = 0.5 * 1e-4**2
    for _ in range(0, max_iterations, chunk):
        new_state, new_nbrs, e = run(state, nbrs)
        if new_nbrs.did_buffer_overflow:
            nbrs = plain(neighbor_fn.allocate(state.position))
            continue
        state, nbrs = new_state, new_nbrs
        if float(e) < tolerance:
            break
    else:
        raise ConfigError("particles.solid_fraction", solid_fraction,
                          f"overlaps remain after {max_iterations} relaxation steps; a random packing "
                          "needs a solid fraction below about 0.6")
    pos = np.asarray(state.position, float)
    pos = np.where(free, np.mod(pos, sides), np.clip(pos, a, b))
    if reach is not None:  # the last of the tolerated overlap with the wall, taken back to it
        off = pos[:, :2] - axis
        rho = np.hypot(off[:, 0], off[:, 1])
        pos[:, :2] = axis + off * np.minimum(1.0, reach / np.maximum(rho, 1e-300))[:, None]
    pos.setflags(write=False)  # cached: callers get scaled copies
    return pos


def periodic_cube(count: int, side: float, seed: int, tolerance: float = 1e-4, max_iterations: int = 100000):
    """Centres (count, 3), in diameters, of a random packing of equal spheres (diameter 1) in a
    periodic cube of ``side`` diameters: the protocol of :func:`relaxed_random` (uniform centres,
    then the harmonic overlap energy minimised) with all pairs by the minimum image and heavy-ball
    gradient steps, compiled once per ``count`` and run for any side and seed. Small boxes (the
    calibration's) only: the pair sum is count^2. Raises ConfigError if an overlap of more than
    ``tolerance`` diameters remains after ``max_iterations`` steps.
    """
    x = np.random.default_rng(seed).uniform(0.0, side, size=(count, 3))
    pos, worst = _cube_relaxer(count, tolerance, max_iterations)(jnp.asarray(x), jnp.asarray(float(side)))
    if not float(worst) < tolerance:
        raise ConfigError("particles.solid_fraction", count * math.pi / 6.0 / side**3,
                          f"overlaps of {float(worst):.2g} diameters remain after {max_iterations} relaxation steps; "
                          "a random packing needs a solid fraction below about 0.6")
    return np.mod(np.asarray(pos, float), side)


@functools.lru_cache(maxsize=None)
def _cube_relaxer(count, tolerance, max_iterations):
    def overlaps(x, side):
        d = x[:, None, :] - x[None, :, :]
        d = d - side * jnp.round(d / side)
        r = jnp.sqrt(jnp.sum(d * d, axis=-1) + 4.0 * jnp.eye(count, dtype=x.dtype))  # no self-pair
        return jnp.maximum(1.0 - r, 0.0)

    force = jax.grad(lambda x, side: -0.25 * jnp.sum(overlaps(x, side) ** 2))

    @jax.jit
    def relax(x, side):
        # Step 0.05 against stiffness 1 and at most ~12 contacts, momentum 0.8: stable and brisk.
        def body(carry):
            x, v, k, _ = carry
            v = 0.8 * v + 0.05 * force(x, side)
            return x + v, v, k + 1, jnp.max(overlaps(x + v, side))

        def going(carry):
            return (carry[3] >= tolerance) & (carry[2] < max_iterations)

        x, _, _, worst = jax.lax.while_loop(going, body, (x, jnp.zeros_like(x), 0, jnp.max(overlaps(x, side))))
        return x, worst

    return relax
