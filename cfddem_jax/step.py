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
        lay = self.layout
        return exchange.stencil(position, lay.shape, lay.spacing, lay.periodic, self.kernel)

    def cell_vector(self, faces):
        """A face vector field averaged to cell centres, shape cells + (3,)."""
        lay = self.layout
        return jnp.stack([fluid.face_to_cell(faces[d], d, lay.periodic[d]) for d in range(3)], axis=-1)

    def samples(self, fl: FluidState, st, outlet_pressure):
        """Fluid velocity, voidage and pressure gradient at the particles.

        The cell velocity is the cell average of the superficial velocity eps u (continuous
        across a jump in eps) divided by the cell's eps: averaging u itself would give the first
        cells of a bed the mean of the clear-fluid and in-bed speeds.
        """
        lay = self.layout
        grad_p = fluid.gradient(lay, fl.p, outlet_pressure, fixed_faces="extrapolate")
        eps_f = fluid.face_voidage(lay, fl.eps)
        u_cell = self.cell_vector(tuple(eps_f[d] * fl.u[d] for d in range(3))) / fl.eps[..., None]
        return (exchange.interpolate(st, u_cell), exchange.interpolate(st, fl.eps),
                exchange.interpolate(st, self.cell_vector(grad_p)))

    def voidage(self, st, volume):
        """Clamped voidage of particles with kernel ``st`` and the number of clamped cells."""
        eps, clamped = exchange.voidage(st, volume, self.layout.shape, self.cell_volume, self.eps_floor)
        return eps, clamped.astype(jnp.int32)

    def drive(self, params: Params):
        """The imposed mean pressure gradient dp/L along periodic z (Pa/m)."""
        return params.domain.pressure_difference / self.length_z

    def drive_vector(self, params: Params, dtype):
        """The imposed dp/L as a vector along z (Pa/m): the force per particle volume it drives with."""
        return jnp.stack([0.0, 0.0, self.drive(params)]).astype(dtype)

    def particle_drag(self, params: Params, slip, eps, radius):
        """The drag coefficient beta (kg/s) the particles feel at ``slip`` u - v (m/s): the law's in
        model A; in model B the law's over eps, since there the drag carries the whole pressure
        gradient beyond buoyancy (in a steady uniform bed f / eps = f + V (-grad p) of model A)."""
        fp = params.fluid
        beta = params.drag.coefficient(slip, eps, radius, fp.rho, fp.mu)
        return beta / eps if self.formulation == "B" else beta

    def fluid_gravity(self, params: Params):
        """Body force per mass on the fluid: gravity plus the imposed dp/L / rho_f along z (m/s^2)."""
        return params.gravity + jnp.stack([0.0, 0.0, self.drive(params) / params.fluid.rho]).astype(
            params.gravity.dtype)


def escaped(box: dem.Box, position):
    """Whether a centre of ``position`` (N, 3), m, lies outside a bounded side of ``box``."""
    out = jnp.zeros((), bool)
    for axis, side in box.wall_axes_sides:
        x = position[:, axis]
        out = out | jnp.any((x < 0.0) if side == 0 else (x > box.size[axis]))
    return out


def nonfinite(*arrays):
    bad = jnp.zeros((), bool)
    for a in arrays:
        bad = bad | ~jnp.all(jnp.isfinite(a))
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
    fp, dp = params.fluid, params.domain
    u_p, eps_p, grad_p = s.samples(fl, st0, dp.outlet_pressure)
    if s.formulation == "B":  # buoyancy alone: the pressure acts on the fluid
        force = -(fp.rho * sphere_volume(radius))[:, None] * params.gravity.astype(u_p.dtype)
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
        p_state, nb, impulse = carry
        p_state, nb, kick = dem.substep(s.box, params.contact, p_state, nb, s.dt_dem, constant,
                                        drag_coefficient, u_p, s.implicit_drag)
        return (p_state, nb, impulse + kick), None

    init = (ps, nbrs, jnp.zeros_like(ps.velocity))
    (ps, nbrs, impulse), _ = lax.scan(body, init, None, length=s.substeps)
    return ps, nbrs, impulse


