"""The coupled step and rollouts.

One fluid step of length dt contains ``coupling.substeps`` DEM substeps:

1. the voidage eps^k of the particles at x^k is in the state;
2. u, eps and grad p are interpolated to the particles once (kernel at x^k);
3. the DEM substeps run in a ``lax.scan`` with the fluid frozen; drag is
   recomputed every substep from the particle's own velocity;
4. the drag impulse the particles received is deposited (kernel at x^k) as
   the reaction f_pf, averaged over the fluid step, and reaches the faces as
   eps_f times the face average of f_pf / eps (:func:`cfddem_jax.fluid.drag_to_faces`);
5. the particles at x^{k+1} give eps^{k+1}; the fluid advances one step
   (:func:`cfddem_jax.fluid.advance`), and the particles receive the
   pressure-increment force -V grad(p^{k+1} - p^k) over dt, so that the
   pressure force on particles and fluid together is -grad p^{k+1} summed
   over the box: zero in a periodic box, hence exact momentum balance; with
   it, over dt, the force of the sub-cell gradient that step 4 adds to the
   fluid (:func:`cfddem_jax.fluid.pressure_gradient_correction`).

That is model A, the default (``coupling.formulation``). In model B the particles feel drag over
eps and buoyancy -rho_f V g and no pressure gradient (:meth:`Static.particle_drag`), the fluid the
whole -grad p + rho_f g and the reaction's plain face average, and step 5 has no kick.

Runtime checks (CFL, NaN, particles leaving the box, eps floor, neighbour
list overflow) are accumulated in ``State.diagnostics`` inside the jitted
code, without host syncs, and raised as :class:`SimulationError` at the edge
by :func:`rollout` and the command line.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import dem, exchange, fluid
from ._pytree import pytree_dataclass
from .dem import ParticleState
from .drag import sphere_volume
from .fluid import FluidState
from .params import Params


class SimulationError(RuntimeError):
    """A run stopped by a check (CFL, NaN, eps floor, particles leaving the box)."""


@pytree_dataclass(meta=("cfl_max", "eps_floor", "on_eps_floor", "spacing"))
class Diagnostics:
    """Runtime checks accumulated inside the jitted step; ``check`` raises on them at the edge
    with the limits they carry (static: the configuration's ``fluid.cfl_max``,
    ``coupling.eps_floor`` and ``coupling.on_eps_floor``; the cell ``spacing`` in m, to say where)."""

    max_cfl: jax.Array  # largest fluid CFL number seen
    eps_clamped: jax.Array  # cell-steps in which eps was clamped at the floor
    nonfinite: jax.Array  # NaN/Inf seen in particles or fluid
    escaped: jax.Array  # a particle centre left a bounded side of the box
    overflow: jax.Array  # neighbour-list capacity exceeded
    cfl_max: float = 0.5
    eps_floor: float = 0.3
    on_eps_floor: str = "warn"
    spacing: tuple = (1.0, 1.0, 1.0)


@pytree_dataclass
class State:
    fluid: FluidState
    particles: ParticleState
    neighbors: object  # jax_md.partition.NeighborList or None
    time: jax.Array  # s, = steps * dt (no round-off drift from summing dt)
    steps: jax.Array  # fluid steps taken
    diagnostics: Diagnostics

    @property
    def position(self):
        """Particle centres (N, 3), m."""
        return self.particles.position

    @property
    def velocity(self):
        return self.particles.velocity


@pytree_dataclass
class Frame:
    """What a rollout saves: time (s), particle position/velocity, fluid u/p/eps."""

    time: jax.Array
    position: jax.Array
    velocity: jax.Array
    u: tuple
    p: jax.Array
    eps: jax.Array


def frame_of(state: State) -> Frame:
    return Frame(time=state.time, position=state.particles.position, velocity=state.particles.velocity,
                 u=state.fluid.u, p=state.fluid.p, eps=state.fluid.eps)


@dataclasses.dataclass(frozen=True)
class Static:
    """What decides the compiled program (hashable): the grid and boundary kinds, the DEM box and
    neighbour settings, the fluid step ``dt`` (s) and its DEM ``substeps``, the coupling choices
    and the solver settings. Every physical constant is in :class:`Params` instead."""

    layout: fluid.Layout
    box: dem.Box
    dt: float
    substeps: int
    kernel: str = "trilinear"
    eps_floor: float = 0.3
    advection: str = "upwind"
    cg_tol: float = 1e-6
    cg_maxiter: int = 400
    preconditioner: str = "auto"
    fluid_forces: bool = True
    two_way: bool = True
    fixed: bool = False
    implicit_drag: bool = False
    pressure_kick: bool = True
    formulation: str = "A"

    @property
    def dt_dem(self) -> float:
        return self.dt / self.substeps

    @property
    def cell_volume(self) -> float:
        dx, dy, dz = self.layout.spacing
        return dx * dy * dz

    @property
    def length_z(self) -> float:
        return self.layout.spacing[2] * self.layout.shape[2]

    def stencil(self, position):
        layout = self.layout
        return exchange.stencil(position, layout.shape, layout.spacing, layout.periodic, self.kernel,
                                layout.open_cells())

    def cell_vector(self, faces):
        """A face vector field averaged to cell centres, shape cells + (3,)."""
        periodic = self.layout.periodic
        return jnp.stack([fluid.face_to_cell(faces[d], d, periodic[d]) for d in range(3)], axis=-1)

    def samples(self, fl: FluidState, st, outlet_pressure):
        """Fluid velocity, voidage and pressure gradient at the particles.

        The cell velocity is the cell average of the superficial velocity eps u (continuous
        across a jump in eps) divided by the cell's eps: averaging u itself would give the first
        cells of a bed the mean of the clear-fluid and in-bed speeds.
        """
        layout = self.layout
        # Around a cylinder the closed faces' differences reach the closed cells' pressure, which
        # is no fluid's: they are left out of the particles' gradient.
        grad_p = fluid.masked(layout, fluid.gradient(layout, fl.p, outlet_pressure, fixed_faces="extrapolate"))
        eps_f = fluid.face_voidage(layout, fl.eps)
        u_cell = self.cell_vector(tuple(eps_f[d] * fl.u[d] for d in range(3))) / fl.eps[..., None]
        return (exchange.interpolate(st, u_cell), exchange.interpolate(st, fl.eps),
                exchange.interpolate(st, self.cell_vector(grad_p)))

    def voidage(self, st, volume):
        """Clamped voidage of particles with kernel ``st`` and the number of clamped cells."""
        eps, clamped = exchange.voidage(st, volume, self.layout.shape, self.cell_volume, self.eps_floor)
        return eps, clamped.astype(jnp.int32)

    def drive(self, params: Params):
        """The imposed mean pressure gradient along periodic z, ``pressure_difference`` over the box's
        length (Pa/m)."""
        return params.domain.pressure_difference / self.length_z

    def drive_vector(self, params: Params, dtype):
        """The imposed pressure gradient (:meth:`drive`) as a vector along z (Pa/m): the force per
        particle volume it drives with."""
        return jnp.stack([0.0, 0.0, self.drive(params)]).astype(dtype)

    def particle_drag(self, params: Params, slip, eps, radius):
        """The drag coefficient beta (kg/s) the particles feel at ``slip`` u - v (m/s): the law's in
        model A; in model B the law's over eps, since there the drag carries the whole pressure
        gradient beyond buoyancy (in a steady uniform bed f / eps = f + V (-grad p) of model A)."""
        fluid_params = params.fluid
        beta = params.drag.coefficient(slip, eps, radius, fluid_params.rho, fluid_params.mu)
        return beta / eps if self.formulation == "B" else beta

    def fluid_gravity(self, params: Params):
        """Body force per mass on the fluid: gravity plus the imposed pressure gradient (:meth:`drive`)
        over rho_f along z (m/s^2)."""
        return params.gravity + jnp.stack([0.0, 0.0, self.drive(params) / params.fluid.rho]).astype(
            params.gravity.dtype)


def escaped(box: dem.Box, position):
    """Whether a centre of ``position`` (N, 3), m, lies outside a bounded side of ``box`` or its
    cylinder."""
    outside = jnp.zeros((), bool)
    for axis, side in box.wall_axes_sides:
        coordinate = position[:, axis]
        outside = outside | jnp.any((coordinate < 0.0) if side == 0 else (coordinate > box.size[axis]))
    if box.cylinder is not None:
        d = position[:, :2] - jnp.asarray([0.5 * box.size[0], 0.5 * box.size[1]], position.dtype)
        outside = outside | jnp.any(jnp.sum(d * d, axis=-1) > box.cylinder**2)
    return outside


def nonfinite(*arrays):
    bad = jnp.zeros((), bool)
    for array in arrays:
        bad = bad | ~jnp.all(jnp.isfinite(array))
    return bad


def with_mass(ps: ParticleState, params: Params) -> ParticleState:
    """The particles with mass = rho_p V from the params (how the density enters the dynamics)."""
    return dataclasses.replace(ps, mass=params.particles.rho * sphere_volume(ps.radius))


def cast_params(params: Params, dtype) -> Params:
    """Floating leaves of ``params`` in ``dtype`` (a float64 constant with a float32 state, say)."""
    def cast(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if x.dtype != dtype else x  # every constant is real (an int gravity too)

    return jax.tree_util.tree_map(cast, params)


@pytree_dataclass
class Forcing:
    """What the fluid gives the particles for one coupling interval (per particle, SI).

    ``u`` (N, 3) m/s and ``eps`` (N,): the fluid velocity and voidage at the particles, from which
    a DEM that knows the drag law recomputes the drag every substep; ``beta`` (N,) kg/s: the drag
    coefficient at the interval's starting slip, for a DEM that applies beta (u - v) instead;
    ``force`` (N, 3) N: the fluid force other than drag, V (drive - grad p) in model A and the
    buoyancy -rho_f V g in model B; ``kick`` (N, 3) N s:
    the impulse of the previous fluid step's pressure increment, applied before the interval.
    """

    u: jax.Array
    eps: jax.Array
    force: jax.Array
    beta: jax.Array
    kick: jax.Array


def forcing(s: Static, params: Params, fl: FluidState, st0, velocity, radius, kick=None) -> Forcing:
    """The fluid's :class:`Forcing` on particles of kernel ``st0`` (at x^k) moving at ``velocity``."""
    u_p, eps_p, grad_p = s.samples(fl, st0, params.domain.outlet_pressure)
    if s.formulation == "B":  # buoyancy alone: the pressure acts on the fluid
        force = -(params.fluid.rho * sphere_volume(radius))[:, None] * params.gravity.astype(u_p.dtype)
    else:
        force = sphere_volume(radius)[:, None] * (s.drive_vector(params, u_p.dtype) - grad_p)
    beta = s.particle_drag(params, u_p - velocity, eps_p, radius)
    return Forcing(u=u_p, eps=eps_p, force=force, beta=beta,
                   kick=jnp.zeros_like(force) if kick is None else kick)


