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
import warnings
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import native, neighbours
from ._jax_md import load
from ._pytree import pytree_dataclass
from ._safe import safe_norm, safe_pow
from .drag import sphere_volume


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
    wall_history: jax.Array  # (N, A, 3) m, tangential spring per plane-wall axis (its nearer wall), then the cylinder's
    radius: jax.Array  # (N,) m
    mass: jax.Array  # (N,) kg, rho_p V: derived from the params, refreshed at the start of every step


# ---------------------------------------------------------------------------
# contact laws: pytrees whose fields are their constants (traced)


def damping_ratio(restitution):
    """-ln e / sqrt(pi^2 + ln^2 e): the linear law's g = 2 c sqrt(m* k) gives restitution e exactly
    for a free pair; Hertz (LIGGGHTS) uses 2 sqrt(5/6) times it, g = c sqrt(S m*)."""
    ln_e = jnp.log(restitution)
    return -ln_e / jnp.sqrt(math.pi**2 + ln_e**2)


class LawConstants(NamedTuple):
    """What the contact force needs of a law, as traced scalars (SI): normal and tangential
    stiffness k_n, k_t (linear, N/m), the damping factor, E* and G* (Hertz, Pa), the friction
    coefficients between particles and with the walls. ``hertz`` is static."""

    k_n: jax.Array
    k_t: jax.Array
    damp: jax.Array
    e_star: jax.Array
    g_star: jax.Array
    friction: jax.Array
    wall_friction: jax.Array
    hertz: bool


def effective_moduli(youngs_modulus, poisson):
    """E* = E / (2 (1 - nu^2)) and G* = G / (2 (2 - nu)), G = E / (2 (1 + nu)), for two bodies of one
    material (Pa); floats or arrays."""
    e_star = youngs_modulus / (2.0 * (1.0 - poisson**2))
    g_star = youngs_modulus / (2.0 * (1.0 + poisson)) / (2.0 * (2.0 - poisson))
    return e_star, g_star


@pytree_dataclass
class LinearContact:
    """Linear spring–dashpot: k_n = ``stiffness`` (N/m), k_t = ``tangential_ratio`` k_n, damping
    from the ``restitution`` e, Coulomb ``friction`` between particles and ``wall_friction``."""

    stiffness: jax.Array
    tangential_ratio: jax.Array
    restitution: jax.Array
    friction: jax.Array
    wall_friction: jax.Array

    def constants(self) -> LawConstants:
        zero = jnp.zeros_like(self.stiffness)
        return LawConstants(self.stiffness, self.stiffness * self.tangential_ratio, damping_ratio(self.restitution),
                            zero, zero, self.friction, self.wall_friction, False)


@pytree_dataclass
class HertzContact:
    """Hertz–Mindlin (no slip) from ``youngs_modulus`` E (Pa) and ``poisson`` nu, LIGGGHTS' damping
    from the ``restitution`` e, Coulomb ``friction`` between particles and ``wall_friction``."""

    youngs_modulus: jax.Array
    poisson: jax.Array
    restitution: jax.Array
    friction: jax.Array
    wall_friction: jax.Array

    def constants(self) -> LawConstants:
        e_star, g_star = effective_moduli(self.youngs_modulus, self.poisson)
        zero = jnp.zeros_like(e_star)
        return LawConstants(zero, zero, 2.0 * math.sqrt(5.0 / 6.0) * damping_ratio(self.restitution), e_star, g_star,
                            self.friction, self.wall_friction, True)


# The configuration's contact.model names; each law's fields are the contact.* keys it takes.
LAWS = {"linear": LinearContact, "hertz": HertzContact}


# ---------------------------------------------------------------------------
# time limits (host side: Python floats in, a float out)


def linear_contact_time(m_eff: float, stiffness: float, restitution: float) -> float:
    """Duration of a linear contact (s): pi / sqrt(k/m* - (g/2m*)^2)."""
    ln_e = math.log(restitution)
    g = 2.0 * math.sqrt(m_eff * stiffness) * (-ln_e) / math.sqrt(math.pi**2 + ln_e**2)  # damping_ratio, in float64
    return math.pi / math.sqrt(stiffness / m_eff - (g / (2.0 * m_eff)) ** 2)


