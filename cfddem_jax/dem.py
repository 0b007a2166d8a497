"""Soft-sphere DEM: contacts, plane walls, integrator, jax-md neighbour lists.

Contact laws (force on particle i from j, n the unit normal from i to j,
delta the overlap, v_n the approach speed, m* and R* the effective mass and
radius):

* ``linear`` (spring–dashpot, the PFC3D default):
  F_n = -(k_n delta + g_n v_n) n, g_n = 2 sqrt(m* k_n) ln(1/e) / sqrt(pi^2 + ln^2 e)
  (this gives the coefficient of restitution e exactly for a free pair);
  tangential spring k_t = tangential_ratio * k_n with the same damping ratio.
* ``hertz`` (Hertz–Mindlin, no-slip, the LIGGGHTS granular default):
  F_n = 4/3 E* sqrt(R*) delta^3/2 + damping, S_n = 2 E* sqrt(R* delta),
  S_t = 8 G* sqrt(R* delta), g = -2 sqrt(5/6) beta sqrt(S m*),
  beta = ln e / sqrt(ln^2 e + pi^2).

Tangential forces use an elastic spring history xi per contact, rotated
into the current tangent plane every step and truncated at Coulomb's limit
|F_t| <= mu |F_n|. Histories are stored per slot of jax-md's dense
neighbour list and remapped to the new slots when the list is rebuilt, so a
contact's history survives a rebuild.

Integration is velocity Verlet (kick–drift–kick). Forces that are constant
within a fluid step (gravity, the fluid pressure gradient) are added at both
half kicks, so they act exactly; the contact and drag forces from the end of
the previous substep start the next one.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import native
from ._pytree import pytree_dataclass
from ._safe import safe_norm, safe_pow
from .config import Config, ConfigError, particle_radii_bounds


@pytree_dataclass
class ParticleState:
    """Per-particle arrays (SI). ``force`` is the contact + drag force at the current state."""

    position: jax.Array  # (N, 3) m
    velocity: jax.Array  # (N, 3) m/s
    omega: jax.Array  # (N, 3) rad/s
    force: jax.Array  # (N, 3) N, contact + drag (velocity-dependent part)
    drag: jax.Array  # (N, 3) N, the drag part of ``force``
    torque: jax.Array  # (N, 3) N m
    history: jax.Array  # (N, K, 3) m, tangential spring per neighbour slot
    wall_history: jax.Array  # (N, A, 3) m, tangential spring per bounded axis (its nearer wall)
    radius: jax.Array  # (N,) m
    mass: jax.Array  # (N,) kg


def sphere_volume(radius):
    """4/3 pi r^3 (m^3); works on floats and arrays."""
    return (4.0 / 3.0) * math.pi * radius**3


# ---------------------------------------------------------------------------
# material constants and time limits (host side)


def linear_damping(m_eff, k, e):
    """Viscous coefficient giving restitution e for the linear model (kg/s)."""
    ln_e = math.log(e)
    return 2.0 * math.sqrt(m_eff * k) * (-ln_e) / math.sqrt(math.pi**2 + ln_e**2)


def effective_moduli(cfg: Config):
    """E* and G* for two bodies of the same material (Pa)."""
    E, nu = cfg.contact.youngs_modulus, cfg.contact.poisson
    e_star = E / (2.0 * (1.0 - nu**2))
    g_mod = E / (2.0 * (1.0 + nu))
    g_star = g_mod / (2.0 * (2.0 - nu))
    return e_star, g_star


def _smallest_mass(cfg: Config):
    r_min, _ = particle_radii_bounds(cfg)
    return cfg.particles.rho * sphere_volume(r_min), r_min


def contact_time(cfg: Config) -> float:
    """Duration of the shortest particle–particle contact (s).

    linear: t_c = pi / sqrt(k/m* - (g/2m*)^2) with m* = m_min/2;
    hertz: t_c = 2.87 (m*^2 / (R* E*^2 v))^(1/5) at v = contact.impact_velocity.
    """
    m, r = _smallest_mass(cfg)
    m_eff = 0.5 * m
    if cfg.contact.model == "linear":
        k = cfg.contact.stiffness
        g = linear_damping(m_eff, k, cfg.contact.restitution)
        return math.pi / math.sqrt(k / m_eff - (g / (2.0 * m_eff)) ** 2)
    e_star, _ = effective_moduli(cfg)
    r_eff = 0.5 * r
    return 2.87 * (m_eff**2 / (r_eff * e_star**2 * cfg.contact.impact_velocity)) ** 0.2


def drag_relaxation_time(cfg: Config) -> float:
    """Stokes response time m / (6 pi mu r) of the smallest particle (s)."""
    m, r = _smallest_mass(cfg)
    return m / (6.0 * math.pi * cfg.fluid.mu * r)


# ---------------------------------------------------------------------------
# initial particles (host side, at the edge)


def initial_particles(cfg: Config):
    """Positions, velocities, radii as numpy arrays from the configuration."""
    p = cfg.particles
    if p.positions is not None:
        pos = np.asarray(p.positions, float).reshape(-1, 3)
        n = len(pos)
        vel = np.zeros((n, 3)) if p.velocities is None else np.asarray(p.velocities, float).reshape(n, 3)
        if p.radii is not None:
            rad = np.asarray(p.radii, float)
        elif p.radius_range is not None:
            rad = np.random.default_rng(p.seed).uniform(*p.radius_range, size=n)
        else:
            rad = np.full(n, p.radius)
        return pos, vel, rad
    if p.packing == "bcc":
        pos = bcc_sites(cfg)
        return pos, np.zeros_like(pos), np.full(len(pos), p.radius)
    if p.packing == "rsa":
        return _sequential_addition(cfg)
    if p.packing == "relaxed":
        from .packing import relaxed_random

        pos = relaxed_random(cfg)
        return pos, np.zeros_like(pos), np.full(len(pos), p.radius)
    n = p.count
    rng = np.random.default_rng(p.seed)
    if p.radius_range is not None:
        rad = rng.uniform(*p.radius_range, size=n)
    else:
        rad = np.full(n, p.radius)
    r_max = float(rad.max()) if n else p.radius
    size = np.asarray(cfg.domain.size, float)
    lo, hi = (np.zeros(3), size) if p.region is None else (np.asarray(p.region[0]), np.asarray(p.region[1]))
    # Sites of a cubic lattice with spacing 2 r_max (plus 1%) inside the region, kept off the walls.
    gap = 2.02 * r_max
    axes = []
    for a in range(3):
        a_lo = max(lo[a], r_max * 1.01) if not cfg.domain.periodic[a] else lo[a]
        a_hi = min(hi[a], size[a] - r_max * 1.01) if not cfg.domain.periodic[a] else hi[a] - gap
        m = int(math.floor((a_hi - a_lo) / gap)) + 1 if a_hi >= a_lo else 0
        axes.append(a_lo + gap * np.arange(max(m, 0)) + 0.5 * ((a_hi - a_lo) - gap * (max(m, 1) - 1)))
    counts = [len(x) for x in axes]
    total = int(np.prod(counts)) if all(counts) else 0
    if total < n:
        raise ConfigError("particles.count", n,
                          f"at most {total} spheres of radius {r_max:g} m fit in particles.region "
                          f"{tuple(map(tuple, (lo, hi)))} without overlap")
    # Draw site numbers without building the whole lattice (it can be huge for small spheres).
    flat = rng.choice(total, size=n, replace=False) if n else np.zeros(0, int)
    ijk = np.stack(np.unravel_index(flat, counts), -1) if n else np.zeros((0, 3), int)
    chosen = np.stack([axes[a][ijk[:, a]] for a in range(3)], -1) if n else np.zeros((0, 3))
    # Jitter inside each site's slack so the packing is not a perfect lattice.
    slack = 0.5 * (gap - 2.0 * rad)[:, None] * 0.9
    chosen = chosen + rng.uniform(-1.0, 1.0, size=(n, 3)) * slack
    return chosen, np.zeros((n, 3)), rad


def _sequential_addition(cfg: Config, tries: int = 2000):
    """Random sequential addition, largest sphere first, inside ``particles.region`` (numpy)."""
    p = cfg.particles
    rng = np.random.default_rng(p.seed)
    n = p.count
    rad = rng.uniform(*p.radius_range, size=n) if p.radius_range is not None else np.full(n, p.radius)
    rad = np.sort(rad)[::-1]
    size = np.asarray(cfg.domain.size, float)
    lo, hi = (np.zeros(3), size) if p.region is None else (np.asarray(p.region[0]), np.asarray(p.region[1]))
    pos = np.zeros((n, 3))
    for i, r in enumerate(rad):
        # Keep the centre inside the region and clear of bounded walls.
        a = np.where(cfg.domain.periodic, lo, np.maximum(lo, r))
        b = np.where(cfg.domain.periodic, hi, np.minimum(hi, size - r))
        for _ in range(tries):
            x = rng.uniform(a, b)
            d = pos[:i] - x
            d = np.where(cfg.domain.periodic, d - size * np.round(d / size), d)
            if i == 0 or np.all(np.sum(d * d, axis=1) >= (rad[:i] + r) ** 2):
                pos[i] = x
                break
        else:
            raise ConfigError("particles.count", n, f"random sequential addition placed only {i} spheres in "
                              f"particles.region after {tries} tries for the next; use fewer or a larger region")
    return pos, np.zeros((n, 3)), rad


def bcc_lattice_constant(radius: float, solid_fraction: float) -> float:
    """Cube side a of a body-centred cubic lattice (2 spheres per a^3) at ``solid_fraction`` (m)."""
    return (2.0 * sphere_volume(radius) / solid_fraction) ** (1.0 / 3.0)


def bcc_sites(cfg: Config):
    """Centres of a BCC lattice filling ``particles.region`` (whole box if None), numpy (N, 3).

    Corner sites at lo + a (i + 1/4), body centres shifted by a/2, so a region that is a whole
    number of lattice cells holds exactly 2 spheres per a^3 and repeats across periodic faces.
    """
    p = cfg.particles
    a = bcc_lattice_constant(p.radius, p.solid_fraction)
    lo, hi = (np.zeros(3), np.asarray(cfg.domain.size, float)) if p.region is None else \
        (np.asarray(p.region[0], float), np.asarray(p.region[1], float))
    m = np.floor((hi - lo) / a + 1e-9).astype(int)
    grid = np.stack(np.meshgrid(*(np.arange(k) for k in m), indexing="ij"), -1).reshape(-1, 3)
    corners = lo + a * (grid + 0.25)
    return np.concatenate([corners, corners + 0.5 * a])


# ---------------------------------------------------------------------------
# space and neighbour lists


def box_sides(cfg: Config, cutoff: float):
    """jax-md periodic box: the true side on periodic axes, padded on bounded ones
    so that no pair ever interacts across a wall through the wrap."""
    return np.array([s if per else s + 2.0 * cutoff + 1e-9
                     for s, per in zip(cfg.domain.size, cfg.domain.periodic)])


def neighbour_settings(cfg: Config):
    """(cutoff, skin) in m: contacts reach 2 r_max; the list holds pairs within cutoff + skin and is
    rebuilt when a particle has moved skin / 2 (default skin r_min / 2), from the configured radii."""
    r_min, r_max = particle_radii_bounds(cfg)
    skin = cfg.contact.skin if cfg.contact.skin is not None else 0.5 * r_min
    return 2.0 * float(r_max), float(skin)


@functools.lru_cache(maxsize=32)
def _neighbour_fn(sides: tuple, cutoff: float, skin: float, capacity_multiplier: float):
    from jax_md import partition, space  # imported here: jax_md's import takes seconds

    displacement, _ = space.periodic(jnp.asarray(sides))
    return partition.neighbor_list(
        displacement, jnp.asarray(sides), cutoff, dr_threshold=skin,
        capacity_multiplier=capacity_multiplier, format=partition.Dense)


def neighbour_fn(cfg: Config, capacity_multiplier=1.5):
    cutoff, skin = neighbour_settings(cfg)
    sides = tuple(float(s) for s in box_sides(cfg, cutoff + skin))
    return _neighbour_fn(sides, cutoff, skin, capacity_multiplier)


def allocate_neighbours(cfg: Config, position, extra_capacity: int = 0):
    """A jax-md dense neighbour list (outside jit); None for fewer than two particles."""
    if position.shape[0] < 2:
        return None
    nf = neighbour_fn(cfg)
    return nf.allocate(position, extra_capacity=extra_capacity)


def neighbour_capacity(nbrs) -> int:
    return 0 if nbrs is None else int(nbrs.idx.shape[1])


def remap_history(old_idx, new_idx, history, n):
    """Carry each pair's tangential history from its old slot to its new one."""
    if old_idx.shape[1] == 0:
        return jnp.zeros(new_idx.shape + (3,), history.dtype)
    match = (new_idx[:, :, None] == old_idx[:, None, :]) & (new_idx[:, :, None] < n)
    # A partner sits in at most one old slot: gather from it (an einsum with the match matrix is
    # the same sum, but 13.6 ms against ~1 ms at N = 20,216, K = 9 here).
    slot = jnp.argmax(match, axis=-1)
    moved = jnp.take_along_axis(history, slot[..., None], axis=1)
    return jnp.where(jnp.any(match, axis=-1)[..., None], moved, 0.0)