def particles_interval(s: Static, params: Params, ps: ParticleState, nbrs, fc: Optional[Forcing]):
    """The DEM half of a step: ``s.substeps`` substeps under ``fc`` (``None``: no fluid forces),
    the drag recomputed every substep from the particle's own velocity (:meth:`Static.particle_drag`).
    ``ps`` carries its mass (:func:`with_mass`); returns ``(ps, nbrs, drag impulse (N, 3) N s)``."""
    if fc is None:
        drive = s.drive_vector(params, ps.velocity.dtype)
        constant = ps.mass[:, None] * params.gravity + sphere_volume(ps.radius)[:, None] * drive
        u_p = jnp.zeros_like(ps.velocity)

        def drag_coefficient(v):
            return jnp.zeros_like(ps.radius)
    else:
        ps = dataclasses.replace(ps, velocity=ps.velocity + fc.kick / ps.mass[:, None])
        constant = ps.mass[:, None] * params.gravity + fc.force
        u_p = fc.u

        def drag_coefficient(v):
            return s.particle_drag(params, u_p - v, fc.eps, ps.radius)

    def body(carry, _):
        particles, neighbours, impulse = carry
        particles, neighbours, kick = dem.substep(s.box, params.contact, particles, neighbours, s.dt_dem,
                                                  constant, drag_coefficient, u_p, s.implicit_drag)
        return (particles, neighbours, impulse + kick), None

    init = (ps, nbrs, jnp.zeros_like(ps.velocity))
    (ps, nbrs, impulse), _ = lax.scan(body, init, None, length=s.substeps)
    return ps, nbrs, impulse


