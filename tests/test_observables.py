"""Calibration observables: each equals its case's summary key, and its derivative through the
rollout matches central finite differences (float64), starting from rest (zero slip)."""

import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import case_calibration as cc
from cfddem_jax import cases, observables

# case -> (short-run settings, the constant differentiated, its relative finite-difference step).
# The poured bed's 1000 spheres collide from the start: a contact that begins or ends between the
# two runs of a difference makes the observables rough on scales above ~1e-7 of the constant (at
# 1e-5 a difference is off by 15 %; over 0.1 s by orders of magnitude), so its differences are
# taken 1e-7 apart over 20 fluid steps, where they agree with the derivative to 1e-5.
SHORT = {
    "single-sphere": ((("time.t_end", "0.1"),), "fluid.mu", 1e-5),
    "small-cloud": ((("time.t_end", "0.1"),), "particles.rho", 1e-5),
    "packed-bed": ((("time.t_end", "0.02"), ("output.interval", "0.02")), "fluid.mu", 1e-5),
    "fluidized-bed": ((("time.t_end", "0.02"), ("output.interval", "0.01")), "domain.inlet_velocity", 1e-7),
}


def test_every_observable_belongs_to_a_case_that_is_checked():
    named = {c for o in observables.OBSERVABLES.values() for c in (o.cases or ())}
    assert named - set(SHORT) == {"packed-bed-inlet"}  # the same function as packed-bed's, checked there
    assert set(observables.for_case("single-sphere")) == {"final_fall_velocity", "final_velocity_x", "terminal_velocity"}
    with pytest.raises(ValueError, match="'bed_height' is not a calibration observable of case 'single-sphere'"):
        observables.get("bed_height", "single-sphere")


@pytest.mark.parametrize("case", list(SHORT))
def test_observables_equal_the_summary_and_their_gradients_finite_differences(case):
    sets, key, step = SHORT[case]
    keys = tuple(observables.for_case(case))
    runs = [cc.Run(sets=sets, measured=tuple((k, 1.0) for k in keys))]
    prob = cc.problem(case, (key,), runs)
    cfg = prob.configs[0]
    # The summary of the same run, computed as `cfddem run` does.
    state, params = cd.init(cfg)
    final, frames = cd.rollout(prob.step, state, params, n_steps=cfg.n_steps, save_every=cfg.save_every)
    summary = cases.summarize(cfg, final, frames)
    f = cc.observables_function(prob, 1)
    x = prob.start[key]
    values, jac, _ = f(np.array([[x]]))
    values, jac = np.asarray(values)[0, 0], np.asarray(jac)[0, 0, :, 0]
    assert np.all(np.isfinite(values)) and np.all(np.isfinite(jac))
    # The summary's run may take the compiled contact kernels and the traced one JAX's: the same
    # forces to round-off, which 1000 colliding spheres amplify to ~1e-7 in 0.1 s.
    for k, v in zip(keys, values):
        assert v == pytest.approx(summary[k], rel=1e-6, abs=1e-12), k
    h = step * abs(x)
    up, _, _ = f(np.array([[x + h]]))
    down, _, _ = f(np.array([[x - h]]))
    fd = (np.asarray(up)[0, 0] - np.asarray(down)[0, 0]) / (2 * h)
    # Relative to the largest value of the same unit: a mean x velocity near zero (a residual of the
    # spheres' opposite motions) has a derivative of the same absolute accuracy as the fall speed's.
    units = [observables.OBSERVABLES[k].unit for k in keys]
    for k, unit, g, d in zip(keys, units, jac, fd):
        size = max(abs(v) for v, u in zip(values, units) if u == unit)
        assert g == pytest.approx(d, rel=1e-4, abs=1e-6 * size / abs(x)), k


def test_gradient_is_finite_at_zero_slip():
    # One fluid step from rest: every particle and the fluid start still, the slip is zero.
    runs = [cc.Run(sets=(("time.t_end", "0.005"), ("output.interval", "0.005")),
                   measured=(("terminal_velocity", 1.0), ("final_fall_velocity", 1.0)))]
    prob = cc.problem("single-sphere", ("fluid.mu", "particles.rho", "drag.a", "drag.d"), runs)
    assert prob.configs[0].n_steps == 1
    values, jac, _ = cc.observables_function(prob, 1)(np.array([[prob.start[k] for k in prob.fit]]))
    assert np.all(np.isfinite(np.asarray(values))) and np.all(np.isfinite(np.asarray(jac)))
