"""From a configuration to a simulation: the static part, the params, the initial state.

This is the edge between :mod:`cfddem_jax.config` and the physics, which never sees a
``Config``: :func:`static_of` derives the hashable :class:`~cfddem_jax.step.Static` (what is
compiled), :func:`params_of` the traced :class:`~cfddem_jax.params.Params` (every physical
constant), :func:`init` both plus the initial state. :func:`with_params` changes constants by
their configuration keys without recompiling; :func:`ensemble` stacks members for one batched
rollout. The host-side predictions of a configured model (terminal velocity, contact time, ...)
are here too, as they read the configuration.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Dict, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import dem, exchange, fluid
from .config import (Config, ConfigError, check_physical, contact_law, drag_law, get as config_get, keys as config_keys,
                     parse_value, particle_radii_bounds, validate, with_updates)
from .dem import ParticleState
from .drag import sphere_volume
from .fluid import DomainParams, FluidParams, FluidState
from .packing import relaxed_random
from .params import Params, ParticleParams, leaves_with_keys
from .step import Diagnostics, State, Static, Step, stack_states, with_mass


def dtype_of(cfg: Config):
    if cfg.precision == "float64":
        if not jax.config.jax_enable_x64:
            jax.config.update("jax_enable_x64", True)
        return jnp.float64
    return jnp.float32


# ---------------------------------------------------------------------------
# static part


def layout(cfg: Config) -> fluid.Layout:
    dom = cfg.domain
    return fluid.Layout(shape=tuple(dom.cells), spacing=tuple(float(h) for h in dom.spacing), periodic=dom.periodic,
                        kinds=tuple((dom.face(a, 0), dom.face(a, 1)) for a in range(3)),
                        cylinder=0.5 * float(dom.diameter) if dom.shape == "cylinder" else None)


def neighbour_settings(cfg: Config):
    """(cutoff, skin) in m: contacts reach 2 r_max; the list holds pairs within cutoff + skin and is
    rebuilt when a particle has moved skin / 2 (default skin r_min / 2), from the configured radii."""
    r_min, r_max = particle_radii_bounds(cfg)
    skin = cfg.contact.skin if cfg.contact.skin is not None else 0.5 * r_min
    return 2.0 * float(r_max), float(skin)


def box(cfg: Config) -> dem.Box:
    cutoff, skin = neighbour_settings(cfg)
    d = cfg.domain
    return dem.Box(size=tuple(float(s) for s in d.size), periodic=tuple(d.periodic), cutoff=cutoff, skin=skin,
                   cylinder=0.5 * float(d.diameter) if d.shape == "cylinder" else None)


def static_of(cfg: Config) -> Static:
    """The hashable part of ``cfg`` that decides the compiled program."""
    k, f = cfg.coupling, cfg.fluid
    return Static(layout=layout(cfg), box=box(cfg), dt=float(cfg.time.dt), substeps=int(k.substeps), kernel=k.kernel,
                  eps_floor=float(k.eps_floor), advection=f.advection, cg_tol=float(f.cg_tol),
                  cg_maxiter=int(f.cg_maxiter), preconditioner=f.preconditioner, fluid_forces=bool(k.fluid_forces),
                  two_way=bool(k.two_way) and bool(k.fluid_forces), fixed=bool(cfg.particles.fixed),
                  implicit_drag=k.drag == "semi_implicit", pressure_kick=bool(k.pressure_kick),
                  formulation=k.formulation)


def make_step(cfg: Config) -> Step:
    """Build the coupled, jitted step for ``cfg`` (its static part; the constants come as params)."""
    return Step(static_of(validate(cfg)))


# ---------------------------------------------------------------------------
# traced part


def params_of(cfg: Config, dtype=jnp.float32) -> Params:
    """Every physical constant of ``cfg`` as arrays of ``dtype``, under its configuration key."""
    def a(x):
        return jnp.asarray(x, dtype)

    d = cfg.domain
    return Params(fluid=FluidParams(rho=a(cfg.fluid.rho), mu=a(cfg.fluid.mu)),
                  particles=ParticleParams(rho=a(cfg.particles.rho)),
                  contact=contact_law(cfg, dtype), drag=drag_law(cfg, dtype),
                  domain=DomainParams(inlet_velocity=a(d.inlet_velocity), outlet_pressure=a(d.outlet_pressure),
                                      pressure_difference=a(d.pressure_difference)),
                  gravity=a(cfg.gravity))


def param_keys(params: Params):
    """The configuration keys ``params`` holds (``fluid.mu``, ``contact.friction``, ``gravity`` ...)."""
    return [k for k, _ in leaves_with_keys(params)]


def with_params(params: Params, updates, cfg: Optional[Config] = None) -> Params:
    """New params with ``{"fluid.mu": 0.02, "contact.friction": 0.3}`` (configuration keys, numbers or
    the text of ``--set``), range-checked like the configuration (``ConfigError`` naming the key).

    Keys that change what is compiled (``particles.count``, ``contact.model`` ...) are refused: they
    need ``with_updates`` and a new step. With ``cfg`` the updated configuration is also validated
    as a whole (the time-step limits that depend on the constants, e.g. the contact time). On
    ensemble params a value applies to every member (or give one per member).

    The state is not changed: its initial forces, hydrostatic pressure and inlet flow stay those
    ``init`` computed from its configuration's constants, so the first step after a change of, say,
    ``fluid.rho`` starts from the old pressure (the projection corrects it within that step). For
    an initial state of the new constants, ``init(with_updates(cfg, updates))``.
    """
    items = dict(updates.items() if isinstance(updates, dict) else updates)
    known = dict(leaves_with_keys(params))
    for key, value in items.items():
        if key not in known:
            raise ConfigError(key, value, "not a traced constant of these params (changing it recompiles: use "
                              "cfddem_jax.with_updates and make_step); traced: " + ", ".join(known))
        if isinstance(value, str):
            value = parse_value(key, value, (0.0, 0.0, 0.0) if key == "gravity" else 0.0)
        items[key] = value
        if isinstance(value, jax.core.Tracer):
            continue  # a traced value cannot be checked here; the configuration's ranges still apply
        try:
            values = np.asarray(value, float)
        except (TypeError, ValueError):
            raise ConfigError(key, value, "must be a number" + (" triple" if key == "gravity" else "")) from None
        _check_fits(key, value, values.shape, np.shape(known[key]))
        # Ensemble params hold one value per member: each is checked.
        for v in (values.reshape(-1, 3) if key == "gravity" else values.reshape(-1, 1)):
            check_physical(key, tuple(float(x) for x in v) if key == "gravity" else float(v[0]))
    if cfg is not None:
        with_updates(cfg, {k: v for k, v in items.items() if not isinstance(v, jax.core.Tracer)})

    def replace_path(obj, parts, value):
        if not parts:
            old = jnp.asarray(obj)
            return jnp.broadcast_to(jnp.asarray(value, old.dtype), old.shape)
        head, *rest = parts
        return dataclasses.replace(obj, **{head: replace_path(getattr(obj, head), rest, value)})

    for key, value in items.items():
        params = replace_path(params, key.split("."), value)
    return params


def _check_fits(key: str, value, shape, leaf_shape) -> None:
    """A ConfigError naming ``key`` unless a value of ``shape`` can stand for the leaf of ``leaf_shape``
    (one value for every member, or one per member)."""
    single = (3,) if key == "gravity" else ()
    members = leaf_shape[:len(leaf_shape) - len(single)]
    what = "3 numbers (x, y, z) in m/s^2" if key == "gravity" else "one number"
    if tuple(shape) in (single, tuple(leaf_shape)):
        return
    if members:
        raise ConfigError(key, value, f"must be {what}, or {members[0]} of them (one per member)")
    raise ConfigError(key, value, f"must be {what} (these params are not an ensemble)")


# ---------------------------------------------------------------------------
# initial state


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
    slack = 0.5 * (gap - 2.0 * rad) * 0.9  # each site's jitter, per axis
    if cfg.domain.shape == "cylinder":
        return _in_cylinder(cfg, axes, rad, slack, rng, lo, hi)
    counts = [len(x) for x in axes]
    total = int(np.prod(counts)) if all(counts) else 0
    if total < n:
        _too_many(n, total, r_max, lo, hi)
    # Draw site numbers without building the whole lattice (it can be huge for small spheres).
    flat = rng.choice(total, size=n, replace=False) if n else np.zeros(0, int)
    ijk = np.stack(np.unravel_index(flat, counts), -1) if n else np.zeros((0, 3), int)
    chosen = np.stack([axes[a][ijk[:, a]] for a in range(3)], -1) if n else np.zeros((0, 3))
    # Jitter inside each site's slack so the packing is not a perfect lattice.
    chosen = chosen + rng.uniform(-1.0, 1.0, size=(n, 3)) * slack[:, None]
    return chosen, np.zeros((n, 3)), rad


def _too_many(n, total, r_max, lo, hi, where="particles.region"):
    region = tuple(tuple(float(f"{v:.6g}") for v in corner) for corner in (lo, hi))
    raise ConfigError("particles.count", n, f"at most {total} spheres of radius {r_max:g} m fit in {where} {region} "
                                            f"without overlap")


def _in_cylinder(cfg: Config, axes, rad, slack, rng, lo, hi):
    """``initial_particles``' lattice sites kept to those whose spheres, jittered, stay inside the
    cylinder (the x-y sites are few enough to list; the z axis is drawn as in the box)."""
    n, d = len(rad), cfg.domain
    x, y = np.meshgrid(axes[0], axes[1], indexing="ij")
    reach = 0.5 * d.diameter - (float(rad.max()) + math.sqrt(2.0) * float(slack.max()) if n else 0.0) * 1.01
    inside = np.flatnonzero(np.hypot(x - 0.5 * d.size[0], y - 0.5 * d.size[1]).ravel() <= reach)
    total = len(inside) * len(axes[2])
    if total < n:
        _too_many(n, total, float(rad.max()), lo, hi, f"the cylinder of diameter {d.diameter:g} m within "
                                                      f"particles.region")
    flat = rng.choice(total, size=n, replace=False)
    site, k = inside[flat // len(axes[2])], flat % len(axes[2])
    chosen = np.stack([x.ravel()[site], y.ravel()[site], axes[2][k]], -1).reshape(n, 3)
    chosen = chosen + rng.uniform(-1.0, 1.0, size=(n, 3)) * slack[:, None]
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


def bcc_sites(cfg: Config):
    """Centres of a BCC lattice filling ``particles.region`` (whole box if None), numpy (N, 3).

    Corner sites at lo + a (i + 1/4), body centres shifted by a/2, so a region that is a whole
    number of lattice cells holds exactly 2 spheres per a^3 and repeats across periodic faces.
    """
    p = cfg.particles
    a = dem.bcc_lattice_constant(p.radius, p.solid_fraction)
    lo, hi = (np.zeros(3), np.asarray(cfg.domain.size, float)) if p.region is None else \
        (np.asarray(p.region[0], float), np.asarray(p.region[1], float))
    m = np.floor((hi - lo) / a + 1e-9).astype(int)
    grid = np.stack(np.meshgrid(*(np.arange(k) for k in m), indexing="ij"), -1).reshape(-1, 3)
    corners = lo + a * (grid + 0.25)
    sites = np.concatenate([corners, corners + 0.5 * a])
    d = cfg.domain
    if d.shape == "cylinder":  # the sites whose spheres lie inside the cylinder
        rho = np.hypot(sites[:, 0] - 0.5 * d.size[0], sites[:, 1] - 0.5 * d.size[1])
        sites = sites[rho <= 0.5 * d.diameter - p.radius]
    return sites




def jax_cfd_grid(cfg: Config):
    """The jax-cfd ``Grid`` with the same cells and domain (geometry only)."""
    from jax_cfd.base import grids

    return grids.Grid(tuple(cfg.domain.cells), domain=tuple((0.0, float(s)) for s in cfg.domain.size))


def host_cell_centres(cfg: Config):
    """Cell-centre coordinates (i + 1/2) dx_d, three NumPy arrays of shape ``cells`` (m): jax-cfd's
    ``Grid.mesh()`` (a test checks it), built on the host so that the initial fields cost no
    compilation."""
    axes = [(np.arange(n) + 0.5) * (side / n) for side, n in zip(cfg.domain.size, cfg.domain.cells)]
    return tuple(np.meshgrid(*axes, indexing="ij"))


def cell_centres(cfg: Config, dtype=jnp.float32):
    """Cell-centre coordinates, three arrays of shape ``cells`` (m)."""
    return tuple(jnp.asarray(x, dtype) for x in host_cell_centres(cfg))


def hydrostatic_pressure(cfg: Config, dtype):
    """p = rho_f g . (x - x_ref) along bounded axes: zero at the top of the box, or the outlet
    pressure on the outlet. Along a periodic axis gravity is left to drive the flow
    (a periodic pressure cannot balance it). Built on the host (NumPy), handed over as ``dtype``."""
    lay = layout(cfg)
    xs = host_cell_centres(cfg)
    p = np.zeros(lay.shape)
    for d in range(3):
        g = cfg.gravity[d]
        if g == 0.0 or lay.periodic[d]:
            continue
        ref = cfg.domain.size[d] if g < 0 else 0.0
        for side, kind in enumerate(lay.kinds[d]):
            if kind == "outlet":
                ref = 0.0 if side == 0 else cfg.domain.size[d]
        p = p + cfg.fluid.rho * g * (xs[d] - ref)
    if lay.has_outlet:
        p = p + cfg.domain.outlet_pressure
    return jnp.asarray(p, dtype)


def initial_velocity(cfg: Config, dtype):
    """At rest, or plug flow at the inlet speed along the inlet's axis (built on the host)."""
    lay = layout(cfg)
    u = []
    for d in range(3):
        value = 0.0
        if "inlet" in lay.kinds[d]:
            value = (1.0 if lay.kinds[d][0] == "inlet" else -1.0) * cfg.domain.inlet_velocity
        u.append(jnp.asarray(np.full(lay.face_shape(d), value), dtype))
    return fluid.masked(lay, u)  # no flow through a cylinder's closed faces


