"""The coupled step and rollouts.

One fluid step of length dt contains ``coupling.substeps`` DEM substeps:

1. the voidage eps^k of the particles at x^k is in the state;
2. u, eps and grad p are interpolated to the particles once (kernel at x^k);
3. the DEM substeps run in a ``lax.scan`` with the fluid frozen; drag is
   recomputed every substep from the particle's own velocity;
4. the drag impulse the particles received is deposited (kernel at x^k) as
   the reaction f_pf, averaged over the fluid step;
5. the particles at x^{k+1} give eps^{k+1}; the fluid advances one step
   (:func:`cfddem_jax.fluid.advance`), and the particles receive the
   pressure-increment force -V grad(p^{k+1} - p^k) over dt, so that the
   pressure force on particles and fluid together is -grad p^{k+1} summed
   over the box: zero in a periodic box, hence exact momentum balance.

Runtime checks (CFL, NaN, particles leaving the box, eps floor, neighbour
list overflow) are accumulated in ``State.diagnostics`` inside the jitted
code, without host syncs, and raised as :class:`SimulationError` at the edge
by :func:`rollout` and the command line.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
from jax import lax

from . import dem, exchange, fluid
from ._pytree import pytree_dataclass
from .config import Config, validate
from .dem import ParticleState
from .exchange import Params
from .fluid import FluidState


class SimulationError(RuntimeError):
    """A run stopped by a check (CFL, NaN, eps floor, particles leaving the box)."""


@pytree_dataclass
class Diagnostics:
    max_cfl: jax.Array  # largest fluid CFL number seen
    eps_clamped: jax.Array  # cell-steps in which eps was clamped at the floor
    nonfinite: jax.Array  # NaN/Inf seen in particles or fluid
    escaped: jax.Array  # a particle centre left a bounded side of the box
    overflow: jax.Array  # neighbour-list capacity exceeded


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


def dtype_of(cfg: Config):
    if cfg.precision == "float64":
        if not jax.config.jax_enable_x64:
            jax.config.update("jax_enable_x64", True)
        return jnp.float64
    return jnp.float32


# ---------------------------------------------------------------------------
# pieces shared by init and step


class _Static:
    """Everything the step closes over, derived once from the configuration."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.lay = fluid.layout(cfg)
        self.cm = dem.contact_model(cfg)
        self.law = exchange.drag_law(cfg.drag.law, cfg.drag.slip)
        self.dt = float(cfg.time.dt)
        self.n_sub = int(cfg.coupling.substeps)
        self.dt_dem = self.dt / self.n_sub
        self.rho = float(cfg.fluid.rho)
        self.mu = float(cfg.fluid.mu)
        self.gravity = tuple(float(g) for g in cfg.gravity)
        self.dv = float(cfg.domain.cell_volume)
        self.fluid_forces = bool(cfg.coupling.fluid_forces)
        self.fixed = bool(cfg.particles.fixed)
        # An imposed mean pressure drop along periodic z acts like extra gravity on the fluid
        # (eps dp/L / rho_f) and as -V grad p_mean = V dp/L on the particles.
        self.drive = float(cfg.domain.pressure_difference) / float(cfg.domain.size[2])
        self.fluid_gravity = self.gravity[:2] + (self.gravity[2] + self.drive / self.rho,)
        self.two_way = bool(cfg.coupling.two_way) and self.fluid_forces

    def stencil(self, position):
        lay = self.lay
        return exchange.stencil(position, lay.shape, lay.spacing, lay.periodic, self.cfg.coupling.kernel)

    def cell_vector(self, faces):
        """A face vector field averaged to cell centres, shape cells + (3,)."""
        lay = self.lay
        return jnp.stack([fluid.face_to_cell(faces[d], d, lay.periodic[d]) for d in range(3)], axis=-1)

    def samples(self, fl: FluidState, st):
        """Fluid velocity, voidage and pressure gradient at the particles.

        The cell velocity is the cell average of the superficial velocity eps u (continuous
        across a jump in eps) divided by the cell's eps: averaging u itself would give the first
        cells of a bed the mean of the clear-fluid and in-bed speeds.
        """
        grad_p = fluid.gradient(self.lay, fl.p, self.lay.outlet_pressure, fixed_faces="extrapolate")
        eps_f = fluid.face_voidage(self.lay, fl.eps)
        u_cell = self.cell_vector(tuple(eps_f[d] * fl.u[d] for d in range(3))) / fl.eps[..., None]
        return (exchange.interpolate(st, u_cell), exchange.interpolate(st, fl.eps),
                exchange.interpolate(st, self.cell_vector(grad_p)))

    def voidage(self, st, volume):
        """Clamped voidage of particles with kernel ``st`` and the number of clamped cells."""
        eps, clamped = exchange.voidage(st, volume, self.lay.shape, self.dv, self.cfg.coupling.eps_floor)
        return eps, clamped.astype(jnp.int32)


