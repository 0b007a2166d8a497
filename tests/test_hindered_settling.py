"""Validation case 4 at test size: hindered settling against the model's own force balance."""

import math

import numpy as np

import cfddem_jax as cd
from cfddem_jax.exchange import settling_velocity

REDUCED = {"domain.size": (0.5, 0.5, 1.0), "domain.cells": (5, 5, 10), "time.t_end": 0.51, "output.interval": 0.03}


def _fit_exponent(eps, ratio):
    """Least-squares n of u/u_t0 = eps^n (through the origin in log-log)."""
    x, y = np.log(eps), np.log(ratio)
    return float(np.sum(x * y) / np.sum(x * x))


def test_fitted_exponent_matches_the_uniform_suspension_force_balance():
    # For a uniform suspension in a closed vessel the drag balances eps V g (rho_p - rho_f) at a
    # slip u/eps (derived in exchange.settling_velocity and docs/design.md). The simulated n must be
    # within 0.15 of the n that balance predicts at the same voidages (issue #3), and inside the
    # Richardson–Zaki band 2.33–4.65.
    eps_sim, ratio_sim, ratio_fb = [], [], []
    for count in (774, 332, 155):  # nominal voidage 0.65, 0.85, 0.93 in the reduced box
        cfg = cd.with_updates(cd.cases.get("hindered-settling"), dict(REDUCED, **{"particles.count": count}))
        state, params = cd.init(cfg)
        final, frames = cd.rollout(cd.make_step(cfg), state, params, n_steps=cfg.n_steps,
                                   save_every=cfg.save_every)
        s = cd.cases.summarize(cfg, final, frames)
        assert s["measurement_frames"] >= 3
        u0 = s["terminal_velocity_single"]
        eps_sim.append(s["voidage"])
        ratio_sim.append(s["settling_velocity"] / u0)
        ratio_fb.append(settling_velocity(cfg, s["voidage"]) / u0)
    n_sim = _fit_exponent(eps_sim, ratio_sim)
    n_fb = _fit_exponent(eps_sim, ratio_fb)
    assert abs(n_sim - n_fb) <= 0.15
    assert 2.33 <= n_sim <= 4.65
    assert math.isclose(s["reynolds"], 49.6, rel_tol=0.01)  # the paper's Re ~ 50