def initial_particles_state(cfg: Config, dtype, capacity: Optional[int] = None, b: Optional[dem.Box] = None):
    """Particle state and neighbour list (outside jit). ``capacity`` forces a larger list; ``b``
    replaces the configuration's DEM box (its neighbour cutoff and skin)."""
    pos, vel, rad = initial_particles(cfg)
    n = len(pos)
    position = jnp.asarray(pos, dtype)
    radius = jnp.asarray(rad, dtype)
    nbrs = None
    if n >= 2 and not cfg.particles.fixed:  # a fixed bed needs no contact search
        b = b or box(cfg)
        # Room for the densest packing from the start: packing during the run neither overflows the
        # list nor recompiles the step.
        nbrs = dem.allocate_for_packing(b, position, float(np.min(rad)))
        if capacity is not None and capacity > dem.neighbour_capacity(nbrs):
            nbrs = dem.allocate_neighbours(b, position, extra_capacity=capacity - dem.neighbour_capacity(nbrs))
    k = dem.neighbour_capacity(nbrs)
    zeros = jnp.zeros((n, 3), dtype)
    ps = ParticleState(
        position=position, velocity=jnp.asarray(vel, dtype), omega=zeros, force=zeros, drag=zeros, torque=zeros,
        history=jnp.zeros((n, k, 3), dtype),
        wall_history=jnp.zeros((n, dem.wall_slots(box(cfg)), 3), dtype),
        radius=radius, mass=jnp.asarray(cfg.particles.rho * sphere_volume(rad), dtype))
    return ps, nbrs