def fluid_interval(s: Static, params: Params, fl: FluidState, st0, st1, volume, impulse):
    """The fluid half of a step: the voidage of particles of kernel ``st1`` (at x^{k+1}), the drag
    impulse (N s) they received deposited with ``st0`` (at x^k), one fluid step. Returns the new
    fluid state, the number of clamped cells and the impulse (N, 3) N s each particle receives
    from the pressure increment (the kick of the module's step 5; zero without ``pressure_kick`` and
    in model B)."""
    layout, fluid_params = s.layout, params.fluid
    eps_new, clamped = s.voidage(st1, volume)
    cell_force = -exchange.deposit(st0, impulse, layout.shape) / (s.dt * s.cell_volume)
    # In model B the pressure term is not weighted by eps, so the face force is the plain face
    # average (summed over the faces it is the cells' sum: momentum is exchanged exactly), and the
    # particles feel no pressure gradient, so they get no kick.
    model_b = s.formulation == "B"
    face_force = fluid.drag_to_faces(layout, cell_force, jnp.ones_like(fl.eps) if model_b else fl.eps)
    new_fluid, phi = fluid.advance(layout, fl, eps_new, face_force, s.dt, fluid_params, params.domain,
                                   s.fluid_gravity(params), s.advection, s.cg_tol, s.cg_maxiter, s.formulation,
                                   s.preconditioner)
    if model_b:
        return new_fluid, clamped, jnp.zeros_like(impulse)
    grad_phi = fluid.masked(layout, fluid.gradient(layout, phi, 0.0, fixed_faces="extrapolate"))
    kick = exchange.interpolate(st1, s.cell_vector(grad_phi))
    # drag_to_faces gives the fluid the pressure force of the gradient f / eps inside each
    # cell; the particles there feel it too, or the fluid would gain momentum they do not lose.
    sub_cell = exchange.interpolate(st0, fluid.pressure_gradient_correction(layout, cell_force, fl.eps))
    kick = fluid_params.rho * kick if s.pressure_kick else jnp.zeros_like(kick)
    return new_fluid, clamped, -s.dt * volume[:, None] * (kick + sub_cell)