def _escaped(cm: dem.ContactModel, ps: ParticleState):
    out = jnp.zeros((), bool)
    for axis, side in cm.wall_axes_sides:
        x = ps.position[:, axis]
        out = out | jnp.any((x < 0.0) if side == 0 else (x > cm.size[axis]))
    return out


def _nonfinite(*arrays):
    bad = jnp.zeros((), bool)
    for a in arrays:
        bad = bad | ~jnp.all(jnp.isfinite(a))
    return bad


def _build_step(s: _Static):
    lay = s.lay
    g = s.gravity
    g_fluid = s.fluid_gravity

    def step(state: State, params: Params) -> State:
        fl, ps, nbrs = state.fluid, state.particles, state.neighbors
        n = ps.position.shape[0]
        dtype = fl.p.dtype
        if n == 0:
            zero = fluid.zero_faces(lay, dtype)
            fl_new, _ = fluid.advance(lay, fl, fl.eps, zero, s.dt, s.rho, s.mu, g_fluid, s.cfg.fluid.advection,
                                      s.cfg.fluid.cg_tol, s.cfg.fluid.cg_maxiter)
            clamped = jnp.zeros((), jnp.int32)
        else:
            volume = dem.sphere_volume(ps.radius)
            st0 = s.stencil(ps.position)
            constant = ps.mass[:, None] * jnp.asarray(g, dtype) + volume[:, None] * jnp.asarray((0, 0, s.drive), dtype)
            if s.fluid_forces:
                u_p, eps_p, grad_p = s.samples(fl, st0)
                constant = constant - volume[:, None] * grad_p

                def drag_fn(v):
                    return s.law(u_p - v, eps_p, ps.radius, s.rho, s.mu, params)
            else:
                def drag_fn(v):
                    return jnp.zeros_like(v)

            def body(carry, _):
                p_state, nb, impulse, f_prev = carry
                p_state, nb, f_d = dem.substep(s.cm, p_state, nb, s.dt_dem, constant, drag_fn)
                # The half kicks deliver the drag as dt/2 (F_start + F_end) per substep.
                impulse = impulse + 0.5 * s.dt_dem * (f_prev + f_d)
                return (p_state, nb, impulse, f_d), None

            if s.fixed:
                # A fixed bed: no motion, the fluid feels the drag of particles at rest.
                f_d = drag_fn(jnp.zeros_like(ps.velocity))
                impulse = s.dt * f_d
                ps = dataclasses.replace(ps, drag=f_d, force=f_d)
            else:
                init = (ps, nbrs, jnp.zeros_like(ps.velocity), ps.drag)
                (ps, nbrs, impulse, _), _ = lax.scan(body, init, None, length=s.n_sub)

            if s.two_way:
                st1 = st0 if s.fixed else s.stencil(ps.position)
                eps_new, clamped = s.voidage(st1, volume)
                f_cell = -exchange.deposit(st0, impulse, lay.shape) / (s.dt * s.dv)
                force = tuple(fluid.cell_to_face(f_cell[..., d], d, lay.periodic[d]) for d in range(3))
                fl_new, phi = fluid.advance(lay, fl, eps_new, force, s.dt, s.rho, s.mu, g_fluid,
                                            s.cfg.fluid.advection, s.cfg.fluid.cg_tol, s.cfg.fluid.cg_maxiter)
                if not s.fixed:
                    g_phi = fluid.gradient(lay, phi, 0.0, fixed_faces="extrapolate")
                    kick = exchange.interpolate(st1, s.cell_vector(g_phi))
                    dv = -s.dt * s.rho * volume[:, None] * kick / ps.mass[:, None]
                    ps = dataclasses.replace(ps, velocity=ps.velocity + dv)
            else:
                fl_new = fl  # at rest, eps = 1, hydrostatic: the uncoupled fluid never changes
                clamped = jnp.zeros((), jnp.int32)
        d = state.diagnostics
        overflow = d.overflow
        if nbrs is not None:
            overflow = overflow | (jnp.asarray(nbrs.did_buffer_overflow) != 0)
        diag = Diagnostics(
            max_cfl=jnp.maximum(d.max_cfl, fluid.cfl_number(lay, fl_new.u, s.dt)),
            eps_clamped=d.eps_clamped + clamped,
            nonfinite=d.nonfinite | _nonfinite(ps.position, ps.velocity, fl_new.p, *fl_new.u),
            escaped=d.escaped | _escaped(s.cm, ps),
            overflow=overflow)
        steps = state.steps + 1
        return State(fluid=fl_new, particles=ps, neighbors=nbrs, time=(steps * s.dt).astype(dtype), steps=steps,
                     diagnostics=diag)

    return step