def _initial_forces(s: Static, ps: ParticleState, nbrs, fl: FluidState, params: Params) -> ParticleState:
    """Contact and drag forces at t = 0, which start the first Verlet half kick."""
    f_d = jnp.zeros_like(ps.velocity)
    if s.fluid_forces:
        u_p, eps_p, _ = s.samples(fl, s.stencil(ps.position), params.domain.outlet_pressure)
        f_d = params.drag(u_p - ps.velocity, eps_p, ps.radius, params.fluid.rho, params.fluid.mu)
    f_c, t_c, hist, whist = dem.contact_forces(s.box, params.contact, ps, nbrs, ps.velocity, ps.omega, 0.0)
    return dataclasses.replace(ps, force=f_c + f_d, drag=f_d, torque=t_c, history=hist, wall_history=whist)


@functools.partial(jax.jit, static_argnums=0)  # one compilation per static part, shared by ensemble members
def _fields_and_forces(s: Static, ps: ParticleState, nbrs, u, p, params: Params):
    dtype = p.dtype
    if ps.position.shape[0] and s.two_way:
        eps, _ = s.voidage(s.stencil(ps.position), sphere_volume(ps.radius))
    else:
        eps = jnp.ones(s.layout.shape, dtype)
    fl = FluidState(u=u, p=p, eps=eps)
    if ps.position.shape[0]:
        ps = _initial_forces(s, with_mass(ps, params), nbrs, fl, params)
    return fl, ps


