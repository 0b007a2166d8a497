"""The coordinator: our fluid and a DEM side taking turns (serial) or running at once (parallel).

Each coupling interval is one fluid step of ``time.dt`` (the DEM's ``coupling.substeps``
substeps). With x^k, v^k the particles and F^k the fluid at t^k:

* **serial**: the forcing of F^k at x^k goes to the DEM, which advances to t^{k+1}; the fluid
  then steps with the voidage at x^{k+1} and the drag impulse of the interval deposited at x^k.
  This is the monolithic step (:mod:`cfddem_jax.step`) cut in two at the same place: with our own
  DEM (:class:`~cfddem_jax.partitioned.dem_side.OwnDem`) it reproduces it to round-off.
* **parallel**: at t^k the forcing of F^k at x^k goes to the DEM, and while the DEM advances to
  t^{k+1} the fluid steps from F^k with the particles of the interval before (the voidage at x^k,
  the impulse of interval k - 1 deposited at x^{k-1}). The fluid lags the particles by one
  interval; the momentum exchanged is the same, one interval late.

In both, the pressure-increment impulse of a fluid step (the monolithic step's kick) travels with
the next forcing and the DEM applies it first; the particle velocities this side reports include
it. The DEM's clock is read back every interval and must equal the fluid's.
"""

from __future__ import annotations

import dataclasses
import functools
import time as _time

import jax
import jax.numpy as jnp
import numpy as np

from .. import fluid, output, simulation, step as _step
from ..config import with_updates
from ..dem import ParticleState
from ..drag import sphere_volume
from ..fluid import FluidState
from . import transport
from .dem_side import OwnDem
from .liggghts import LiggghtsDem
from .messages import FORCING, PartitionError


@functools.partial(jax.jit, static_argnums=0)
def _forcing(s, params, fl, position, velocity, radius, mass, kick):
    params = _step.cast_params(params, fl.p.dtype)
    st0 = s.stencil(position)
    return _step.forcing(s, params, fl, st0, velocity + kick / mass[:, None], radius, kick)


@functools.partial(jax.jit, static_argnums=0)
def _fluid(s, params, fl, x0, x1, radius, impulse):
    params = _step.cast_params(params, fl.p.dtype)
    return _step.fluid_interval(s, params, fl, s.stencil(x0), s.stencil(x1), sphere_volume(radius), impulse)


@functools.partial(jax.jit, static_argnums=0)
def _voidage(s, position, radius):
    return s.voidage(s.stencil(position), sphere_volume(radius))[0]


@dataclasses.dataclass
class Timing:
    """Wall seconds of a partitioned run's intervals: ``fluid`` (this side computing), ``wait``
    (waiting for the DEM's answer beyond the fluid's own work), ``exchange`` (building and sending
    the forcing), ``dem`` (the DEM's own compute, as it reports it). ``transfer`` is what the wait
    held beyond the DEM's compute: the messages' way there and back (serial scheme)."""

    fluid: float = 0.0
    wait: float = 0.0
    exchange: float = 0.0
    dem: float = 0.0
    intervals: int = 0

    @property
    def transfer(self) -> float:
        return max(self.wait - self.dem, 0.0)