def hertz_contact_time(m_eff: float, r_eff: float, e_star: float, impact_velocity: float) -> float:
    """Duration of a Hertz contact at ``impact_velocity`` (s): 2.87 (m*^2 / (R* E*^2 v))^(1/5)."""
    return 2.87 * (m_eff**2 / (r_eff * e_star**2 * impact_velocity)) ** 0.2


def drag_relaxation_time(mass: float, radius: float, mu: float) -> float:
    """Stokes response time m / (6 pi mu r) (s)."""
    return mass / (6.0 * math.pi * mu * radius)


def bcc_lattice_constant(radius: float, solid_fraction: float) -> float:
    """Cube side a of a body-centred cubic lattice (2 spheres per a^3) at ``solid_fraction`` (m)."""
    return (2.0 * sphere_volume(radius) / solid_fraction) ** (1.0 / 3.0)


# ---------------------------------------------------------------------------
# the box and neighbour lists


@dataclasses.dataclass(frozen=True)
class Box:
    """The DEM's static geometry: the box [0, size] (m), which axes are periodic, and the neighbour
    list's cutoff (2 r_max, m) and skin (m; rebuilt when a particle has moved skin / 2).
    ``cylinder``: the radius (m) of a cylindrical wall inside the box, its axis along z through
    the box's centre (None: the box alone)."""

    size: tuple
    periodic: tuple
    cutoff: float
    skin: float
    cylinder: Optional[float] = None

    @property
    def reach(self) -> float:
        return self.cutoff + self.skin

    @property
    def plane_axes(self) -> tuple:
        """The axes whose two faces are plane DEM walls: the bounded ones, less x and y around a
        cylinder (the box's x and y faces lie outside it; where the cylinder touches them a sphere
        would feel two walls)."""
        return tuple(a for a in bounded_axes(self.periodic) if self.cylinder is None or a == 2)

    @property
    def wall_axes_sides(self) -> tuple:
        return tuple((a, s) for a in bounded_axes(self.periodic) for s in range(2))

    def sides(self):
        """jax-md periodic box: the true side on periodic axes, padded on bounded ones so that no
        pair ever interacts across a wall through the wrap."""
        return tuple(float(s) if per else float(s) + 2.0 * self.reach + 1e-9
                     for s, per in zip(self.size, self.periodic))


@functools.lru_cache(maxsize=32)
def _neighbour_fn(sides: tuple, cutoff: float, skin: float, capacity_multiplier: float):
    partition, space = load("partition", "space")

    displacement, _ = space.periodic(jnp.asarray(sides))
    return partition.neighbor_list(
        displacement, jnp.asarray(sides), cutoff, dr_threshold=skin,
        capacity_multiplier=capacity_multiplier, format=partition.Dense)


_CELL_LIST_FNS: dict = {}


def _shared_cell_list_fn(nbrs):
    """The list with the cell-list functions of every earlier list of its settings.

    jax-md makes new (equivalent) cell-list functions at each allocation; they are static fields
    of the list's pytree, so without this every ``init`` would give a new tree structure and a new
    compilation of the same step.
    """
    key = (nbrs.update_fn, nbrs.cell_size if nbrs.cell_size is None else float(nbrs.cell_size))
    return dataclasses.replace(nbrs, cell_list_fn=_CELL_LIST_FNS.setdefault(key, nbrs.cell_list_fn))


_LAST_LISTS: dict = {}


def _from_last(key, box: Box, position, capacity_multiplier: float):
    """A list for ``position`` with the capacities of the last list allocated under ``key`` (so that
    the step compiled for it is used again); None if none was, or if the new positions overflow it."""
    last = _LAST_LISTS.get(key)
    if last is None:
        return None
    nbrs = _allocate(box, position, 0, capacity_multiplier, (last.max_occupancy, last.cell_list_capacity))
    return None if bool(nbrs.did_buffer_overflow) else nbrs