def init(cfg: Config, capacity: Optional[int] = None, static: Optional[Static] = None):
    """Initial ``(state, params)`` for a validated configuration (runs outside jit).

    ``capacity``: neighbour slots per particle at least; ``static``: the static part to build the
    state for instead of the configuration's own (members of one batch whose radii differ, and so
    their neighbour cutoffs: they share the largest).
    """
    validate(cfg)
    dtype = dtype_of(cfg)
    static = static or static_of(cfg)
    ps, nbrs = initial_particles_state(cfg, dtype, capacity, static.box)
    params = params_of(cfg, dtype)
    fl, ps = _fields_and_forces(static, ps, nbrs, initial_velocity(cfg, dtype), hydrostatic_pressure(cfg, dtype),
                                params)
    state = State(fluid=fl, particles=ps, neighbors=nbrs, time=jnp.zeros((), dtype), steps=jnp.zeros((), jnp.int32),
                  diagnostics=initial_diagnostics(cfg, dtype))
    return state, params


def initial_diagnostics(cfg: Config, dtype) -> Diagnostics:
    """No check tripped yet, with the configuration's limits."""
    return Diagnostics(max_cfl=jnp.zeros((), dtype), eps_clamped=jnp.zeros((), jnp.int32),
                       nonfinite=jnp.zeros((), bool), escaped=jnp.zeros((), bool), overflow=jnp.zeros((), bool),
                       cfl_max=float(cfg.fluid.cfl_max), eps_floor=float(cfg.coupling.eps_floor),
                       on_eps_floor=cfg.coupling.on_eps_floor, spacing=tuple(float(h) for h in cfg.domain.spacing))


