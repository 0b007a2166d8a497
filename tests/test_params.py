"""Every physical constant is traced: gradients with respect to each (against central finite
differences, float64), no recompilation for new constants, with_params' checks, ensembles."""

import dataclasses
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax.config import Config, CouplingConfig, DomainConfig, FluidConfig, TimeConfig
from util import value_and_gradient

N_STEPS, SUBSTEPS = 10, 10  # 100 DEM substeps
R = 0.0025


def _pile(model="linear", velocities=True, inlet=0.005, gap=0.0049):
    """Eight spheres in two touching layers on the inlet face of a periodic-x/y column with an
    upward flow: pair and wall contacts (sliding, with random velocities), drag, buoyancy."""
    xs = [(0.01 + gap * i, 0.01 + gap * j, R - 1e-4 + gap * k) for i in range(2) for j in range(2) for k in range(2)]
    vel = np.random.default_rng(3).uniform(-0.3, 0.3, (len(xs), 3)) if velocities else np.zeros((len(xs), 3))
    faces = dict(x_lo="periodic", x_hi="periodic", y_lo="periodic", y_hi="periodic", z_lo="inlet", z_hi="outlet")
    cfg = Config(name="test", domain=DomainConfig(size=(0.04, 0.04, 0.08), cells=(2, 2, 4), inlet_velocity=inlet,
                                                  **faces),
                 fluid=FluidConfig(cg_tol=1e-13, cg_maxiter=500),
                 coupling=CouplingConfig(substeps=SUBSTEPS), time=TimeConfig(dt=1e-3, t_end=N_STEPS * 1e-3),
                 precision="float64")
    return cd.with_updates(cfg, {"particles.positions": tuple(map(tuple, xs)),
                                 "particles.velocities": tuple(map(tuple, vel)), "particles.radius": R,
                                 "contact.model": model, "contact.stiffness": 20.0, "contact.youngs_modulus": 2e4,
                                 "contact.friction": 0.3, "contact.restitution": 0.6})


def _height_loss(cfg):
    # The state is an argument, not a constant of the compiled loss, so that piles that differ only
    # in their state and constants lower to the same program and can share the compilation cache.
    state, params = cd.init(cfg)
    step = cd.make_step(cfg)

    def loss_from(params, v0, state):
        s = dataclasses.replace(state, particles=dataclasses.replace(state.particles, velocity=v0))
        final, _ = cd.rollout(step, s, params, n_steps=N_STEPS, save_every=5)
        return jnp.mean(final.position[:, 2])

    value, grad = value_and_gradient(loss_from, argnums=(0, 1))
    return (lambda params, v0: value(params, v0, state)), (lambda params, v0: grad(params, v0, state)), state, params


def _central_difference(loss, params, v0, key, rel=1e-6):
    value = float(dict(_leaves(params))[key])
    h = rel * abs(value)
    up = loss(cd.with_params(params, {key: value + h}), v0)
    down = loss(cd.with_params(params, {key: value - h}), v0)
    return float(up - down) / (2 * h)


def _leaves(params):
    from cfddem_jax.params import leaves_with_keys

    return leaves_with_keys(params)


@pytest.mark.parametrize("model,keys", [
    ("linear", ("fluid.mu", "fluid.rho", "particles.rho", "contact.friction", "contact.restitution",
                "contact.stiffness", "domain.inlet_velocity", "drag.a")),
    ("hertz", ("contact.youngs_modulus", "contact.poisson", "contact.friction")),
    ("linear, model B", ("fluid.mu", "particles.rho", "drag.a")),
])
def test_gradient_of_height_matches_finite_differences(model, keys):
    cfg = _pile(model.split(",")[0])
    if model.endswith("model B"):
        cfg = cd.with_updates(cfg, {"coupling.formulation": "B"})
    loss, grad, state, params = _height_loss(cfg)
    v0 = state.particles.velocity
    # Contacts are active: the pile is pressed together, with walls (checked: forces at t = 0).
    assert float(jnp.abs(state.particles.force).max()) > 0
    g_params, g_v = grad(params, v0)
    grads = dict(_leaves(g_params))
    for key in keys:
        fd = _central_difference(loss, params, v0, key)
        assert fd != 0.0, key
        assert float(grads[key]) == pytest.approx(fd, rel=1e-4), key
    # ... and with respect to an initial particle velocity (from the state).
    h = 1e-7
    bump = jnp.zeros_like(v0).at[0, 0].set(h)
    fd = float(loss(params, v0 + bump) - loss(params, v0 - bump)) / (2 * h)
    assert fd != 0.0 and float(g_v[0, 0]) == pytest.approx(fd, rel=1e-4)