def allocate_neighbours(box: Box, position, extra_capacity: int = 0, capacity_multiplier: float = 1.5):
    """A jax-md dense neighbour list (outside jit); None for fewer than two particles.

    Where the last list of the same settings and particle count has room for the new positions
    (members of an ensemble, the rows of a calibration), the new list keeps its capacities.
    """
    if position.shape[0] < 2:
        return None
    key = (box.sides(), box.cutoff, box.skin, capacity_multiplier, position.shape, str(position.dtype),
           extra_capacity)
    nbrs = _from_last(key, box, position, capacity_multiplier)
    if nbrs is not None:
        return nbrs
    nbrs = _allocate(box, position, extra_capacity, capacity_multiplier)
    _LAST_LISTS[key] = nbrs
    return nbrs


def _allocate(box: Box, position, extra_capacity: int = 0, capacity_multiplier: float = 1.5, capacities=None):
    """jax-md's allocation of the list, made on the host (``neighbours.allocate``)."""
    nf = _neighbour_fn(box.sides(), box.cutoff, box.skin, capacity_multiplier)
    return _shared_cell_list_fn(neighbours.allocate(box.sides(), box.reach, capacity_multiplier, nf.update, position,
                                                    extra_capacity, capacities))


def _with_slots(nbrs, extra: int):
    """The list with ``extra`` more (empty) slots a row. (jax-md's own ``extra_capacity`` adds them
    to each cell of its cell list too, which ``neighbours.build`` would pay for in every rebuild.)"""
    if extra <= 0:
        return nbrs
    n = nbrs.idx.shape[0]
    idx = jnp.pad(nbrs.idx, ((0, 0), (0, extra)), constant_values=n)
    return dataclasses.replace(nbrs, idx=idx, max_occupancy=nbrs.max_occupancy + extra)


def densest_positions(box: Box, count: int, radius: float) -> np.ndarray:
    """``count`` centres (m) as dense as spheres of ``radius`` can be (face-centred cubic, solid
    fraction 0.74), filling the box from its lower corner, inside the walls: a neighbour list
    allocated on them has the slots and cell capacity of the densest packing a run can reach.
    Where the box holds fewer, the rest repeat the first sites (more capacity, never less)."""
    a = 2.0 * radius * math.sqrt(2.0)  # the FCC cube's side for touching spheres
    size = np.asarray(box.size, float)
    lo = np.where(box.periodic, 0.0, radius)
    span = np.where(box.periodic, size, size - 2.0 * radius)
    cells = np.maximum(np.ceil(span / a).astype(int) + 1, 1)  # the sites past the walls are dropped below
    basis = np.array([(0.0, 0.0, 0.0), (0.5, 0.5, 0.0), (0.5, 0.0, 0.5), (0.0, 0.5, 0.5)]) * a
    grid = np.stack(np.meshgrid(*[np.arange(c) for c in cells[::-1]], indexing="ij"), -1).reshape(-1, 3)[:, ::-1]
    sites = (grid[:, None, :] * a + basis[None]).reshape(-1, 3) + lo  # z outermost: a bed from the floor
    inside = np.where(box.periodic, sites < lo + span - 1e-12, sites <= lo + span + 1e-12)
    sites = sites[np.all(inside, axis=1)]
    sites = sites[np.lexsort((sites[:, 0], sites[:, 1], sites[:, 2]))]  # lowest first: a bed from the floor
    return sites[np.arange(count) % len(sites)]


def allocate_for_packing(box: Box, position, radius: float, capacity_multiplier: float = 1.5):
    """A neighbour list for ``position`` with the capacity of the densest packing of spheres of
    ``radius`` (the smallest) in the box (:func:`densest_positions`), so that it does not overflow,
    and the step built on it is not recompiled, when the particles pack during a run."""
    if position.shape[0] < 2:
        return None
    key = ("packing", box.sides(), box.cutoff, box.skin, capacity_multiplier, position.shape, str(position.dtype),
           float(radius))
    nbrs = _from_last(key, box, position, capacity_multiplier)  # the same capacities fit a new start
    if nbrs is not None:
        return nbrs
    template = jnp.asarray(densest_positions(box, position.shape[0], radius), position.dtype)
    dense = _allocate(box, template, 0, capacity_multiplier)
    now = _allocate(box, position, 0, capacity_multiplier)
    # The larger of each capacity: the cells of the start can be fuller than the lattice's where a
    # cell's alignment catches more sites of the starting arrangement.
    # Both are at least the start's own, so the start's list, widened, is the list of these capacities.
    slots = max(neighbour_capacity(dense), neighbour_capacity(now))
    cells = max(dense.cell_list_capacity or 0, now.cell_list_capacity or 0) or None
    nbrs = dataclasses.replace(_with_slots(now, slots - neighbour_capacity(now)), cell_list_capacity=cells)
    _LAST_LISTS[key] = nbrs
    return nbrs