# ---------------------------------------------------------------------------
# ensembles


def ensemble(cfg: Config, updates: Sequence[Dict], capacity: Optional[int] = None):
    """Batched ``(state, params)`` of members ``cfg`` updated by each of ``updates`` (dotted keys, as
    ``with_updates``), with a leading member axis, for :func:`cfddem_jax.rollout`.

    Members may differ in any traced constant (``Params``) and in ``particles.seed`` (the random
    initial packing); every other key decides shapes or the compiled program and must be the
    same for all (a ``ConfigError`` names the first that is not). Each member's initial state is
    the one ``init`` gives for its own configuration.
    """
    if not updates:
        raise ConfigError("ensemble", updates, "needs at least one member")
    return ensemble_of([with_updates(cfg, u) for u in updates], capacity)


def ensemble_of(configs: Sequence[Config], capacity: Optional[int] = None):
    """Batched ``(state, params)`` of validated ``configs`` that differ only where members may
    (:func:`member_keys`; a ``ConfigError`` names the first key that differs otherwise)."""
    if not configs:
        raise ConfigError("ensemble", configs, "needs at least one member")
    allowed = member_keys(configs[0])
    for c in configs:
        for key in config_keys(c):
            if key not in allowed and config_get(c, key) != config_get(configs[0], key):
                raise ConfigError(key, config_get(c, key), "cannot differ between ensemble members (it changes a shape, "
                                  "the compiled program, the run's length or output, or is not a constant of the "
                                  "configured laws); members may differ in " + ", ".join(sorted(allowed)))
    return stack_states([init(c, capacity) for c in configs])


def member_keys(cfg: Config) -> frozenset:
    """The keys ensemble members of ``cfg`` may differ in: the traced constants of its params (so
    the configured laws' constants only), the random seed of the initial packing and the initial
    velocities."""
    return frozenset(param_keys(params_of(cfg)) + ["particles.seed", "particles.velocities", "name"])


# ---------------------------------------------------------------------------
# what the configured model predicts (host side)


def _law(cfg: Config):
    return drag_law(cfg, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)


def settling_velocity(cfg: Config, eps: float = 1.0, law=None) -> float:
    """The configured model's uniform-suspension settling speed at voidage ``eps`` (m/s; see
    :func:`cfddem_jax.exchange.settling_velocity`); ``law`` replaces the configured drag law."""
    g = math.sqrt(sum(x * x for x in cfg.gravity))
    return exchange.settling_velocity(law or _law(cfg), cfg.particles.radius, cfg.particles.rho, cfg.fluid.rho,
                                      cfg.fluid.mu, g, eps)


def terminal_velocity(cfg: Config, law=None) -> float:
    """Single-sphere terminal speed (m/s) with the configured drag law: ``settling_velocity`` at eps = 1."""
    return settling_velocity(cfg, 1.0, law)


def drag_coefficient(cfg: Config, speed: float) -> float:
    """C_D of a single sphere (eps = 1) at ``speed`` (m/s) for the configured law."""
    return exchange.drag_coefficient(_law(cfg), speed, cfg.particles.radius, cfg.fluid.rho, cfg.fluid.mu)


def drag_along_slip(cfg: Config, slip: float, eps: float) -> float:
    """The configured law's drag (N) for ``slip`` (m/s) at voidage ``eps``, one sphere of ``particles.radius``."""
    return exchange.drag_along_slip(_law(cfg), slip, eps, cfg.particles.radius, cfg.fluid.rho, cfg.fluid.mu)
