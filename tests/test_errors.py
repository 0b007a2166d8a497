"""Bad input gets one clear error naming the key and the allowed range."""

import dataclasses

import jax.numpy as jnp
import pytest

import cfddem_jax as cd
from cfddem_jax.config import ConfigError

SPHERE = "single-sphere"


@pytest.mark.parametrize("key,value,allowed", [
    ("particles.radius", "-0.01", "> 0"),
    ("particles.rho", "0", "> 0"),
    ("particles.count", "-3", ">= 0"),
    ("fluid.mu", "-1", "> 0"),
    ("fluid.rho", "abc", "number"),
    ("drag.law", "ergun", "di_felice, stokes, schiller_naumann, gidaspow"),
    ("drag.slip", "relative", "superficial, interstitial"),
    ("drag.a", "-1", "> 0"),
    ("coupling.two_way", "maybe", "true or false"),
    ("coupling.substeps", "0", ">= 1"),
    ("coupling.substeps", "1.5", "integer"),
    ("time.dt", "-1e-3", "> 0"),
    ("time.t_end", "0", "> 0"),
    ("contact.restitution", "1.5", "(0.0, 1.0]"),
    ("domain.z_lo", "open", "periodic, wall, inlet, outlet"),
])
def test_bad_value_names_key_and_range(key, value, allowed):
    with pytest.raises(ConfigError) as err:
        cd.with_updates(cd.cases.get("small-cloud"), {key: value})
    msg = str(err.value)
    assert msg.startswith(key)
    assert allowed in msg


def test_count_on_a_case_with_explicit_positions():
    with pytest.raises(ConfigError, match=r"^particles\.count .*particles\.positions"):
        cd.with_updates(cd.cases.get(SPHERE), {"particles.count": "10"})


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match=r"^fluid\.viscosity .*unknown key.*fluid\.mu"):
        cd.with_updates(cd.cases.get(SPHERE), {"fluid.viscosity": "1"})


def test_dem_step_above_contact_time_limit():
    with pytest.raises(ConfigError, match=r"^coupling\.substeps .*contact-time limit .*use substeps >= \d+"):
        cd.with_updates(cd.cases.get(SPHERE), {"coupling.substeps": "2"})


def test_inlet_cfl_above_limit_names_dt():
    updates = {"domain.z_lo": "inlet", "domain.z_hi": "outlet", "domain.inlet_velocity": "100", "time.dt": "0.005"}
    with pytest.raises(ConfigError, match=r"^time\.dt .*CFL .*fluid\.cfl_max"):
        cd.with_updates(cd.cases.get(SPHERE), updates)


def test_particle_outside_domain():
    with pytest.raises(ConfigError, match=r"^particles\.positions .*particle 0 .*inside the domain \[0, 0\.32\]"):
        cd.with_updates(cd.cases.get(SPHERE), {"particles.positions": ((0.04, 0.04, 0.5),)})


def test_too_many_particles_for_region():
    with pytest.raises(ConfigError, match=r"^particles\.count .*at most \d+ spheres"):
        cd.init(cd.with_updates(cd.cases.get("small-cloud"), {"particles.count": "100000"}))


def test_runtime_cfl_check_stops_the_run():
    cfg = cd.with_updates(cd.cases.get("small-cloud"), {"fluid.cfl_max": "1e-6", "time.t_end": "0.02"})
    state, params = cd.init(cfg)
    with pytest.raises(cd.SimulationError, match=r"CFL number .* exceeded fluid\.cfl_max = 1e-06.*time\.dt"):
        cd.rollout(cd.make_step(cfg), state, params, n_steps=10, save_every=5)


def test_nan_is_detected():
    cfg = cd.cases.get(SPHERE)
    state, params = cd.init(cfg)
    bad = dataclasses.replace(state, particles=dataclasses.replace(
        state.particles, velocity=state.particles.velocity.at[0, 2].set(jnp.nan)))
    with pytest.raises(cd.SimulationError, match="NaN detected"):
        cd.rollout(cd.make_step(cfg), bad, params, n_steps=2, save_every=2)


def test_eps_floor_reached_is_an_error_when_asked():
    cfg = cd.with_updates(cd.cases.get("small-cloud"), {"coupling.eps_floor": "0.995", "coupling.on_eps_floor": "error",
                                                   "time.t_end": "0.02"})
    state, params = cd.init(cfg)
    with pytest.raises(cd.SimulationError, match=r"eps floor coupling\.eps_floor = 0\.995 reached"):
        cd.rollout(cd.make_step(cfg), state, params, n_steps=2, save_every=2)