# ---------------------------------------------------------------------------
# forces


@dataclasses.dataclass(frozen=True)
class ContactModel:
    """Static contact constants (closed over by the step)."""

    model: str
    periodic: tuple
    size: tuple
    wall_axes_sides: tuple
    k_n: float
    k_t: float
    restitution: float
    friction: float
    wall_friction: float
    e_star: float
    g_star: float
    reach: float  # m, the neighbour list's radius (cutoff + skin)
    skin: float  # m


def contact_model(cfg: Config) -> ContactModel:
    c = cfg.contact
    e_star, g_star = effective_moduli(cfg)
    cutoff, skin = neighbour_settings(cfg)
    walls = tuple((a, s) for a in bounded_axes(cfg.domain.periodic) for s in range(2))
    return ContactModel(
        model=c.model, periodic=tuple(cfg.domain.periodic), size=tuple(float(s) for s in cfg.domain.size),
        wall_axes_sides=walls, k_n=float(c.stiffness), k_t=float(c.stiffness * c.tangential_ratio),
        restitution=float(c.restitution), friction=float(c.friction), wall_friction=float(c.wall_friction),
        e_star=e_star, g_star=g_star, reach=cutoff + skin, skin=skin)


def _beta(e):
    ln_e = math.log(e)
    return ln_e / math.sqrt(ln_e**2 + math.pi**2)