def reallocate_neighbours(nbrs, position, extra_capacity: int):
    """A new list from an existing one's own settings (outside jit), ``extra_capacity`` more slots."""
    with warnings.catch_warnings():
        # jax-md's dense list writes int64 indices into its int32 array under x64 (a FutureWarning
        # every float64 run would print; the values fit, the list is the same).
        warnings.filterwarnings("ignore", "scatter inputs have incompatible types", FutureWarning)
        allocated = nbrs.update_fn(position, None)
    return _shared_cell_list_fn(_with_slots(allocated, extra_capacity))


def neighbour_capacity(nbrs) -> int:
    return 0 if nbrs is None else int(nbrs.idx.shape[-1])


def remap_history(old_idx, new_idx, history, n):
    """Carry each pair's tangential history from its old slot to its new one."""
    if old_idx.shape[1] == 0:
        return jnp.zeros(new_idx.shape + (3,), history.dtype)
    match = (new_idx[:, :, None] == old_idx[:, None, :]) & (new_idx[:, :, None] < n)
    # A partner sits in at most one old slot: gather from it. An einsum with the match matrix is
    # the same sum, but it multiplies out the whole (N, K, K) matrix (docs/design.md, "Speed on
    # the CPU").
    slot = jnp.argmax(match, axis=-1)
    moved = jnp.take_along_axis(history, slot[..., None], axis=1)
    return jnp.where(jnp.any(match, axis=-1)[..., None], moved, 0.0)


# ---------------------------------------------------------------------------
# forces


def _pair_law(c: LawConstants, overlap, v_n, v_t, xi, m_eff, r_eff, mu):
    """Normal force magnitude (repulsive > 0, acts along -n), tangential force, new history."""
    touching = overlap > 0
    d = jnp.where(touching, overlap, 0.0)
    if not c.hertz:
        k_t = jnp.broadcast_to(c.k_t, d.shape).astype(d.dtype)
        g_n = 2.0 * c.damp * jnp.sqrt(m_eff * c.k_n)
        g_t = 2.0 * c.damp * jnp.sqrt(m_eff * c.k_t)
        f_n = c.k_n * d + g_n * v_n
    else:
        root = safe_pow(r_eff * d, 0.5)  # sqrt(R* delta)
        s_n = 2.0 * c.e_star * root
        k_t = 8.0 * c.g_star * root
        g_n = c.damp * safe_pow(s_n * m_eff, 0.5)
        g_t = c.damp * safe_pow(k_t * m_eff, 0.5)
        f_n = (4.0 / 3.0) * c.e_star * root * d + g_n * v_n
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


def _min_image(dr, box: Box):
    size = jnp.asarray(box.size, dr.dtype)
    per = jnp.asarray(box.periodic)
    return jnp.where(per, dr - size * jnp.round(dr / size), dr)


def pair_forces(box: Box, c: LawConstants, ps: ParticleState, idx, v, omega, dt):
    """Forces, torques and new histories from particle–particle contacts."""
    n_part = ps.position.shape[0]
    valid = idx < n_part
    j = jnp.where(valid, idx, 0)
    x_i = ps.position[:, None, :]
    dr = _min_image(ps.position[j] - x_i, box)  # from i to j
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
    f_n, f_t, xi = _pair_law(c, overlap, v_n, v_t, xi, m_eff, r_eff, c.friction)
    f = -f_n[..., None] * n + f_t
    force = jnp.sum(f, axis=1)
    torque = jnp.sum(jnp.cross(a_i, f_t), axis=1)
    return force, torque, xi