def _bed():
    """A fixed bed of 16 spheres between an inlet and a pressure outlet."""
    xs = [(0.005 + 0.01 * i, 0.005 + 0.01 * j, 0.03 + 0.01 * k) for i in range(2) for j in range(2) for k in range(4)]
    faces = dict(x_lo="periodic", x_hi="periodic", y_lo="periodic", y_hi="periodic", z_lo="inlet", z_hi="outlet")
    cfg = Config(name="test", domain=DomainConfig(size=(0.02, 0.02, 0.1), cells=(2, 2, 10), inlet_velocity=0.01,
                                                  **faces),
                 fluid=FluidConfig(mu=0.01, cg_tol=1e-13, cg_maxiter=500), coupling=CouplingConfig(substeps=1),
                 time=TimeConfig(dt=1e-3, t_end=0.02), precision="float64")
    return cd.with_updates(cfg, {"particles.positions": tuple(map(tuple, xs)), "particles.radius": 0.004,
                                 "particles.fixed": True})


@pytest.mark.parametrize("formulation", ["A", "B"])
def test_gradient_of_bed_pressure_drop_matches_finite_differences(formulation):
    cfg = cd.with_updates(_bed(), {"coupling.formulation": formulation})
    state, params = cd.init(cfg)
    step = cd.make_step(cfg)

    def bed_drop(params):
        final, _ = cd.rollout(step, state, params, n_steps=20, save_every=10)
        return jnp.mean(final.fluid.p[:, :, 1]) - jnp.mean(final.fluid.p[:, :, -2])

    value, grad = value_and_gradient(bed_drop)

    def drop(params, v0):  # v0 unused: the bed is fixed
        return value(params)

    grads = dict(_leaves(grad(params)))
    assert float(drop(params, None)) > 0
    for key in ("fluid.mu", "fluid.rho", "domain.inlet_velocity", "drag.a", "drag.d"):
        fd = _central_difference(drop, params, None, key)
        assert fd != 0.0 and float(grads[key]) == pytest.approx(fd, rel=1e-4), key


@pytest.mark.parametrize("case", ["zero slip", "first touch", "zero slip, model B"])
def test_gradient_is_finite_at_zero_slip_and_first_touch(case):
    # Zero slip: everything at rest, no inflow. First touch: neighbours exactly touching (overlap 0).
    cfg = _pile(velocities=False, inlet=0.0, gap=2 * R if case == "first touch" else 0.0049)
    cfg = cd.with_updates(cfg, {"gravity": (0.0, 0.0, 0.0)}) if case.startswith("zero slip") else cfg
    cfg = cd.with_updates(cfg, {"coupling.formulation": "B"}) if case.endswith("model B") else cfg
    _, grad, state, params = _height_loss(cfg)
    grads = grad(params, state.particles.velocity)
    assert all(np.isfinite(np.asarray(leaf)).all() for leaf in jax.tree_util.tree_leaves(grads))


class _Compiles(logging.Handler):
    def __init__(self):
        super().__init__()
        self.messages = []

    def emit(self, record):
        text = record.getMessage()
        if "ompil" in text:
            self.messages.append(text)


def test_new_params_do_not_recompile():
    cfg = cd.with_updates(cd.cases.get("small-cloud"), {"particles.count": 30, "time.t_end": 0.02,
                                                       "output.interval": 0.01})
    state, params = cd.init(cfg)
    step = cd.make_step(cfg)
    cd.rollout(step, state, params, n_steps=cfg.n_steps, save_every=cfg.save_every)
    cd.rollout(step, state, cd.with_params(params, {"fluid.rho": 1100.0}), n_steps=cfg.n_steps,
               save_every=cfg.save_every)  # eager helpers of a rollout, compiled once
    step(state, params)
    other = cd.with_params(params, {"fluid.mu": 0.002, "contact.friction": 0.3, "contact.stiffness": 2e4,
                                    "particles.rho": 2600.0, "drag.a": 3.5, "gravity": (0.0, 0.0, -9.0)})
    state, _ = cd.init(cfg)  # a new initial state of the same shapes needs nothing new either
    handler = _Compiles()
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles():
            final, _ = cd.rollout(step, state, other, n_steps=cfg.n_steps, save_every=cfg.save_every)
            step(state, other)
    finally:
        logger.removeHandler(handler)
    assert handler.messages == []
    assert float(final.position[:, 2].mean()) != float(state.position[:, 2].mean())