def damping_factor(cm: ContactModel) -> float:
    """The law's dimensionless damping factor: g = 2 c sqrt(m* k) (linear), g = c sqrt(S m*) (hertz)."""
    if cm.model == "linear":
        ln_e = math.log(cm.restitution)
        return -ln_e / math.sqrt(math.pi**2 + ln_e**2)
    return -2.0 * math.sqrt(5.0 / 6.0) * _beta(cm.restitution)


def _pair_law(cm: ContactModel, overlap, v_n, v_t, xi, m_eff, r_eff, mu):
    """Normal force magnitude (repulsive > 0, acts along -n), tangential force, new history."""
    touching = overlap > 0
    d = jnp.where(touching, overlap, 0.0)
    c = damping_factor(cm)
    if cm.model == "linear":
        k_t = jnp.full_like(d, cm.k_t)
        g_n = 2.0 * c * jnp.sqrt(m_eff * cm.k_n)
        g_t = 2.0 * c * jnp.sqrt(m_eff * cm.k_t)
        f_n = cm.k_n * d + g_n * v_n
    else:
        root = safe_pow(r_eff * d, 0.5)  # sqrt(R* delta)
        s_n = 2.0 * cm.e_star * root
        k_t = 8.0 * cm.g_star * root
        g_n = c * safe_pow(s_n * m_eff, 0.5)
        g_t = c * safe_pow(k_t * m_eff, 0.5)
        f_n = (4.0 / 3.0) * cm.e_star * root * d + g_n * v_n
    f_n = jnp.where(touching, f_n, 0.0)
    f_t = -k_t[..., None] * xi - g_t[..., None] * v_t
    ft_mag = safe_norm(f_t)
    limit = mu * jnp.abs(f_n)
    sliding = ft_mag > limit
    f_t = f_t * jnp.where(sliding, limit / jnp.where(sliding, ft_mag, 1.0), 1.0)[..., None]
    # While sliding, the spring holds what the Coulomb force allows (LIGGGHTS' rule).
    k_safe = jnp.where(k_t > 0, k_t, 1.0)[..., None]
    xi = jnp.where(sliding[..., None], -(f_t + g_t[..., None] * v_t) / k_safe, xi)
    f_t = jnp.where(touching[..., None], f_t, 0.0)
    xi = jnp.where(touching[..., None], xi, 0.0)
    return f_n, f_t, xi