class Step:
    """``step(state, params) -> state``, jitted; built by :func:`make_step`."""

    def __init__(self, cfg: Config):
        self.cfg = validate(cfg)
        self.static = _Static(cfg)
        self.raw = _build_step(self.static)
        self._jitted = jax.jit(self.raw)
        self._chunks = {}

    def __call__(self, state: State, params: Params) -> State:
        return self._jitted(state, params)

    def chunk_fn(self, n_steps: int, checkpoint_steps: bool = False):
        """Pure function advancing ``n_steps`` fluid steps (a scan); ``checkpoint_steps``: each
        step under ``jax.checkpoint`` (reverse mode then keeps step states, not DEM residuals)."""
        one = jax.checkpoint(self.raw) if checkpoint_steps else self.raw

        def run(state, params):
            return lax.scan(lambda s, _: (one(s, params), None), state, None, length=n_steps)[0]

        return run

    def chunk(self, n_steps: int):
        """Jitted ``chunk_fn`` (cached)."""
        if n_steps not in self._chunks:
            self._chunks[n_steps] = jax.jit(self.chunk_fn(n_steps))
        return self._chunks[n_steps]


def make_step(cfg: Config) -> Step:
    """Build the coupled, jitted step for ``cfg``."""
    return Step(cfg)


# ---------------------------------------------------------------------------
# initial state


def _initial_forces(s: _Static, ps: ParticleState, nbrs, fl: FluidState, params: Params) -> ParticleState:
    """Contact and drag forces at t = 0, which start the first Verlet half kick."""
    f_d = jnp.zeros_like(ps.velocity)
    if s.fluid_forces:
        u_p, eps_p, _ = s.samples(fl, s.stencil(ps.position))
        f_d = s.law(u_p - ps.velocity, eps_p, ps.radius, s.rho, s.mu, params)
    f_c, t_c, hist, whist = dem.contact_forces(s.cm, ps, nbrs, ps.velocity, ps.omega, 0.0)
    return dataclasses.replace(ps, force=f_c + f_d, drag=f_d, torque=t_c, history=hist, wall_history=whist)


def init(cfg: Config, capacity: Optional[int] = None):
    """Initial ``(state, params)`` for a validated configuration (runs outside jit)."""
    validate(cfg)
    dtype = dtype_of(cfg)
    s = _Static(cfg)
    ps, nbrs = dem.initial_state(cfg, dtype, capacity)
    params = exchange.params_from_config(cfg, dtype)

    @jax.jit  # one compilation instead of many small eager ones
    def fields_and_forces(ps, nbrs, params):
        if ps.position.shape[0] and s.two_way:
            eps, _ = s.voidage(s.stencil(ps.position), dem.sphere_volume(ps.radius))
        else:
            eps = jnp.ones(s.lay.shape, dtype)
        fl = FluidState(u=fluid.initial_velocity(cfg, dtype), p=fluid.hydrostatic_pressure(cfg, dtype), eps=eps)
        if ps.position.shape[0]:
            ps = _initial_forces(s, ps, nbrs, fl, params)
        return fl, ps

    fl, ps = fields_and_forces(ps, nbrs, params)
    diag = Diagnostics(max_cfl=jnp.zeros((), dtype), eps_clamped=jnp.zeros((), jnp.int32),
                       nonfinite=jnp.zeros((), bool), escaped=jnp.zeros((), bool), overflow=jnp.zeros((), bool))
    state = State(fluid=fl, particles=ps, neighbors=nbrs, time=jnp.zeros((), dtype), steps=jnp.zeros((), jnp.int32),
                  diagnostics=diag)
    return state, params


# ---------------------------------------------------------------------------
# checks at the edge


