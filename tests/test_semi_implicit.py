"""Semi-implicit drag: a DEM step past the explicit drag limit, against the model's force balance."""

import jax
import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import calibration, config, exchange, simulation

# Glass spheres of d = 100 um in water at eps = 0.8: the drag relaxation time at the voidage floor
# (0.3) is 5.3e-5 s, the box's fluid step 4.7e-4 s.
FINE = calibration.DataRow(voidage=0.8, settling_velocity=1.0, radius=5e-5, rho_p=2500.0, rho_f=1000.0, mu=1e-3)


def _one_substep(drag):
    base = calibration.row_config(FINE, box=calibration.SettlingBox(replicas=1))
    # One DEM substep per fluid step, with contacts soft enough for it (t_c scales as k^-1/2).
    return config.with_updates(base, {"coupling.drag": drag, "coupling.substeps": 1,
                                      "contact.stiffness": base.contact.stiffness / (1.02 * base.coupling.substeps**2)})


def test_explicit_drag_past_its_limit_is_refused_naming_the_option_that_lifts_it():
    with pytest.raises(config.ConfigError) as err:
        _one_substep("explicit")
    text = str(err.value)
    assert "coupling.substeps" in text and "relaxation time" in text and "coupling.drag = semi_implicit" in text


def test_dense_bound_is_shorter_than_stokes():
    # At low Re, Di Felice's drag at eps is Stokes' on the superficial slip eps (u - v) times eps^-a:
    # eps^(1 - a) = 0.3^-2.7 ~ 26 at the floor (Re ~ 1 here adds ~1%). The bound must see it.
    cfg = _one_substep("semi_implicit")
    m, r = config.smallest_particle(cfg)
    stokes = m / (6 * np.pi * cfg.fluid.mu * r)
    assert stokes / config.drag_relaxation_time(cfg) == pytest.approx(0.3 ** (1 - 3.7), rel=0.05)


def test_semi_implicit_suspension_settles_at_the_force_balance_at_nine_times_the_explicit_step():
    # Verification: the periodic box's settling speed against the law's uniform-suspension force
    # balance (exchange.settling_velocity), 1e-4 relative (explicit boxes reach 1e-3, docs/calibration.md).
    cfg = _one_substep("semi_implicit")
    assert cfg.dt_dem > 8 * config.drag_relaxation_time(cfg)
    state, params = cd.init(cfg)
    final, frames = cd.rollout(cd.make_step(cfg), state, params, n_steps=cfg.n_steps, save_every=1)
    speeds = np.asarray(calibration.speed_series(simulation.layout(cfg), final.particles.radius, frames,
                                                 float(np.prod(cfg.domain.size))))
    law = config.drag_law(cfg, jax.numpy.float64)
    expected = exchange.settling_velocity(law, FINE.radius, FINE.rho_p, FINE.rho_f, FINE.mu, 9.81, FINE.voidage)
    assert np.all(np.isfinite(speeds))
    assert speeds[len(speeds) // 2:].mean() == pytest.approx(expected, rel=1e-4)