def _tangent_update(xi, n, v_t, dt):
    """Rotate the history into the current tangent plane (keeping its length) and add v_t dt."""
    xi_len = safe_norm(xi, keepdims=True)
    xi_proj = xi - jnp.sum(xi * n, axis=-1, keepdims=True) * n
    proj_len = safe_norm(xi_proj, keepdims=True)
    safe = proj_len > 0
    xi_rot = jnp.where(safe, xi_proj * xi_len / jnp.where(safe, proj_len, 1.0), 0.0)
    return xi_rot + v_t * dt


def _min_image(dr, cm: ContactModel):
    size = jnp.asarray(cm.size, dr.dtype)
    per = jnp.asarray(cm.periodic)
    return jnp.where(per, dr - size * jnp.round(dr / size), dr)


def pair_forces(cm: ContactModel, ps: ParticleState, idx, v, omega, dt):
    """Forces, torques and new histories from particle–particle contacts."""
    n_part = ps.position.shape[0]
    valid = idx < n_part
    j = jnp.where(valid, idx, 0)
    x_i = ps.position[:, None, :]
    dr = _min_image(ps.position[j] - x_i, cm)  # from i to j
    dist2 = jnp.sum(dr * dr, axis=-1)
    pos = dist2 > 0
    dist = jnp.where(pos, jnp.sqrt(jnp.where(pos, dist2, 1.0)), 1.0)
    n = dr / dist[..., None]
    r_i = ps.radius[:, None]
    r_j = ps.radius[j]
    overlap = jnp.where(valid & pos, r_i + r_j - dist, -1.0)
    m_i = ps.mass[:, None]
    m_j = ps.mass[j]
    m_eff = m_i * m_j / (m_i + m_j)
    r_eff = r_i * r_j / (r_i + r_j)
    a_i = (r_i - 0.5 * jnp.maximum(overlap, 0.0))[..., None] * n
    a_j = -(r_j - 0.5 * jnp.maximum(overlap, 0.0))[..., None] * n
    v_rel = (v[:, None, :] + jnp.cross(omega[:, None, :], a_i)) - (v[j] + jnp.cross(omega[j], a_j))
    v_n = jnp.sum(v_rel * n, axis=-1)
    v_t = v_rel - v_n[..., None] * n
    xi = _tangent_update(ps.history, n, v_t, dt)
    f_n, f_t, xi = _pair_law(cm, overlap, v_n, v_t, xi, m_eff, r_eff, cm.friction)
    f = -f_n[..., None] * n + f_t
    force = jnp.sum(f, axis=1)
    torque = jnp.sum(jnp.cross(a_i, f_t), axis=1)
    return force, torque, xi