def _step_fn(s: Static, state: State, params: Params) -> State:
    layout = s.layout
    fluid_state, particles, nbrs = state.fluid, state.particles, state.neighbors
    n_particles = particles.position.shape[0]
    dtype = fluid_state.p.dtype
    params = cast_params(params, dtype)
    if n_particles == 0:
        zero = fluid.zero_faces(layout, dtype)
        new_fluid, _ = fluid.advance(layout, fluid_state, fluid_state.eps, zero, s.dt, params.fluid, params.domain,
                                     s.fluid_gravity(params), s.advection, s.cg_tol, s.cg_maxiter, s.formulation,
                                     s.preconditioner)
        clamped = jnp.zeros((), jnp.int32)
    else:
        particles = with_mass(particles, params)
        volume = sphere_volume(particles.radius)
        stencil_start = s.stencil(particles.position)
        fluid_forcing = (forcing(s, params, fluid_state, stencil_start, particles.velocity, particles.radius)
                         if s.fluid_forces else None)
        if s.fixed:
            # A fixed bed: no motion, the fluid feels the drag of particles at rest.
            drag_force = (jnp.zeros_like(particles.velocity) if fluid_forcing is None else
                          s.particle_drag(params, fluid_forcing.u, fluid_forcing.eps, particles.radius)[:, None]
                          * fluid_forcing.u)
            impulse = s.dt * drag_force
            particles = dataclasses.replace(particles, drag=drag_force, force=drag_force)
        else:
            particles, nbrs, impulse = particles_interval(s, params, particles, nbrs, fluid_forcing)
        if s.two_way:
            stencil_end = stencil_start if s.fixed else s.stencil(particles.position)
            new_fluid, clamped, kick = fluid_interval(s, params, fluid_state, stencil_start, stencil_end, volume,
                                                      impulse)
            if not s.fixed:
                particles = dataclasses.replace(particles, velocity=particles.velocity + kick / particles.mass[:, None])
        else:
            new_fluid = fluid_state  # at rest, eps = 1, hydrostatic: the uncoupled fluid never changes
            clamped = jnp.zeros((), jnp.int32)
    old = state.diagnostics
    overflow = old.overflow
    if nbrs is not None:
        overflow = overflow | (jnp.asarray(nbrs.did_buffer_overflow) != 0)
    diagnostics = dataclasses.replace(
        old, max_cfl=jnp.maximum(old.max_cfl, fluid.cfl_number(layout, new_fluid.u, s.dt)),
        eps_clamped=old.eps_clamped + clamped,
        nonfinite=old.nonfinite | nonfinite(particles.position, particles.velocity, new_fluid.p, *new_fluid.u),
        escaped=old.escaped | escaped(s.box, particles.position),
        overflow=overflow)
    steps = state.steps + 1
    return State(fluid=new_fluid, particles=particles, neighbors=nbrs, time=(steps * s.dt).astype(dtype),
                 steps=steps, diagnostics=diagnostics)