def fluid_interval(s: Static, params: Params, fl: FluidState, st0, st1, volume, impulse):
    """The fluid half of a step: the voidage of particles of kernel ``st1`` (at x^{k+1}), the drag
    impulse (N s) they received deposited with ``st0`` (at x^k), one fluid step. Returns the new
    fluid state, the number of clamped cells and the impulse (N, 3) N s each particle receives
    from the pressure increment (the kick of the module's step 5; zero without ``pressure_kick`` and
    in model B)."""
    lay, fp, dp = s.layout, params.fluid, params.domain
    eps_new, clamped = s.voidage(st1, volume)
    f_cell = -exchange.deposit(st0, impulse, lay.shape) / (s.dt * s.cell_volume)
    # In model B the pressure term is not weighted by eps, so the face force is the plain face
    # average (summed over the faces it is the cells' sum: momentum is exchanged exactly), and the
    # particles feel no pressure gradient, so they get no kick.
    model_b = s.formulation == "B"
    force = fluid.drag_to_faces(lay, f_cell, jnp.ones_like(fl.eps) if model_b else fl.eps)
    fl_new, phi = fluid.advance(lay, fl, eps_new, force, s.dt, fp, dp, s.fluid_gravity(params), s.advection,
                                s.cg_tol, s.cg_maxiter, s.formulation, s.preconditioner)
    if model_b:
        return fl_new, clamped, jnp.zeros_like(impulse)
    g_phi = fluid.gradient(lay, phi, 0.0, fixed_faces="extrapolate")
    kick = exchange.interpolate(st1, s.cell_vector(g_phi))
    # drag_to_faces gives the fluid the pressure force of the gradient f / eps inside each
    # cell; the particles there feel it too, or the fluid would gain momentum they do not lose.
    sub = exchange.interpolate(st0, fluid.pressure_gradient_correction(lay, f_cell, fl.eps))
    kick = fp.rho * kick if s.pressure_kick else jnp.zeros_like(kick)
    return fl_new, clamped, -s.dt * volume[:, None] * (kick + sub)