def bounded_axes(periodic) -> tuple:
    """The axes that are not periodic."""
    return tuple(axis for axis in range(3) if not periodic[axis])


def wall_slots(box: Box) -> int:
    """``ParticleState.wall_history``'s slots: one per plane-wall axis, then one for the cylinder."""
    return len(box.plane_axes) + (box.cylinder is not None)


def _wall_law(c: LawConstants, ps: ParticleState, v, omega, dt, n, gap, history):
    """Forces from walls at distance ``gap`` (N, A) m along unit normals ``n`` (N, A, 3) towards
    them (fixed walls of infinite mass, each touched as a plane at its contact point): the sum over
    the A slots of the force (N) and torque (N m) on each sphere, and the slots' new histories."""
    r = ps.radius[:, None]
    overlap = r - gap
    lever = r - 0.5 * jnp.maximum(overlap, 0.0)  # contact point at lever * n from the centre
    v_rel = v[:, None, :] + lever[..., None] * jnp.cross(omega[:, None, :], n)
    v_n = jnp.sum(v_rel * n, axis=-1)
    v_t = v_rel - v_n[..., None] * n
    xi = _tangent_update(history, n, v_t, dt)
    f_n, f_t, xi = _pair_law(c, overlap, v_n, v_t, xi, ps.mass[:, None], r, c.wall_friction)
    force = jnp.sum(-f_n[..., None] * n + f_t, axis=1)
    torque = jnp.sum(lever[..., None] * jnp.cross(n, f_t), axis=1)
    return force, torque, xi


def wall_forces(box: Box, c: LawConstants, ps: ParticleState, v, omega, dt):
    """Forces from the plane walls of the bounded box faces (``box.plane_axes``; walls do not
    move); ``ps.wall_history`` holds their slots only.

    A sphere is narrower than the box (validated), so it touches at most one of the two walls of
    an axis: the nearer one. All bounded axes go through the contact law at once, as (N, A)
    arrays, with one history slot per axis (a sphere crossing the middle is touching neither).
    That is one pass over A <= 3 slots instead of one pass per face, which would run six copies
    of every kernel (docs/design.md, "Speed on the CPU").
    """
    axes = box.plane_axes
    if not axes:
        return jnp.zeros_like(v), jnp.zeros_like(v), ps.wall_history
    sel = np.asarray(axes)
    x = ps.position[:, sel]
    size = jnp.asarray([box.size[axis] for axis in axes], x.dtype)
    high = x > 0.5 * size
    gap = jnp.where(high, size - x, x)
    n = jnp.where(high, 1.0, -1.0)[..., None] * jnp.eye(3, dtype=x.dtype)[sel]  # (N, A, 3), towards the wall
    return _wall_law(c, ps, v, omega, dt, n, gap, ps.wall_history)


def cylinder_forces(box: Box, c: LawConstants, ps: ParticleState, v, omega, dt, history):
    """Forces from the inside of the cylindrical wall of radius ``box.cylinder`` (m), axis along z
    through the box's centre; ``history`` (N, 1, 3) is its slot.

    The wall is touched as the plane tangent at the contact point (R* = r, as LIGGGHTS treats a
    mesh wall): its concave curvature, which would widen the Hertz contact by a factor
    (1 - r / R)^(-1/2) in one direction, is left out.
    """
    centre = jnp.asarray([0.5 * box.size[0], 0.5 * box.size[1]], ps.position.dtype)
    d = ps.position[:, :2] - centre
    rho = safe_norm(d, keepdims=True)  # (N, 1), zero on the axis
    on_axis = rho > 0
    radial = jnp.where(on_axis, d / jnp.where(on_axis, rho, 1.0), jnp.asarray([1.0, 0.0], d.dtype))
    n = jnp.concatenate([radial, jnp.zeros_like(rho)], axis=-1)[:, None, :]  # outwards, towards the wall
    return _wall_law(c, ps, v, omega, dt, n, box.cylinder - rho, history)