class Step:
    """``step(state, params) -> state``, jitted; built by :func:`cfddem_jax.make_step`.

    It closes over the :class:`Static` part only: calling it with other ``params`` (any constant,
    any value) reuses the compiled program. ``step.raw`` is the pure function.
    """

    def __init__(self, static: Static):
        self.static = static
        self.raw = functools.partial(_step_fn, static)
        self._jitted = jax.jit(self.raw)

    def __call__(self, state: State, params: Params) -> State:
        return self._jitted(state, params)

    def __hash__(self):
        return hash(self.static)

    def __eq__(self, other):
        return isinstance(other, Step) and other.static == self.static


# ---------------------------------------------------------------------------
# checks at the edge


def _host(tree):
    """Host copies of ``tree``'s leaves, gathered from every process when they are spread over several."""
    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return multihost_utils.process_allgather(x, tiled=True)
        return jax.device_get(x)

    return jax.tree_util.tree_map(get, tree)


def members(state: State) -> int:
    """The number of ensemble members of a batched state (leading axis), 0 for a single run."""
    return int(state.steps.shape[0]) if state.steps.ndim == 1 else 0


def check(state: State, cfg=None) -> None:
    """Raise :class:`SimulationError` for a failed runtime check (host side).

    The limits are those the state's diagnostics carry (from its configuration); ``cfg``, if
    given, supplies ``fluid.cfl_max`` and the ``coupling.eps_floor`` settings instead. For a
    batched state (an ensemble) the message names the first member that failed.
    """
    diagnostics = _host(state.diagnostics)
    times = np.atleast_1d(np.asarray(_host(state.time), float))
    steps = np.atleast_1d(np.asarray(_host(state.steps), float))
    cfl_max = cfg.fluid.cfl_max if cfg is not None else diagnostics.cfl_max
    floor = cfg.coupling.eps_floor if cfg is not None else diagnostics.eps_floor
    on_floor = cfg.coupling.on_eps_floor if cfg is not None else diagnostics.on_eps_floor
    batched = np.ndim(diagnostics.max_cfl) == 1

    def first(flags):
        flags = np.atleast_1d(np.asarray(flags))
        hit = np.flatnonzero(flags)
        if not hit.size:
            return None
        member = int(hit[0])
        who = f"member {member}: " if batched else ""
        return member, who, times[member]

    if (hit := first(diagnostics.nonfinite)) is not None:
        member, who, t = hit
        where, at_floor = _where_nonfinite(_member(state, member) if batched else state, floor)
        advice = ("the voidage there is at coupling.eps_floor: the particles crowd the cells (coarsen "
                  "domain.cells or use smaller particles)" if at_floor else
                  "reduce time.dt or raise coupling.substeps")
        raise SimulationError(f"{who}NaN detected by t = {t:.4g} s, first in {where}; {advice}")
    if (hit := first(np.asarray(diagnostics.max_cfl) > cfl_max)) is not None:
        member, who, t = hit
        dt = t / max(steps[member], 1.0)
        cfl = float(np.atleast_1d(diagnostics.max_cfl)[member])
        raise SimulationError(f"{who}CFL number {cfl:.3g} exceeded fluid.cfl_max = {cfl_max} by t = {t:.4g} s; "
                              f"reduce time.dt (now {dt:.4g} s)")
    if (hit := first(diagnostics.escaped)) is not None:
        member, who, t = hit
        raise SimulationError(f"{who}a particle left the domain by t = {t:.4g} s (through a wall); "
                              f"reduce time.dt/coupling.substeps or stiffen contact.stiffness")
    if (hit := first(diagnostics.overflow)) is not None:
        member, who, t = hit
        raise SimulationError(f"{who}the neighbour list overflowed by t = {t:.4g} s, so contacts were dropped: "
                              f"a rollout under jax.jit/jax.grad cannot grow the list; start from "
                              f"cfddem_jax.init(cfg, capacity=K) with a larger K than "
                              f"{neighbour_slots(state)} slots")
    if on_floor == "error" and (hit := first(np.asarray(diagnostics.eps_clamped) > 0)) is not None:
        member, who, t = hit
        clamped = int(np.atleast_1d(diagnostics.eps_clamped)[member])
        raise SimulationError(f"{who}eps floor coupling.eps_floor = {floor} reached in {clamped} cell-steps by "
                              f"t = {t:.4g} s; coarsen the grid (domain.cells), use coupling.kernel=trilinear or "
                              f"lower coupling.eps_floor (allowed (0, 1))")