def check(state: State, cfg: Config) -> None:
    """Raise :class:`SimulationError` for a failed runtime check (host side)."""
    d = jax.device_get(state.diagnostics)
    t = float(state.time)
    if bool(d.nonfinite):
        raise SimulationError(f"NaN detected by t = {t:.4g} s in the particles or the fluid; "
                              f"reduce time.dt or raise coupling.substeps")
    if float(d.max_cfl) > cfg.fluid.cfl_max:
        raise SimulationError(f"CFL number {float(d.max_cfl):.3g} exceeded fluid.cfl_max = {cfg.fluid.cfl_max} "
                              f"by t = {t:.4g} s; reduce time.dt (now {cfg.time.dt:g} s)")
    if bool(d.escaped):
        raise SimulationError(f"a particle left the domain by t = {t:.4g} s (through a wall); "
                              f"reduce time.dt/coupling.substeps or stiffen contact.stiffness")
    if cfg.coupling.on_eps_floor == "error" and int(d.eps_clamped) > 0:
        raise SimulationError(f"eps floor coupling.eps_floor = {cfg.coupling.eps_floor} reached in "
                              f"{int(d.eps_clamped)} cell-steps by t = {t:.4g} s; coarsen the grid (domain.cells), "
                              f"use coupling.kernel=trilinear or lower coupling.eps_floor (allowed (0, 1))")


def _grow_neighbours(step: Step, state: State) -> State:
    """Reallocate the neighbour list with more room (outside jit), histories carried over."""
    nbrs = state.neighbors
    ps = state.particles
    cfg = step.cfg
    # Room for the old capacity (at least 8 slots) on top of what the current packing needs.
    new = dem.allocate_neighbours(cfg, ps.position, extra_capacity=max(8, dem.neighbour_capacity(nbrs)))
    history = dem.remap_history(nbrs.idx, new.idx, ps.history, ps.position.shape[0])
    return dataclasses.replace(state, neighbors=new, particles=dataclasses.replace(ps, history=history))


def advance_chunk(step: Step, state: State, params: Params, n_steps: int, max_regrow: int = 8) -> State:
    """``n_steps`` jitted steps; on neighbour-list overflow reallocate and redo the chunk."""
    for _ in range(max_regrow + 1):
        new = step.chunk(n_steps)(state, params)
        if new.neighbors is None or not bool(new.diagnostics.overflow):
            return new
        state = _grow_neighbours(step, state)
    raise SimulationError("neighbour list kept overflowing after reallocation; particles are packing "
                          "far denser than at the start (check contact.stiffness)")


def _traced(*trees) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def rollout(step: Step, state: State, params: Params, n_steps: int, save_every: Optional[int] = None,
            callback=None, checkpoint_steps: bool = False):
    """Run ``n_steps`` fluid steps; return ``(final_state, frames)``.

    ``frames`` is a :class:`Frame` whose leaves have a leading axis of
    ``n_steps // save_every`` (the state after every ``save_every`` steps).

    Under a JAX transformation (``jax.grad``, ``jax.jit``) the rollout is a
    ``lax.scan`` over ``jax.checkpoint``-ed chunks of ``save_every`` steps, so
    reverse-mode memory grows with the number of chunks plus one chunk's
    steps. With ``checkpoint_steps`` each fluid step inside a chunk is checkpointed too, so the
    memory is about (chunks + ``save_every``) states plus one fluid step's DEM residuals, for one
    more forward pass (docs/performance.md: 1.4 GiB for 24,750 spheres x 10,080 substeps). Called on
    concrete arrays it runs the same chunks from Python,
    reallocating the neighbour list on overflow and raising
    :class:`SimulationError` when a runtime check fails; ``callback(state)``
    is then called after every chunk (progress bars, output).
    """
    save_every = int(save_every or n_steps)
    if n_steps < 1 or save_every < 1 or n_steps % save_every:
        raise ValueError(f"n_steps = {n_steps} must be a positive multiple of save_every = {save_every}")
    n_chunks = n_steps // save_every
    if _traced(state, params):
        chunk = jax.checkpoint(step.chunk_fn(save_every, checkpoint_steps))

        def outer(s, _):
            s = chunk(s, params)
            return s, frame_of(s)

        return lax.scan(outer, state, None, length=n_chunks)
    frames = []
    for _ in range(n_chunks):
        state = advance_chunk(step, state, params, save_every)
        check(state, step.cfg)
        frames.append(frame_of(state))
        if callback is not None:
            callback(state)
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *frames)
    return state, stacked