def wrap_positions(box: Box, x):
    """Positions moved back into the box along the periodic axes (only those, so that a closed box
    does no work here; a select over all three axes would pass over every position each substep)."""
    axes = [a for a in range(3) if box.periodic[a]]
    if not axes:
        return x
    size = jnp.asarray([box.size[a] for a in axes], x.dtype)
    return x.at[:, np.asarray(axes)].set(jnp.mod(x[:, np.asarray(axes)], size))


def contact_forces(box: Box, law, ps: ParticleState, nbrs, v, omega, dt, use_native: bool = True):
    """All contact forces on the particles; returns (force, torque, history, wall_history).

    ``law``: a contact law (``LinearContact``, ``HertzContact``) whose constants may be traced.
    On the CPU the forces come from the compiled kernels (``native``: the value and its
    reverse-mode derivative) when those are available; on other platforms, and with
    ``use_native=False``, from the JAX laws above, which define them.
    """
    c = law.constants()
    if box.cylinder is None:
        return _box_contact_forces(box, c, ps, nbrs, v, omega, dt, use_native)
    planes = len(box.plane_axes)
    f, t, hist, whist = _box_contact_forces(box, c, dataclasses.replace(ps, wall_history=ps.wall_history[:, :planes]),
                                            nbrs, v, omega, dt, use_native)
    f_c, t_c, chist = cylinder_forces(box, c, ps, v, omega, dt, ps.wall_history[:, planes:])
    return f + f_c, t + t_c, hist, jnp.concatenate([whist, chist], axis=1)


def _box_contact_forces(box: Box, c: LawConstants, ps: ParticleState, nbrs, v, omega, dt, use_native: bool):
    """The pairs' and the plane walls' forces (``ps.wall_history``: the planes' slots)."""
    if nbrs is None:
        f_w, t_w, whist = wall_forces(box, c, ps, v, omega, dt)
        return f_w, t_w, ps.history, whist

    def reference(position, velocity, omega_, history, wall_history, radius, mass, idx, constants):
        c_ = LawConstants(*constants, c.hertz)
        p = dataclasses.replace(ps, position=position, history=history, wall_history=wall_history, radius=radius,
                                mass=mass)
        f_p, t_p, hist = pair_forces(box, c_, p, idx, velocity, omega_, dt)
        f_w, t_w, whist = wall_forces(box, c_, p, velocity, omega_, dt)
        return f_p + f_w, t_p + t_w, hist, whist

    dtype = ps.position.dtype
    constants = jnp.stack([jnp.asarray(x, dtype) for x in c[:7]])
    args = (ps.position, v, omega, ps.history, ps.wall_history, ps.radius, ps.mass, nbrs.idx, constants)
    if use_native and native.usable(dtype, dt):
        return native.contact_forces(box, c.hertz, float(dt), reference, *args)
    return reference(*args)


def _update_on_cpu(box: Box, nbrs, position, history):
    """jax-md's ``nbrs.update`` and the history's remap, done in place by the compiled kernel.

    The same rule as jax-md's: rebuild when a particle has moved more than skin / 2 since the last
    build, and flag an overflow when a row needs more slots than the list has. jax-md's own
    rebuild sorts every candidate of every row, which the kernel's counting-sort cell list does
    not (docs/design.md, "Speed on the CPU", has both timings).
    """
    (partition,) = load("partition")
    idx = nbrs.idx.astype(jnp.int32)
    reference, idx, history, _, occupancy = _in_place_update(box, position, nbrs.reference_position, idx, history)
    error = nbrs.error.update(partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW, occupancy > idx.shape[1])
    nbrs = dataclasses.replace(nbrs, idx=idx.astype(nbrs.idx.dtype), reference_position=reference, error=error)
    return nbrs, history


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _in_place_update(box: Box, position, reference, idx, history):
    return native.update_neighbours(position, reference, idx, history, box.reach, box.skin, box.size, box.periodic)


def _in_place_update_fwd(box, position, reference, idx, history):
    out = _in_place_update(box, position, reference, idx, history)
    return out, (idx, out[1], out[3])