class Coupled:
    """A partitioned run of the validated configuration ``cfg`` over ``link`` (a transport of
    :mod:`cfddem_jax.partitioned.transport`); ``scheme``: ``serial`` or ``parallel`` (default: the
    configuration's ``coupling.scheme``; ``monolithic`` there means serial).

    ``advance(n)`` runs n coupling intervals and returns a :class:`cfddem_jax.step.State` (the
    particles as the DEM reported them, for output and checks); ``state`` is the latest one.
    """

    def __init__(self, cfg, link, scheme=None):
        self.link = link
        try:
            self._start(cfg, scheme)
        except BaseException:
            link.close()  # a DEM child that refused, or a DEM that sent nonsense, is not left running
            raise

    def _start(self, cfg, scheme):
        self.scheme = scheme or (cfg.coupling.scheme if cfg.coupling.scheme != "monolithic" else "serial")
        if self.scheme not in ("serial", "parallel"):
            raise PartitionError(f"scheme {self.scheme!r}: serial or parallel")
        self.cfg = cfg = with_updates(cfg, {"coupling.scheme": self.scheme})  # validated for a partitioned run
        link = self.link
        # This side holds the fluid only: the particles are the DEM's, so none are built here.
        self.static = simulation.static_of(cfg)
        self.dtype = simulation.dtype_of(cfg)
        self.params = simulation.params_of(cfg, self.dtype)
        self.diagnostics = simulation.initial_diagnostics(cfg, self.dtype)
        self.timing = Timing()
        self.remote = link.start(dict(config=output.config_json(cfg), dt=self.static.dt))
        dt_dem = float(self.remote.get("dt_dem", 0.0))
        if abs(dt_dem * self.static.substeps - self.static.dt) > 1e-9 * self.static.dt:
            raise PartitionError(f"the DEM steps {dt_dem:g} s, but time.dt / coupling.substeps = "
                                 f"{self.static.dt_dem:g} s: make them equal")
        self.count = int(self.remote.get("count", -1))
        t, p = link.particles()
        self._p = self._particles(p, t, 0)
        # The fluid at rest, with the voidage of the DEM's particles (a user's LIGGGHTS input brings its own).
        self.fl = FluidState(u=simulation.initial_velocity(cfg, self.dtype), p=simulation.hydrostatic_pressure(cfg, self.dtype),
                             eps=_voidage(self.static, jnp.asarray(self._p["position"]), jnp.asarray(self._p["radius"])))
        self.steps = 0
        self.kick = np.zeros_like(self._p["velocity"])
        self.previous = None  # (x^{k-1}, impulse of interval k-1): what the parallel fluid steps with
        self.state = self._state()

    # -- what arrives from the DEM

    def _particles(self, arrays, t, steps):
        expected = steps * self.static.dt
        if abs(t - expected) > 1e-9 * max(self.static.dt, abs(expected)):
            raise PartitionError(f"the DEM's clock reads t = {t:.9g} s where the fluid is at {expected:.9g} s")
        shapes = dict(position=(self.count, 3), velocity=(self.count, 3), radius=(self.count,), mass=(self.count,),
                      impulse=(self.count, 3))
        p = {}
        for key, shape in shapes.items():
            if key not in arrays:
                raise PartitionError(f"the DEM sent no {key}")
            p[key] = np.asarray(arrays[key], self.dtype)
            if p[key].shape != shape:
                raise PartitionError(f"the DEM sent {key} of shape {p[key].shape}, not {shape} for the {self.count} "
                                     "particles of its hello")
            if not np.all(np.isfinite(p[key])):
                raise PartitionError(f"the DEM sent a non-finite {key} by t = {t:.6g} s; reduce time.dt or raise "
                                     "coupling.substeps")
        return p

    def _state(self):
        """A :class:`State` of the fluid and the particles as reported (velocities with the kick)."""
        p = self._p
        n = p["position"].shape[0]
        z3 = jnp.zeros((n, 3), self.dtype)
        v = p["velocity"] + self.kick / p["mass"][:, None]
        ps = ParticleState(position=jnp.asarray(p["position"]), velocity=jnp.asarray(v), omega=z3, force=z3,
                           drag=z3, torque=z3, history=jnp.zeros((n, 0, 3), self.dtype),
                           wall_history=jnp.zeros((n, 0, 3), self.dtype), radius=jnp.asarray(p["radius"]),
                           mass=jnp.asarray(p["mass"]))
        return _step.State(fluid=self.fl, particles=ps, neighbors=None, time=jnp.asarray(self.steps * self.static.dt,
                                                                                         self.dtype),
                           steps=jnp.asarray(self.steps, jnp.int32), diagnostics=self.diagnostics)

    def _diagnose(self, clamped):
        d, s, fl = self.diagnostics, self.static, self.fl
        self.diagnostics = dataclasses.replace(
            d, max_cfl=jnp.maximum(d.max_cfl, fluid.cfl_number(s.layout, fl.u, s.dt).astype(self.dtype)),
            eps_clamped=d.eps_clamped + clamped,
            nonfinite=d.nonfinite | _step.nonfinite(fl.p, *fl.u),  # the particles' arrays: _particles
            escaped=d.escaped | _step.escaped(s.box, jnp.asarray(self._p["position"])))

    # -- one interval

    def _forcing_of(self, fl, p):
        fc = _forcing(self.static, self.params, fl, jnp.asarray(p["position"]), jnp.asarray(p["velocity"]),
                      jnp.asarray(p["radius"]), jnp.asarray(p["mass"]), jnp.asarray(self.kick, self.dtype))
        return {k: np.asarray(getattr(fc, k)) for k in FORCING}

    def _fluid_step(self, x0, x1, radius, impulse):
        fl, clamped, kick = _fluid(self.static, self.params, self.fl, jnp.asarray(x0), jnp.asarray(x1),
                                   jnp.asarray(radius), jnp.asarray(impulse))
        jax.block_until_ready(fl.p)
        return fl, clamped, np.asarray(kick)

    def interval(self):
        tm, p = self.timing, self._p
        t0 = _time.perf_counter()
        pending = self.link.submit((self.steps + 1) * self.static.dt, self._forcing_of(self.fl, p))
        t1 = _time.perf_counter()
        tm.exchange += t1 - t0
        if self.scheme == "parallel":
            x0, impulse = self.previous if self.previous is not None else (p["position"], np.zeros_like(p["impulse"]))
            fl, clamped, kick = self._fluid_step(x0, p["position"], p["radius"], impulse)
            t2 = _time.perf_counter()
            t, arrays = pending.wait()
            tm.fluid, tm.wait = tm.fluid + t2 - t1, tm.wait + _time.perf_counter() - t2
            new = self._particles(arrays, t, self.steps + 1)
            self.previous = (p["position"], new["impulse"])
        else:
            t, arrays = pending.wait()
            t2 = _time.perf_counter()
            new = self._particles(arrays, t, self.steps + 1)
            fl, clamped, kick = self._fluid_step(p["position"], new["position"], new["radius"], new["impulse"])
            tm.wait, tm.fluid = tm.wait + t2 - t1, tm.fluid + _time.perf_counter() - t2
        self.fl, self.kick, self._p = fl, kick, new
        tm.dem += float(arrays.get("dem_s", 0.0))
        tm.intervals += 1
        self.steps += 1
        self._diagnose(clamped)

    def advance(self, n: int):
        """``n`` coupling intervals; the :class:`State` after them (checked: CFL, NaN, walls)."""
        for _ in range(n):
            self.interval()
        self.state = self._state()
        _step.check(self.state, self.cfg)
        return self.state

    def rollout(self, n_steps: int, save_every=None, callback=None):
        """``(final_state, frames)`` as :func:`cfddem_jax.rollout` returns them: frames after every
        ``save_every`` intervals (default: the end only)."""
        save_every = int(save_every or n_steps)
        if n_steps < 1 or save_every < 1 or n_steps % save_every:
            raise ValueError(f"n_steps = {n_steps} must be a positive multiple of save_every = {save_every}")
        frames = []
        for _ in range(n_steps // save_every):
            frames.append(_step.frame_of(self.advance(save_every)))
            if callback is not None:
                callback(self.state)
        return self.state, jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *frames)

    def close(self):
        self.link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def link_for(dem: str, process: bool = False, connect=None, timeout: float = 120.0, log=None):
    """The link to the DEM named ``dem`` (``own``, ``liggghts``, ``liggghts:IN_FILE``): in this
    process, in a child process (``process``) or at the address of a running ``cfddem dem-serve``
    (``connect``); ``log``: where LIGGGHTS in this process writes its log."""
    if connect:
        return transport.ZmqLink(connect, timeout=timeout)
    if process:
        return transport.spawn(dem, timeout)
    return transport.InProcess(dem_factory(dem, log=log), timeout=timeout)


def dem_factory(dem: str, log=None):
    """``cfg -> DEM side`` for ``own`` or ``liggghts[:IN_FILE]`` (``log``: where LIGGGHTS writes its log)."""
    name, _, path = dem.partition(":")
    if name == "own" and not path:
        return OwnDem
    if name == "liggghts":
        return lambda cfg: LiggghtsDem(cfg, input_file=path or None, log=log)
    raise PartitionError(f"--dem {dem}: own or liggghts[:IN_FILE]")