def bounded_axes(periodic) -> tuple:
    """The axes with walls (not periodic); ``ParticleState.wall_history`` has a slot for each."""
    return tuple(axis for axis in range(3) if not periodic[axis])


def wall_forces(cm: ContactModel, ps: ParticleState, v, omega, dt):
    """Forces from the plane walls of the bounded box faces (walls do not move).

    A sphere is narrower than the box (validated), so it touches at most one of the two walls of
    an axis: the nearer one. All bounded axes go through the contact law at once, as (N, A)
    arrays, with one history slot per axis (a sphere crossing the middle is touching neither).
    That is one pass over A <= 3 slots instead of one pass per face (six copies of every kernel:
    3.0 ms -> 1.6 ms per substep for the 20,216 spheres of ``cfddem bench dem`` here).
    """
    axes = bounded_axes(cm.periodic)
    if not axes:
        return jnp.zeros_like(v), jnp.zeros_like(v), ps.wall_history
    sel = np.asarray(axes)
    x = ps.position[:, sel]
    size = jnp.asarray([cm.size[axis] for axis in axes], x.dtype)
    high = x > 0.5 * size
    gap = jnp.where(high, size - x, x)
    n = jnp.where(high, 1.0, -1.0)[..., None] * jnp.eye(3, dtype=x.dtype)[sel]  # (N, A, 3), towards the wall
    r = ps.radius[:, None]
    overlap = r - gap
    lever = r - 0.5 * jnp.maximum(overlap, 0.0)  # contact point at lever * n from the centre
    v_rel = v[:, None, :] + lever[..., None] * jnp.cross(omega[:, None, :], n)
    v_n = jnp.sum(v_rel * n, axis=-1)
    v_t = v_rel - v_n[..., None] * n
    xi = _tangent_update(ps.wall_history, n, v_t, dt)
    f_n, f_t, xi = _pair_law(cm, overlap, v_n, v_t, xi, ps.mass[:, None], r, cm.wall_friction)
    force = jnp.sum(-f_n[..., None] * n + f_t, axis=1)
    torque = jnp.sum(lever[..., None] * jnp.cross(n, f_t), axis=1)
    return force, torque, xi


