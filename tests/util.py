"""Small helpers shared by the tests (configs are built with the public API)."""

import os

import pytest

import cfddem_jax as cd
from cfddem_jax.config import Config, CouplingConfig, DomainConfig, TimeConfig


def require(available: bool, what: str, install: str):
    """Skip where ``what`` is missing, but fail under CI (CI=true): .ci/run installs it, so a CI run
    that skipped would pass without having run the tests that need it."""
    if available:
        return
    if os.environ.get("CI") == "true":
        pytest.fail(f"{what} missing, and CI=true: {install}")
    pytest.skip(f"{what} not available here ({install})")


def particles_only(positions, velocities=None, radius=0.01, size=(1.0, 1.0, 1.0), gravity=(0.0, 0.0, -9.81),
                   dt=1e-3, substeps=10, **updates) -> Config:
    """A pure-DEM configuration (no fluid forces) in float64."""
    cfg = Config(name="test", domain=DomainConfig(size=size, cells=(2, 2, 2)),
                 coupling=CouplingConfig(two_way=False, fluid_forces=False, substeps=substeps),
                 time=TimeConfig(dt=dt, t_end=1.0), gravity=gravity, precision="float64")
    base = {"particles.positions": tuple(map(tuple, positions)), "particles.radius": radius}
    if velocities is not None:
        base["particles.velocities"] = tuple(map(tuple, velocities))
    base.update(updates)
    return cd.with_updates(cfg, base)


def value_and_gradient(fn, **options):
    """(value, gradient) functions of ``fn`` from one jitted ``jax.value_and_grad(fn, **options)``:
    the finite differences and the gradient they check share one compiled program."""
    import jax

    both = jax.jit(jax.value_and_grad(fn, **options))
    return (lambda *args: both(*args)[0]), (lambda *args: both(*args)[1])


def run(cfg, n_steps, save_every=None, state=None, params=None):
    if state is None:
        state, params = cd.init(cfg)
    step = cd.make_step(cfg)
    return cd.rollout(step, state, params, n_steps=n_steps, save_every=save_every or n_steps)


def monolithic(cfg, n_steps=None, save_every=None):
    """(final state, frames) of the monolithic run of ``cfg`` (default: to its t_end)."""
    state, params = cd.init(cfg)
    n = n_steps or cfg.n_steps
    return cd.rollout(cd.make_step(cfg), state, params, n_steps=n, save_every=save_every or n)


def partitioned(cfg, link, scheme="serial", n_steps=None, save_every=None):
    """(final state, frames) of ``cfg`` run partitioned over ``link``."""
    from cfddem_jax import partitioned as pt

    n = n_steps or cfg.n_steps
    with pt.Coupled(cfg, link, scheme=scheme) as c:
        return c.rollout(n, save_every or n)