def _step_fn(s: Static, state: State, params: Params) -> State:
    lay = s.layout
    fl, ps, nbrs = state.fluid, state.particles, state.neighbors
    n = ps.position.shape[0]
    dtype = fl.p.dtype
    params = cast_params(params, dtype)
    fp, dp = params.fluid, params.domain
    if n == 0:
        zero = fluid.zero_faces(lay, dtype)
        fl_new, _ = fluid.advance(lay, fl, fl.eps, zero, s.dt, fp, dp, s.fluid_gravity(params), s.advection,
                                  s.cg_tol, s.cg_maxiter, s.formulation, s.preconditioner)
        clamped = jnp.zeros((), jnp.int32)
    else:
        ps = with_mass(ps, params)
        volume = sphere_volume(ps.radius)
        st0 = s.stencil(ps.position)
        fc = forcing(s, params, fl, st0, ps.velocity, ps.radius) if s.fluid_forces else None
        if s.fixed:
            # A fixed bed: no motion, the fluid feels the drag of particles at rest.
            f_d = (jnp.zeros_like(ps.velocity) if fc is None else
                   s.particle_drag(params, fc.u, fc.eps, ps.radius)[:, None] * fc.u)
            impulse = s.dt * f_d
            ps = dataclasses.replace(ps, drag=f_d, force=f_d)
        else:
            ps, nbrs, impulse = particles_interval(s, params, ps, nbrs, fc)
        if s.two_way:
            st1 = st0 if s.fixed else s.stencil(ps.position)
            fl_new, clamped, kick = fluid_interval(s, params, fl, st0, st1, volume, impulse)
            if not s.fixed:
                ps = dataclasses.replace(ps, velocity=ps.velocity + kick / ps.mass[:, None])
        else:
            fl_new = fl  # at rest, eps = 1, hydrostatic: the uncoupled fluid never changes
            clamped = jnp.zeros((), jnp.int32)
    d = state.diagnostics
    overflow = d.overflow
    if nbrs is not None:
        overflow = overflow | (jnp.asarray(nbrs.did_buffer_overflow) != 0)
    diag = dataclasses.replace(
        d, max_cfl=jnp.maximum(d.max_cfl, fluid.cfl_number(lay, fl_new.u, s.dt)),
        eps_clamped=d.eps_clamped + clamped,
        nonfinite=d.nonfinite | nonfinite(ps.position, ps.velocity, fl_new.p, *fl_new.u),
        escaped=d.escaped | escaped(s.box, ps.position),
        overflow=overflow)
    steps = state.steps + 1
    return State(fluid=fl_new, particles=ps, neighbors=nbrs, time=(steps * s.dt).astype(dtype), steps=steps,
                 diagnostics=diag)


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
    d = _host(state.diagnostics)
    times = np.atleast_1d(np.asarray(_host(state.time), float))
    steps = np.atleast_1d(np.asarray(_host(state.steps), float))
    cfl_max = cfg.fluid.cfl_max if cfg is not None else d.cfl_max
    floor = cfg.coupling.eps_floor if cfg is not None else d.eps_floor
    on_floor = cfg.coupling.on_eps_floor if cfg is not None else d.on_eps_floor
    batched = np.ndim(d.max_cfl) == 1

    def first(flags):
        flags = np.atleast_1d(np.asarray(flags))
        hit = np.flatnonzero(flags)
        if not hit.size:
            return None
        m = int(hit[0])
        who = f"member {m}: " if batched else ""
        return m, who, times[m]

    if (hit := first(d.nonfinite)) is not None:
        m, who, t = hit
        where, at_floor = _where_nonfinite(_member(state, m) if batched else state, floor)
        advice = ("the voidage there is at coupling.eps_floor: the particles crowd the cells (coarsen "
                  "domain.cells or use smaller particles)" if at_floor else
                  "reduce time.dt or raise coupling.substeps")
        raise SimulationError(f"{who}NaN detected by t = {t:.4g} s, first in {where}; {advice}")
    if (hit := first(np.asarray(d.max_cfl) > cfl_max)) is not None:
        m, who, t = hit
        dt = t / max(steps[m], 1.0)
        raise SimulationError(f"{who}CFL number {float(np.atleast_1d(d.max_cfl)[m]):.3g} exceeded fluid.cfl_max = "
                              f"{cfl_max} by t = {t:.4g} s; reduce time.dt (now {dt:.4g} s)")
    if (hit := first(d.escaped)) is not None:
        m, who, t = hit
        raise SimulationError(f"{who}a particle left the domain by t = {t:.4g} s (through a wall); "
                              f"reduce time.dt/coupling.substeps or stiffen contact.stiffness")
    if (hit := first(d.overflow)) is not None:
        m, who, t = hit
        raise SimulationError(f"{who}the neighbour list overflowed by t = {t:.4g} s, so contacts were dropped: "
                              f"a rollout under jax.jit/jax.grad cannot grow the list; start from "
                              f"cfddem_jax.init(cfg, capacity=K) with a larger K than "
                              f"{neighbour_slots(state)} slots")
    if on_floor == "error" and (hit := first(np.asarray(d.eps_clamped) > 0)) is not None:
        m, who, t = hit
        raise SimulationError(f"{who}eps floor coupling.eps_floor = {floor} reached in "
                              f"{int(np.atleast_1d(d.eps_clamped)[m])} cell-steps by t = {t:.4g} s; coarsen the grid "
                              f"(domain.cells), use coupling.kernel=trilinear or lower coupling.eps_floor "
                              f"(allowed (0, 1))")