def wrap_positions(cm: ContactModel, x):
    """Positions moved back into the box along the periodic axes (only those: a select over all
    three axes cost 0.2 ms per substep at N = 20,216 in a closed box)."""
    axes = [a for a in range(3) if cm.periodic[a]]
    if not axes:
        return x
    size = jnp.asarray([cm.size[a] for a in axes], x.dtype)
    return x.at[:, np.asarray(axes)].set(jnp.mod(x[:, np.asarray(axes)], size))


def contact_forces(cm: ContactModel, ps: ParticleState, nbrs, v, omega, dt, use_native: bool = True):
    """All contact forces on the particles; returns (force, torque, history, wall_history).

    On the CPU they come from the compiled kernels (``native``: the value and its reverse-mode
    derivative) when those are available; on other platforms, and with ``use_native=False``, from
    the JAX laws above, which define them.
    """
    if nbrs is None:
        f_w, t_w, whist = wall_forces(cm, ps, v, omega, dt)
        return f_w, t_w, ps.history, whist

    def reference(position, velocity, omega_, history, wall_history, radius, mass, idx):
        p = dataclasses.replace(ps, position=position, history=history, wall_history=wall_history, radius=radius,
                                mass=mass)
        f_p, t_p, hist = pair_forces(cm, p, idx, velocity, omega_, dt)
        f_w, t_w, whist = wall_forces(cm, p, velocity, omega_, dt)
        return f_p + f_w, t_p + t_w, hist, whist

    args = (ps.position, v, omega, ps.history, ps.wall_history, ps.radius, ps.mass, nbrs.idx)
    if use_native and native.usable(ps.position.dtype, dt):
        return native.contact_forces(cm, damping_factor(cm), float(dt), reference, *args)
    return reference(*args)


def _rebuild_on_cpu(cm: ContactModel, nbrs, position):
    """jax-md's ``nbrs.update`` with the rebuild done by the compiled cell list (``native``).

    The same rule as jax-md's: rebuild when a particle has moved more than skin / 2 since the last
    build, and flag an overflow when a row needs more slots than the list has. jax-md's own
    rebuild sorts every candidate of every row: 178-244 ms at N = 20,216 here, against 3-6 ms.
    """
    from jax_md.partition import PartitionErrorCode

    moved = _min_image(position - nbrs.reference_position, cm)
    far = jnp.max(jnp.sum(moved * moved, axis=-1)) > (0.5 * cm.skin) ** 2

    def rebuild(_):
        idx, occupancy = native.neighbour_list(position, nbrs.idx.shape[1], cm.reach, cm.size, cm.periodic)
        return idx.astype(nbrs.idx.dtype), position, occupancy > nbrs.idx.shape[1]

    def keep(_):
        return nbrs.idx, nbrs.reference_position, jnp.zeros((), bool)

    idx, reference, overflow = jax.lax.cond(far, rebuild, keep, None)
    error = nbrs.error.update(PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW, overflow)
    return dataclasses.replace(nbrs, idx=idx, reference_position=reference, error=error), far