def _history_bar(old_idx, new_idx, rebuilt, history_bar):
    """The history's cotangent back through the remap from ``old_idx`` to ``new_idx`` (where the
    list was rebuilt; otherwise the slots did not move)."""
    n = old_idx.shape[0]

    def through_remap(h):
        return jax.vjp(lambda x: remap_history(old_idx, new_idx, x, n), h)[1](h)[0]

    return jax.lax.cond(rebuilt, through_remap, lambda h: h, history_bar)


def _in_place_update_bwd(box, residuals, cotangents):
    """The history's cotangent back through the remap; the list and the reference positions carry
    none (they only decide when to rebuild)."""
    old_idx, new_idx, rebuilt = residuals
    history_bar = _history_bar(old_idx, new_idx, rebuilt > 0, cotangents[2])
    return (jnp.zeros_like(cotangents[0]), jnp.zeros_like(cotangents[0]), None, history_bar)


_in_place_update.defvjp(_in_place_update_fwd, _in_place_update_bwd)


def _update_in_jax(box: Box, nbrs, position, history):
    """The same rule as the compiled update's, in JAX (``neighbours.build``): rebuild when a particle
    has moved more than skin / 2 since the last build, the histories remapped to the new slots."""
    (partition,) = load("partition")
    idx, reference, history, over, cell_over, _ = _rebuilt_in_jax(box, nbrs.cell_list_capacity, position,
                                                                  nbrs.reference_position, nbrs.idx, history)
    codes = partition.PartitionErrorCode
    error = nbrs.error.update(codes.NEIGHBOR_LIST_OVERFLOW, over).update(codes.CELL_LIST_OVERFLOW, cell_over)
    return dataclasses.replace(nbrs, idx=idx, reference_position=reference, error=error), history


# The remap's derivative by hand: the history's tangent goes through the remap from the old list
# to the new one where the list was rebuilt, under jax.checkpoint, so reverse mode keeps the two
# lists and the flag per substep and recomputes the remap's gather indices and masks. Under
# ``lax.platform_dependent`` the branches' residuals share slots by type, so this branch's would
# otherwise be kept beside the compiled branch's on the CPU too. A JVP rule (not a VJP rule) keeps
# forward mode (jax.jvp, jax.jacfwd) working on this path.
@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _rebuilt_in_jax(box: Box, cell_capacity, position, reference, idx, history):
    n, k = idx.shape
    moved = _min_image(position - reference, box)
    stale = jnp.max(jnp.sum(moved * moved, axis=-1)) > (0.5 * box.skin) ** 2

    def rebuild(x, h):
        new, occupancy, cell_overflow = neighbours.build(box.sides(), box.reach, cell_capacity,
                                                         lambda dr: _min_image(dr, box), x, k)
        new = new.astype(idx.dtype)
        return new, x, remap_history(idx, new, h, n), occupancy > k, cell_overflow, jnp.asarray(True)

    def keep(x, h):
        return idx, reference, h, jnp.asarray(False), jnp.asarray(False), jnp.asarray(False)

    return jax.lax.cond(stale, rebuild, keep, position, history)


@functools.partial(jax.checkpoint, policy=jax.checkpoint_policies.nothing_saveable)
def _remapped(old_idx, new_idx, rebuilt, history):
    n = old_idx.shape[0]
    return jax.lax.cond(rebuilt, lambda h: remap_history(old_idx, new_idx, h, n), lambda h: h, history)


@_rebuilt_in_jax.defjvp
def _rebuilt_in_jax_jvp(box, cell_capacity, primals, tangents):
    position, reference, idx, history = primals
    out = _rebuilt_in_jax(box, cell_capacity, *primals)
    new_idx, _, _, over, cell_over, rebuilt = out

    def none(x):  # the tangent of an integer or boolean output
        return np.zeros(np.shape(x), jax.dtypes.float0)

    # The list and the reference positions only decide when to rebuild: no tangent.
    return out, (none(new_idx), jnp.zeros_like(reference), _remapped(idx, new_idx, rebuilt, tangents[3]), none(over),
                 none(cell_over), none(rebuilt))