def _where_nonfinite(state: State, eps_floor: float):
    """Which field went non-finite first (particles before the fluid), where, and the voidage there;
    and whether that voidage is at the floor (host side)."""
    ps, fl = _host(state.particles), _host(state.fluid)
    eps = np.asarray(fl.eps)
    # Velocities first: a NaN force or velocity reaches the position one substep later.
    for name in ("force", "velocity", "omega", "position"):
        bad = np.flatnonzero((~np.isfinite(np.asarray(getattr(ps, name)))).any(axis=-1))
        if bad.size:
            i = int(bad[0])
            x = np.asarray(ps.position)[i]
            if np.all(np.isfinite(x)) and eps.size:
                # The particle's cell (positions are in [0, size] of a box starting at the origin).
                cell = tuple(int(c) for c in np.clip(np.floor(x / np.asarray(state.diagnostics.spacing)), 0, np.asarray(eps.shape) - 1))
                e = float(eps[cell])
                return (f"particle {i}'s {name} ({int(bad.size)} particles in all), in cell {cell} of voidage "
                        f"{e:.3g}"), e <= eps_floor * (1 + 1e-6)
            return f"particle {i}'s {name} ({int(bad.size)} particles in all)", False
    for name, field in (("pressure", fl.p), *((f"velocity u_{'xyz'[d]}", fl.u[d]) for d in range(3)),
                        ("voidage", fl.eps)):
        bad = np.argwhere(~np.isfinite(np.asarray(field)))  # (cells, 3) indices
        if bad.size:
            cell = tuple(int(c) for c in np.minimum(bad[0], np.asarray(eps.shape) - 1))
            e = float(eps[cell])
            return f"the fluid {name} at cell {cell} (voidage {e:.3g} there)", e <= eps_floor * (1 + 1e-6)
    return "the particles or the fluid", False


def neighbour_slots(state: State) -> int:
    """Slots per particle of the state's neighbour list (0 without one)."""
    return dem.neighbour_capacity(state.neighbors)


# ---------------------------------------------------------------------------
# rollouts


def _member(tree, m):
    return jax.tree_util.tree_map(lambda x: x[m], tree)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def stack_states(pairs):
    """``[(state, params), ...]`` of one static part as one batched ``(state, params)``: a leading
    member axis, the neighbour lists padded to one capacity (``common_capacity``)."""
    states = common_capacity([s for s, _ in pairs])
    return _stack(states), _stack([p for _, p in pairs])


def common_capacity(states):
    """The states with neighbour lists of one capacity (the largest; empty slots padded), so that
    they stack into one batched state."""
    lists = [s.neighbors for s in states]
    if lists[0] is None:
        return list(states)
    k = max(dem.neighbour_capacity(nb) for nb in lists)
    cells = max((nb.cell_list_capacity or 0) for nb in lists) or None
    out = []
    for s in states:
        nb, ps = s.neighbors, s.particles
        pad = k - nb.idx.shape[1]
        n = nb.idx.shape[0]
        idx = jnp.concatenate([nb.idx, jnp.full((n, pad), n, nb.idx.dtype)], axis=1)
        hist = jnp.concatenate([ps.history, jnp.zeros((n, pad, 3), ps.history.dtype)], axis=1)
        nb = dataclasses.replace(nb, idx=idx, max_occupancy=k, cell_list_capacity=cells)
        out.append(dataclasses.replace(s, neighbors=nb, particles=dataclasses.replace(ps, history=hist)))
    return out


def _grow_neighbours(state: State) -> State:
    """Reallocate the neighbour list with more room (outside jit), histories carried over."""
    if members(state):
        grown = [_grow_neighbours(_member(state, m)) for m in range(members(state))]
        return _put_members(_stack(common_capacity(grown)))
    ps, nbrs = grow_neighbours(state.particles, state.neighbors)
    return dataclasses.replace(state, neighbors=nbrs, particles=ps)


