"""Validation case 1 at test size: terminal velocity of one sphere in still fluid."""

import math

import numpy as np
import pytest

import cfddem_jax as cd


def analytic_terminal_velocity(r, rho_p, rho_f, mu, g=9.81):
    # v_t = sqrt(4 g D (rho_p - rho_f) / (3 rho_f C_D)), C_D = (0.63 + 4.8/sqrt(Re))^2 (Dallavalle,
    # the C_D of Di Felice's law), Re = rho_f v_t D / mu; solved by fixed-point iteration.
    D = 2 * r
    v = 0.01
    for _ in range(500):
        re = rho_f * v * D / mu
        cd_ = (0.63 + 4.8 / math.sqrt(re)) ** 2
        v = math.sqrt(4 * g * D * (rho_p - rho_f) / (3 * rho_f * cd_))
    return v


# Reynolds number tolerances: mu is rounded to three figures, so each run's Re sits off its round target
# by a fixed amount (measured 9.8e-4, 4.6e-3 and 3.2e-4 of it).
@pytest.mark.parametrize("mu,t_end,re_target,re_tol", [(0.073, 0.3, 1.0, 5e-3), (0.0185, 0.3, 10.0, 2e-2),
                                                       (0.00357, 0.6, 100.0, 2e-3)])
def test_terminal_velocity_meets_dallavalles_force_balance(mu, t_end, re_target, re_tol):
    # Default precision (float32). The reference is the force balance of Dallavalle's C_D (1948), solved
    # above without the package: the run meets it to 3.8e-5, 3.7e-5 and 3.6e-5 at Re = 1, 10, 100
    # (measured), pinned at 2e-4, well inside the 5e-4 of the validation report's rows. The fluid stays
    # at rest because the sphere's force is spread evenly over the box's cross-section (dx = 40 r).
    cfg = cd.with_updates(cd.cases.get("single-sphere"), {"fluid.mu": mu, "time.t_end": t_end})
    assert cfg.precision == "float32"
    state, params = cd.init(cfg)
    n = cfg.n_steps
    final, frames = cd.rollout(cd.make_step(cfg), state, params, n_steps=n, save_every=n)
    summary = cd.cases.summarize(cfg, final, frames)
    expected = analytic_terminal_velocity(0.001, 2500.0, 1000.0, mu)
    assert summary["terminal_velocity"] == pytest.approx(expected, rel=2e-4)
    # The package's host solve of the same balance, in float64: measured within 3e-13.
    assert summary["analytic_terminal_velocity"] == pytest.approx(expected, rel=1e-12)
    assert summary["reynolds"] == pytest.approx(re_target, rel=re_tol)
    assert not summary["reached_floor"]
    assert final.position.dtype == np.float32


def test_hindered_settling_case_reports_its_keys():
    # Reduced size; the comparison with the model's force balance is in tests/test_validation.py.
    # Here: the summary exists and is physical (hindered, so slower than one sphere).
    cfg = cd.with_updates(cd.cases.get("hindered-settling"), {
        "domain.size": (0.5, 0.5, 1.0), "domain.cells": (5, 5, 10), "particles.count": 400, "time.t_end": 0.6})
    state, params = cd.init(cfg)
    final, frames = cd.rollout(cd.make_step(cfg), state, params, n_steps=cfg.n_steps, save_every=cfg.save_every)
    s = cd.cases.summarize(cfg, final, frames)
    # The host solves of u_t0 and its Re against the balance above: measured within 2e-13.
    u0 = analytic_terminal_velocity(0.03, 2500.0, 1000.0, 1.0)
    assert s["terminal_velocity_single"] == pytest.approx(u0, rel=1e-12)
    assert s["reynolds"] == pytest.approx(2 * 1000.0 * 0.03 * u0 / 1.0, rel=1e-12)
    assert s["measurement_frames"] >= 3
    assert 0.5 < s["voidage"] < 1.0
    assert 0.0 < s["settling_velocity"] < u0
    assert 0.0 < s["force_balance_settling_velocity"] < u0