def _where_nonfinite(state: State, eps_floor: float):
    """Which field went non-finite first (particles before the fluid), where, and the voidage there;
    and whether that voidage is at the floor (host side)."""
    particles, fluid_state = _host(state.particles), _host(state.fluid)
    eps = np.asarray(fluid_state.eps)
    # Velocities first: a NaN force or velocity reaches the position one substep later.
    for name in ("force", "velocity", "omega", "position"):
        bad = np.flatnonzero((~np.isfinite(np.asarray(getattr(particles, name)))).any(axis=-1))
        if bad.size:
            particle = int(bad[0])
            centre = np.asarray(particles.position)[particle]
            if np.all(np.isfinite(centre)) and eps.size:
                # The particle's cell (positions are in [0, size] of a box starting at the origin).
                cell_index = np.floor(centre / np.asarray(state.diagnostics.spacing))
                cell = tuple(int(c) for c in np.clip(cell_index, 0, np.asarray(eps.shape) - 1))
                voidage = float(eps[cell])
                return (f"particle {particle}'s {name} ({int(bad.size)} particles in all), in cell {cell} of voidage "
                        f"{voidage:.3g}"), voidage <= eps_floor * (1 + 1e-6)
            return f"particle {particle}'s {name} ({int(bad.size)} particles in all)", False
    fields = (("pressure", fluid_state.p), *((f"velocity u_{'xyz'[d]}", fluid_state.u[d]) for d in range(3)),
              ("voidage", fluid_state.eps))
    for name, field in fields:
        bad = np.argwhere(~np.isfinite(np.asarray(field)))  # (cells, 3) indices
        if bad.size:
            cell = tuple(int(c) for c in np.minimum(bad[0], np.asarray(eps.shape) - 1))
            voidage = float(eps[cell])
            return f"the fluid {name} at cell {cell} (voidage {voidage:.3g} there)", voidage <= eps_floor * (1 + 1e-6)
    return "the particles or the fluid", False


def neighbour_slots(state: State) -> int:
    """Slots per particle of the state's neighbour list (0 without one)."""
    return dem.neighbour_capacity(state.neighbors)


# ---------------------------------------------------------------------------
# rollouts


def _member(tree, member):
    return jax.tree_util.tree_map(lambda x: x[member], tree)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def stack_states(pairs):
    """``[(state, params), ...]`` of one static part as one batched ``(state, params)``: a leading
    member axis, the neighbour lists padded to one capacity (``common_capacity``)."""
    states = common_capacity([state for state, _ in pairs])
    return _stack(states), _stack([params for _, params in pairs])


def common_capacity(states):
    """The states with neighbour lists of one capacity (the largest; empty slots padded), so that
    they stack into one batched state."""
    lists = [state.neighbors for state in states]
    if lists[0] is None:
        return list(states)
    capacity = max(dem.neighbour_capacity(nbrs) for nbrs in lists)
    cell_capacity = max((nbrs.cell_list_capacity or 0) for nbrs in lists) or None
    padded = []
    for state in states:
        nbrs, particles = state.neighbors, state.particles
        pad = capacity - nbrs.idx.shape[1]
        n_particles = nbrs.idx.shape[0]
        idx = jnp.concatenate([nbrs.idx, jnp.full((n_particles, pad), n_particles, nbrs.idx.dtype)], axis=1)
        history = jnp.concatenate([particles.history, jnp.zeros((n_particles, pad, 3), particles.history.dtype)],
                                  axis=1)
        nbrs = dataclasses.replace(nbrs, idx=idx, max_occupancy=capacity, cell_list_capacity=cell_capacity)
        padded.append(dataclasses.replace(state, neighbors=nbrs,
                                          particles=dataclasses.replace(particles, history=history)))
    return padded


def _grow_neighbours(state: State) -> State:
    """Reallocate the neighbour list with more room (outside jit), histories carried over."""
    if members(state):
        grown = [_grow_neighbours(_member(state, member)) for member in range(members(state))]
        return _put_members(_stack(common_capacity(grown)))
    particles, nbrs = grow_neighbours(state.particles, state.neighbors)
    return dataclasses.replace(state, neighbors=nbrs, particles=particles)


