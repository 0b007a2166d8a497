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


@pytest.mark.parametrize("mu,t_end,re_target", [(0.073, 0.3, 1.0), (0.0185, 0.3, 10.0), (0.00357, 0.6, 100.0)])
def test_terminal_velocity_within_three_percent(mu, t_end, re_target):
    # Default precision (float32). Tolerance 3% (the validation report's); the fluid stays at rest because the
    # sphere's force is spread evenly over the box's cross-section (dx = 40 r).
    cfg = cd.with_updates(cd.cases.get("single-sphere"), {"fluid.mu": mu, "time.t_end": t_end})
    assert cfg.precision == "float32"
    state, params = cd.init(cfg)
    n = cfg.n_steps
    final, frames = cd.rollout(cd.make_step(cfg), state, params, n_steps=n, save_every=n)
    summary = cd.cases.summarize(cfg, final, frames)
    expected = analytic_terminal_velocity(0.001, 2500.0, 1000.0, mu)
    assert summary["terminal_velocity"] == pytest.approx(expected, rel=0.03)
    assert summary["analytic_terminal_velocity"] == pytest.approx(expected, rel=1e-6)
    assert summary["reynolds"] == pytest.approx(re_target, rel=0.3)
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
    u0 = analytic_terminal_velocity(0.03, 2500.0, 1000.0, 1.0)
    assert s["terminal_velocity_single"] == pytest.approx(u0, rel=1e-6)
    assert s["reynolds"] == pytest.approx(2 * 1000.0 * 0.03 * u0 / 1.0, rel=1e-6)
    assert s["measurement_frames"] >= 3
    assert 0.5 < s["voidage"] < 1.0
    assert 0.0 < s["settling_velocity"] < u0
    assert 0.0 < s["force_balance_settling_velocity"] < u0