def test_with_params_checks_like_the_configuration():
    state, params = cd.init(cd.cases.get("single-sphere"))
    new = cd.with_params(params, {"fluid.mu": "0.02", "contact.friction": 0.3})
    assert float(new.fluid.mu) == pytest.approx(0.02) and float(new.contact.friction) == pytest.approx(0.3)
    for updates, key, words in [({"fluid.mu": -1.0}, "fluid.mu", "> 0"),
                                ({"contact.restitution": 1.5}, "contact.restitution", "(0.0, 1.0]"),
                                ({"contact.youngs_modulus": 1e6}, "contact.youngs_modulus", "not a traced constant"),
                                ({"particles.count": 3}, "particles.count", "recompiles"),
                                ({"fluid.mu": "fast"}, "fluid.mu", "must be a number")]:
        with pytest.raises(cd.ConfigError, match=None) as err:
            cd.with_params(params, updates)
        assert str(err.value).startswith(key) and words in str(err.value)


def test_rollout_takes_any_step_function():
    cfg = cd.with_updates(cd.cases.get("single-sphere"), {"time.t_end": 0.01})
    state, params = cd.init(cfg)
    step = cd.make_step(cfg)

    def heavier(state, params):  # a user's wrapped step: denser particles
        return step(state, cd.with_params(params, {"particles.rho": 5000.0}))

    mine, _ = cd.rollout(heavier, state, params, n_steps=5)
    ref, _ = cd.rollout(step, state, cd.with_params(params, {"particles.rho": 5000.0}), n_steps=5)
    np.testing.assert_array_equal(np.asarray(mine.velocity), np.asarray(ref.velocity))


def test_params_of_another_dtype_are_cast_to_the_state():
    # A float64 constant with a float32 state crashed inside lax.scan (carry type mismatch).
    cd.init(cd.with_updates(cd.cases.get("single-sphere"), {"precision": "float64"}))  # x64 on
    cfg = cd.with_updates(cd.cases.get("single-sphere"), {"time.t_end": 0.01})
    state, params = cd.init(cfg)
    wide = dataclasses.replace(params, drag=dataclasses.replace(params.drag, a=jnp.asarray(3.7, jnp.float64)))
    step = cd.make_step(cfg)
    a, _ = cd.rollout(step, state, wide, n_steps=5)
    b, _ = cd.rollout(step, state, params, n_steps=5)
    assert a.velocity.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(a.velocity), np.asarray(b.velocity))
    g = jax.jit(jax.grad(lambda p: cd.rollout(step, state, p, n_steps=5)[0].position[0, 2]))(wide)
    assert np.isfinite(float(g.drag.a))


def test_check_reports_an_overflowed_neighbour_list():
    # A traced rollout cannot grow the list: contacts beyond its slots are dropped, and check must say so.
    cfg = cd.with_updates(_pile(), {"contact.skin": 1e-6})
    state, params = cd.init(cfg)
    nb = state.neighbors
    small = dataclasses.replace(nb, idx=nb.idx[:, :1], max_occupancy=1)
    ps = dataclasses.replace(state.particles, history=state.particles.history[:, :1])
    state = dataclasses.replace(state, neighbors=small, particles=ps)
    step = cd.make_step(cfg)
    final, _ = jax.jit(lambda s, p: cd.rollout(step, s, p, n_steps=2))(state, params)
    assert bool(final.diagnostics.overflow)
    with pytest.raises(cd.SimulationError, match="neighbour list overflowed"):
        cd.check(final)


def test_ensemble_members_equal_separate_runs():
    cfg = cd.with_updates(cd.cases.get("small-cloud"), {"particles.count": 30, "time.t_end": 0.02,
                                                       "output.interval": 0.01, "precision": "float64"})
    updates = [{"fluid.mu": 1e-3}, {"fluid.mu": 3e-3, "contact.friction": 0.2}, {"particles.seed": 4},
               {"particles.rho": 3000.0}]
    state, params = cd.ensemble(cfg, updates)
    assert state.position.shape == (4, 30, 3) and params.fluid.mu.shape == (4,)
    step = cd.make_step(cfg)
    final, frames = cd.rollout(step, state, params, n_steps=cfg.n_steps, save_every=cfg.save_every)
    assert frames.position.shape == (4, 2, 30, 3)
    for m, u in enumerate(updates):
        c = cd.with_updates(cfg, u)
        s, p = cd.init(c)
        ref, _ = cd.rollout(cd.make_step(c), s, p, n_steps=c.n_steps, save_every=c.save_every)
        np.testing.assert_allclose(np.asarray(final.position[m]), np.asarray(ref.position), rtol=0, atol=1e-12)
    with pytest.raises(cd.ConfigError, match="^particles.count"):
        cd.ensemble(cfg, [{}, {"particles.count": 31}])