def grow_neighbours(ps: ParticleState, nbrs):
    """``(ps, nbrs)`` with a reallocated, larger neighbour list (outside jit), histories carried over."""
    # Room for the old capacity (at least 8 slots) on top of what the current packing needs.
    new = dem.reallocate_neighbours(nbrs, ps.position, extra_capacity=max(8, dem.neighbour_capacity(nbrs)))
    history = dem.remap_history(nbrs.idx, new.idx, ps.history, ps.position.shape[0])
    return dataclasses.replace(ps, history=history), new


def _chunk_key(step):
    return ("step", step.static) if isinstance(step, Step) else ("fn", step)


def _pure(step):
    return step.raw if isinstance(step, Step) else step


def chunk_fn(step, n_steps: int, checkpoint_steps: bool = False):
    """Pure function advancing ``n_steps`` fluid steps of ``step`` (a scan); ``checkpoint_steps``: each
    step under ``jax.checkpoint`` (reverse mode then keeps step states, not DEM residuals)."""
    one = jax.checkpoint(_pure(step)) if checkpoint_steps else _pure(step)

    def run(state, params):
        return lax.scan(lambda s, _: (one(s, params), None), state, None, length=n_steps)[0]

    return run


def member_mesh(n_members: int):
    """A one-axis ``Mesh`` ("members") over as many of ``jax.devices()`` (every process's) as divide
    the number of members evenly."""
    import math

    devices = jax.devices()
    d = math.gcd(n_members, len(devices))
    return jax.sharding.Mesh(np.array(devices[:d]), ("members",))


def _put_members(tree):
    """A batched pytree placed with its member axis split over ``member_mesh`` (one slice per device)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return tree
    sharding = jax.sharding.NamedSharding(member_mesh(leaves[0].shape[0]), jax.sharding.PartitionSpec("members"))

    def put(x):
        x = np.asarray(_host(x))
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree_util.tree_map(put, tree)


def over_members(fn):
    """``fn(state, params)`` over a leading member axis, as one compiled body.

    On the CPU the members run one after another (``lax.map``): under ``vmap`` the step's
    conditionals (the neighbour-list rebuild, the history remap) become selects that run both
    branches for every member, which made the calibration's batched loss 2.2x slower here.
    Elsewhere (GPUs) ``vmap``, which runs the members side by side (not measured: no GPU here).
    """
    if jax.default_backend() == "cpu":
        return lambda state, params: lax.map(lambda sp: fn(*sp), (state, params))
    return jax.vmap(fn)


_CHUNKS: dict = {}


def _chunk(step, n_steps: int, n_members: int):
    """The jitted chunk (cached per step and length); for an ensemble, ``over_members`` inside
    ``shard_map``: each device advances its own members."""
    key = (_chunk_key(step), n_steps, n_members)
    if key not in _CHUNKS:
        run = chunk_fn(step, n_steps)
        if n_members:
            spec = jax.sharding.PartitionSpec("members")
            run = jax.shard_map(over_members(run), mesh=member_mesh(n_members), in_specs=(spec, spec),
                                out_specs=spec, check_vma=False)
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

    def outer(s, _):
        s = chunk(s, params)
        return s, frame_of(s)

    return lax.scan(outer, state, None, length=n_chunks)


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
    more forward pass (docs/performance.md: 1.4 GiB for 24,750 spheres x 10,080 substeps). Called on
    concrete arrays it runs jitted chunks from Python (compiled once per step and chunk length:
    new params reuse them), reallocating the neighbour list on overflow and raising
    :class:`SimulationError` when a runtime check fails; ``callback(state)`` is then called after
    every chunk (progress bars, output).
    """
    save_every = int(save_every or n_steps)
    if n_steps < 1 or save_every < 1 or n_steps % save_every:
        raise ValueError(f"n_steps = {n_steps} must be a positive multiple of save_every = {save_every}")
    n_chunks = n_steps // save_every
    if _traced(state, params):
        if members(state):
            return over_members(lambda s, p: _traced_rollout(step, s, p, n_chunks, save_every, checkpoint_steps))(
                state, params)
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