def update_neighbours(box: Box, nbrs, position, history):
    """Neighbour-list update (rebuilds only past the skin), with the histories remapped to new slots."""
    if nbrs is None:
        return nbrs, history
    if native.usable(position.dtype, 0.0):
        return jax.lax.platform_dependent(position, history, cpu=lambda x, h: _update_on_cpu(box, nbrs, x, h),
                                          default=lambda x, h: _update_in_jax(box, nbrs, x, h))
    return _update_in_jax(box, nbrs, position, history)


def substep(box: Box, law, ps: ParticleState, nbrs, dt, constant_force, drag_coefficient, u_fluid,
            implicit_drag=False):
    """One velocity-Verlet DEM step.

    ``law``: the contact law. ``constant_force`` (N, 3): forces fixed within the fluid step
    (weight, pressure gradient). The drag is beta (u_fluid - v): ``drag_coefficient(v) -> beta``
    (N,) in kg/s at particle velocity v, ``u_fluid`` (N, 3) the fluid velocity at the particles.

    ``implicit_drag``: each half kick treats the drag backward-Euler, v' = (v + h/2 (a + beta u / m))
    / (1 + h beta / (2 m)) with beta from the velocity the kick starts from, so the step is stable
    and monotone for any h beta / m (a dense bed of fine particles runs at the contact time step).
    Explicit (the default), the drag at the predicted end-of-step velocity enters the second half
    kick, second order but stable only for h beta / m < 2.

    Returns the new state, the neighbour list and the drag impulse the particles received (N s,
    (N, 3)), which the fluid receives with the opposite sign.
    """
    inertia = 0.4 * ps.mass * ps.radius**2
    inv_m = (1.0 / ps.mass)[:, None]
    inv_i = (1.0 / inertia)[:, None]

    def implicit_kick(v, beta, accel):
        rate = (0.5 * dt * beta)[:, None] * inv_m
        return (v + 0.5 * dt * accel + rate * u_fluid) / (1.0 + rate)

    if implicit_drag:
        beta_start = drag_coefficient(ps.velocity)
        accel_old = (ps.force - ps.drag + constant_force) * inv_m  # the drag is not extrapolated
        v_half = implicit_kick(ps.velocity, beta_start, accel_old)
        impulse = 0.5 * dt * beta_start[:, None] * (u_fluid - v_half)
    else:
        v_half = ps.velocity + 0.5 * dt * (ps.force + constant_force) * inv_m
        impulse = 0.5 * dt * ps.drag
    w_half = ps.omega + 0.5 * dt * ps.torque * inv_i
    x_new = wrap_positions(box, ps.position + dt * v_half)
    nbrs, history = update_neighbours(box, nbrs, x_new, ps.history)
    # Velocity-dependent forces (dashpots, friction, drag) see the end-of-step velocity
    # predicted with the old forces; v_half alone would make the damping first-order in dt.
    if implicit_drag:
        v_pred = implicit_kick(v_half, beta_start, accel_old)
    else:
        v_pred = v_half + 0.5 * dt * (ps.force + constant_force) * inv_m
    w_pred = w_half + 0.5 * dt * ps.torque * inv_i
    moved = dataclasses.replace(ps, position=x_new, velocity=v_pred, omega=w_pred, history=history)
    f_c, t_c, history, whist = contact_forces(box, law, moved, nbrs, v_pred, w_pred, dt)
    beta = drag_coefficient(v_pred)
    if implicit_drag:
        v_new = implicit_kick(v_half, beta, (f_c + constant_force) * inv_m)
        f_d = beta[:, None] * (u_fluid - v_new)
    else:
        f_d = beta[:, None] * (u_fluid - v_pred)
        v_new = v_half + 0.5 * dt * (f_c + f_d + constant_force) * inv_m
    impulse = impulse + 0.5 * dt * f_d
    w_new = w_half + 0.5 * dt * t_c * inv_i
    out = dataclasses.replace(ps, position=x_new, velocity=v_new, omega=w_new, force=f_c + f_d, drag=f_d,
                              torque=t_c, history=history, wall_history=whist)
    return out, nbrs, impulse
