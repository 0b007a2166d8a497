"""The DEM side of a partitioned run: what a DEM must offer, and ours.

A DEM side is any object with

* ``hello() -> dict``: ``name``, ``count`` (particles), ``dt_dem`` (s, its step) and ``time`` (s);
* ``particles() -> (time, arrays)``: its clock (s) and the arrays of a ``particles`` message
  (:mod:`cfddem_jax.partitioned.messages`), ordered by particle id;
* ``advance(to_time, forcing) -> (time, arrays)``: apply ``forcing["kick"]`` (N s) to the
  velocities, advance to ``to_time`` (s) under the fluid forces of the other ``forcing`` arrays,
  and answer as ``particles()`` does, with the drag impulse received over the interval;
* ``close()``.

:class:`OwnDem` is the DEM half of our own step (:func:`cfddem_jax.step.particles_interval`,
the same function the monolithic step calls), so a partitioned run with it reproduces the
monolithic run to round-off. ``cfddem_jax.partitioned.liggghts.LiggghtsDem`` drives LIGGGHTS.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import step as _step
from ..simulation import init, static_of
from ..step import Forcing
from .messages import FORCING, PartitionError


@functools.partial(jax.jit, static_argnums=0)
def _advance(s, ps, nbrs, fc, params):
    params = _step.cast_params(params, ps.position.dtype)
    ps = _step.with_mass(ps, params)
    return _step.particles_interval(s, params, ps, nbrs, fc)


def check_interval(name: str, time: float, to_time: float, dt: float) -> None:
    """Refuse an ``advance`` that is not one coupling interval ``dt`` (s) on from ``time``."""
    if abs(to_time - (time + dt)) > 1e-9 * max(dt, abs(to_time)):
        raise PartitionError(f"{name}: asked to advance from t = {time:.9g} s to {to_time:.9g} s; it advances "
                             f"one coupling interval of {dt:g} s at a time")


def _arrays(ps, impulse):
    return dict(position=np.asarray(ps.position), velocity=np.asarray(ps.velocity), radius=np.asarray(ps.radius),
                mass=np.asarray(ps.mass), impulse=np.asarray(impulse))


class OwnDem:
    """cfddem-jax's DEM for a validated configuration ``cfg``: its particles, contacts and walls,
    ``coupling.substeps`` substeps per interval of ``time.dt``, the drag recomputed every substep
    with ``drag.law`` from the fluid velocity and voidage of the forcing."""

    name = "cfddem-jax DEM"

    def __init__(self, cfg):
        state, self.params = init(cfg)
        self.static = static_of(cfg)
        self.ps, self.nbrs = state.particles, state.neighbors
        self.steps = 0
        self.impulse = jnp.zeros_like(self.ps.velocity)

    @property
    def time(self) -> float:
        return self.steps * self.static.dt

    def hello(self) -> dict:
        return dict(name=self.name, count=int(self.ps.position.shape[0]), dt_dem=self.static.dt_dem, time=self.time)

    def particles(self):
        return self.time, _arrays(self.ps, self.impulse)

    def advance(self, to_time: float, forcing: dict):
        check_interval(self.name, self.time, to_time, self.static.dt)
        dtype = self.ps.position.dtype
        fc = Forcing(**{k: jnp.asarray(forcing[k], dtype) for k in FORCING})
        ps, nbrs = self.ps, self.nbrs
        for _ in range(8):
            new_ps, new_nbrs, impulse = _advance(self.static, ps, nbrs, fc, self.params)
            if new_nbrs is None or not bool(new_nbrs.did_buffer_overflow):
                break
            ps, nbrs = _step.grow_neighbours(ps, nbrs)
        else:
            raise PartitionError(f"{self.name}: the neighbour list kept overflowing")
        self.ps, self.nbrs, self.impulse = new_ps, new_nbrs, impulse
        self.steps += 1
        return self.particles()

    def close(self) -> None:
        pass