def grow_neighbours(ps: ParticleState, nbrs):
    """``(ps, nbrs)`` with a reallocated, larger neighbour list (outside jit), histories carried over."""
    # Room for the old capacity (at least 8 slots) on top of what the current packing needs.
    grown = dem.reallocate_neighbours(nbrs, ps.position, extra_capacity=max(8, dem.neighbour_capacity(nbrs)))
    history = dem.remap_history(nbrs.idx, grown.idx, ps.history, ps.position.shape[0])
    return dataclasses.replace(ps, history=history), grown


def _chunk_key(step):
    return ("step", step.static) if isinstance(step, Step) else ("fn", step)


def _pure(step):
    return step.raw if isinstance(step, Step) else step


def chunk_fn(step, n_steps: int, checkpoint_steps: bool = False):
    """Pure function advancing ``n_steps`` fluid steps of ``step`` (a scan); ``checkpoint_steps``: each
    step under ``jax.checkpoint`` (reverse mode then keeps step states, not DEM residuals)."""
    one_step = jax.checkpoint(_pure(step)) if checkpoint_steps else _pure(step)

    def run(state, params):
        return lax.scan(lambda carry, _: (one_step(carry, params), None), state, None, length=n_steps)[0]

    return run


def member_layout(n_members: int, n_devices: int):
    """``(devices, padded)``: how many of ``n_devices`` an ensemble of ``n_members`` runs on, and the
    member count it is padded to so that every one of those devices gets as many members.

    Every device is used as long as there are members for it (5 members on 4 devices: 4 devices, 8
    members of which 3 are copies whose results are dropped; the wall time is that of 2 members
    in turn instead of 5 on one device).
    """
    devices = max(1, min(n_members, n_devices))
    return devices, -(-n_members // devices) * devices


def member_mesh(n_members: int):
    """A one-axis ``Mesh`` ("members") over the devices (every process's) an ensemble of
    ``n_members`` runs on (``member_layout``)."""
    devices = jax.devices()
    n_devices, _ = member_layout(n_members, len(devices))
    return jax.sharding.Mesh(np.array(devices[:n_devices]), ("members",))


def _put_members(tree):
    """A batched pytree placed on ``member_mesh``: its member axis split over the devices, or, for a
    member count the devices do not divide, whole on each (the chunk pads it inside the program)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return tree
    n_members = leaves[0].shape[0]
    mesh = member_mesh(n_members)
    split = n_members % mesh.devices.size == 0
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("members" if split else None))

    def put(x):
        x = np.asarray(_host(x))
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree_util.tree_map(put, tree)


def _padded(run, n_members: int, padded: int):
    """``run`` over ``padded`` members for a batch of ``n_members``: the last member repeated to fill
    the batch, the copies' results dropped."""
    if padded == n_members:
        return run

    def pad(x):
        return jnp.concatenate([x, jnp.repeat(x[-1:], padded - n_members, axis=0)], axis=0)

    def padded_run(state, params):
        out = run(jax.tree_util.tree_map(pad, state), jax.tree_util.tree_map(pad, params))
        return jax.tree_util.tree_map(lambda x: x[:n_members], out)

    return padded_run


def over_members(fn):
    """``fn(state, params)`` over a leading member axis, as one compiled body.

    On the CPU the members run one after another (``lax.map``): under ``vmap`` the step's
    conditionals (the neighbour-list rebuild, the history remap) become selects that run both
    branches for every member, which is slower there (docs/design.md, "Static part and traced
    part"). Elsewhere (GPUs) ``vmap``, which runs the members side by side.
    """
    if jax.default_backend() == "cpu":
        return lambda state, params: lax.map(lambda member: fn(*member), (state, params))
    return jax.vmap(fn)


_CHUNKS: dict = {}


def _chunk(step, n_steps: int, n_members: int):
    """The jitted chunk (cached per step and length); for an ensemble, ``over_members`` inside
    ``shard_map``: each device advances its own members (the batch padded to a multiple of the
    devices, ``member_layout``)."""
    key = (_chunk_key(step), n_steps, n_members)
    if key not in _CHUNKS:
        run = chunk_fn(step, n_steps)
        if n_members:
            spec = jax.sharding.PartitionSpec("members")
            mesh = member_mesh(n_members)
            run = jax.shard_map(over_members(run), mesh=mesh, in_specs=(spec, spec), out_specs=spec, check_vma=False)
            run = _padded(run, n_members, member_layout(n_members, mesh.devices.size)[1])
        _CHUNKS[key] = jax.jit(run)
    return _CHUNKS[key]


def advance_chunk(step, state: State, params: Params, n_steps: int, max_regrow: int = 8) -> State:
    """``n_steps`` jitted steps; on neighbour-list overflow reallocate and redo the chunk."""
    n_members = members(state)
    for _ in range(max_regrow + 1):
        new = _chunk(step, n_steps, n_members)(state, params)
        if new.neighbors is None or not bool(np.any(_host(new.diagnostics.overflow))):
            return new
        state = _grow_neighbours(state)
    raise SimulationError("neighbour list kept overflowing after reallocation; particles are packing "
                          "far denser than at the start (check contact.stiffness)")


def _traced(*trees) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def _traced_rollout(step, state, params, n_chunks, save_every, checkpoint_steps):
    chunk = jax.checkpoint(chunk_fn(step, save_every, checkpoint_steps))

    def outer(carry, _):
        carry = chunk(carry, params)
        return carry, frame_of(carry)

    return lax.scan(outer, state, None, length=n_chunks)


def _check_state_fits(step, state) -> None:
    """A ValueError when ``state``'s fluid grid is not the one ``step`` was made for (a state of
    another configuration would fail deep inside the step with a broadcasting error)."""
    static = getattr(step, "static", None)
    grid = getattr(getattr(static, "layout", None), "shape", None)
    p = getattr(getattr(state, "fluid", None), "p", None)
    if grid is None or p is None:
        return  # a user's own step: nothing to compare with
    shape = tuple(np.shape(p))[-3:]
    if shape != tuple(grid):
        raise ValueError(f"the state's fluid grid {shape} is not this step's {tuple(grid)}: make the state with "
                         f"cfddem_jax.init of the configuration the step was made from")


def rollout(step: Callable, state: State, params: Params, n_steps: int, save_every: Optional[int] = None,
            callback=None, checkpoint_steps: bool = False):
    """Run ``n_steps`` fluid steps of ``step(state, params) -> state``; return ``(final_state, frames)``.

    ``step`` is what :func:`cfddem_jax.make_step` returns or any function of the same signature
    (a user's wrapped step). ``frames`` is a :class:`Frame` whose leaves have a leading axis of
    ``n_steps // save_every`` (the state after every ``save_every`` steps).

    A batched state and params (:func:`cfddem_jax.ensemble`: a leading member axis) run as one
    compiled program (``over_members``); called on concrete arrays the members are split over the
    devices (``member_mesh``), under a transformation the caller's shardings apply. Frames then have
    the member axis first.

    Under a JAX transformation (``jax.grad``, ``jax.jit``) the rollout is a
    ``lax.scan`` over ``jax.checkpoint``-ed chunks of ``save_every`` steps, so
    reverse-mode memory grows with the number of chunks plus one chunk's
    steps. With ``checkpoint_steps`` each fluid step inside a chunk is checkpointed too, so the
    memory is about (chunks + ``save_every``) states plus one fluid step's DEM residuals, for one
    more forward pass (docs/performance.md has the peak measured on a large column). Called on
    concrete arrays it runs jitted chunks from Python (compiled once per step and chunk length:
    new params reuse them), reallocating the neighbour list on overflow and raising
    :class:`SimulationError` when a runtime check fails; ``callback(state)`` is then called after
    every chunk (progress bars, output).
    """
    save_every = n_steps if save_every is None else save_every  # 0 is a bad value, not "one frame"
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise ValueError(f"n_steps = {n_steps!r}: must be an integer >= 1")
    if isinstance(save_every, bool) or not isinstance(save_every, (int, np.integer)) or save_every < 1:
        raise ValueError(f"save_every = {save_every!r}: must be an integer >= 1 (or None: one frame at the end)")
    if n_steps % save_every:
        raise ValueError(f"n_steps = {n_steps} must be a positive multiple of save_every = {save_every}")
    n_steps, save_every = int(n_steps), int(save_every)
    _check_state_fits(step, state)
    n_chunks = n_steps // save_every
    if _traced(state, params):
        if members(state):
            return over_members(lambda member_state, member_params: _traced_rollout(
                step, member_state, member_params, n_chunks, save_every, checkpoint_steps))(state, params)
        return _traced_rollout(step, state, params, n_chunks, save_every, checkpoint_steps)
    if members(state):
        state, params = _put_members((state, params))
    frames = []
    for _ in range(n_chunks):
        state = advance_chunk(step, state, params, save_every)
        check(state)
        frames.append(frame_of(state))
        if callback is not None:
            callback(state)
    axis = 1 if members(state) else 0
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs, axis=axis), *frames)
    return state, stacked