def _jax_md_update(nbrs, position):
    new = nbrs.update(position)
    return new, jnp.any(new.idx != nbrs.idx)


def update_neighbours(cm: ContactModel, nbrs, position, history):
    """Neighbour-list update (rebuilds only past the skin), with the histories remapped to new slots."""
    if nbrs is None:
        return nbrs, history
    if native.usable(position.dtype, 0.0):
        new, changed = jax.lax.platform_dependent(position, cpu=lambda x: _rebuild_on_cpu(cm, nbrs, x),
                                                  default=lambda x: _jax_md_update(nbrs, x))
    else:
        new, changed = _jax_md_update(nbrs, position)
    history = jax.lax.cond(changed, lambda h: remap_history(nbrs.idx, new.idx, h, position.shape[0]),
                           lambda h: h, history)
    return new, history


def substep(cm: ContactModel, ps: ParticleState, nbrs, dt, constant_force, drag_fn):
    """One velocity-Verlet DEM step.

    ``constant_force`` (N, 3): forces fixed within the fluid step (weight,
    pressure gradient). ``drag_fn(v) -> (N, 3)``: drag at particle velocity v.
    Returns the new state, neighbour list and the drag force at the end.
    """
    inertia = 0.4 * ps.mass * ps.radius**2
    inv_m = (1.0 / ps.mass)[:, None]
    inv_i = (1.0 / inertia)[:, None]
    v_half = ps.velocity + 0.5 * dt * (ps.force + constant_force) * inv_m
    w_half = ps.omega + 0.5 * dt * ps.torque * inv_i
    x_new = wrap_positions(cm, ps.position + dt * v_half)
    nbrs, history = update_neighbours(cm, nbrs, x_new, ps.history)
    # Velocity-dependent forces (dashpots, friction, drag) see the end-of-step velocity
    # predicted with the old forces; v_half alone would make the damping first-order in dt.
    v_pred = v_half + 0.5 * dt * (ps.force + constant_force) * inv_m
    w_pred = w_half + 0.5 * dt * ps.torque * inv_i
    moved = dataclasses.replace(ps, position=x_new, velocity=v_pred, omega=w_pred, history=history)
    f_c, t_c, history, whist = contact_forces(cm, moved, nbrs, v_pred, w_pred, dt)
    f_d = drag_fn(v_pred)
    force = f_c + f_d
    v_new = v_half + 0.5 * dt * (force + constant_force) * inv_m
    w_new = w_half + 0.5 * dt * t_c * inv_i
    out = dataclasses.replace(ps, position=x_new, velocity=v_new, omega=w_new, force=force, drag=f_d,
                              torque=t_c, history=history, wall_history=whist)
    return out, nbrs, f_d


def initial_state(cfg: Config, dtype, capacity: Optional[int] = None):
    """Particle state and neighbour list (outside jit). ``capacity`` forces a larger list."""
    pos, vel, rad = initial_particles(cfg)
    n = len(pos)
    position = jnp.asarray(pos, dtype)
    radius = jnp.asarray(rad, dtype)
    nbrs = None
    if n >= 2 and not cfg.particles.fixed:  # a fixed bed needs no contact search
        nbrs = allocate_neighbours(cfg, position)
        if capacity is not None and capacity > neighbour_capacity(nbrs):
            nbrs = allocate_neighbours(cfg, position, extra_capacity=capacity - neighbour_capacity(nbrs))
    k = neighbour_capacity(nbrs)
    zeros = jnp.zeros((n, 3), dtype)
    ps = ParticleState(
        position=position, velocity=jnp.asarray(vel, dtype), omega=zeros, force=zeros, drag=zeros, torque=zeros,
        history=jnp.zeros((n, k, 3), dtype),
        wall_history=jnp.zeros((n, len(bounded_axes(cfg.domain.periodic)), 3), dtype),
        radius=radius, mass=jnp.asarray(cfg.particles.rho * sphere_volume(rad), dtype))
    return ps, nbrs
