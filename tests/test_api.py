"""The research-script API of the README."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_single_sphere import analytic_terminal_velocity

import cfddem_jax as cd


def test_readme_research_script():
    cfg = cd.cases.get("single-sphere")
    state, params = cd.init(cfg)
    step = cd.make_step(cfg)
    final, saved = cd.rollout(step, state, params, n_steps=500, save_every=50)
    assert final.position.shape == (1, 3)
    assert saved.position.shape == (10, 1, 3)
    np.testing.assert_allclose(np.asarray(saved.time), np.arange(1, 11) * 50 * cfg.time.dt, rtol=1e-5)
    # At terminal speed after 2.5 s: the force balance of Dallavalle's C_D (1948), solved without the
    # package, is met to 3.6e-5 (measured).
    summary = cd.cases.summarize(cfg, final, saved)
    assert summary["terminal_velocity"] == pytest.approx(analytic_terminal_velocity(0.001, 2500.0, 1000.0, 0.0185),
                                                         rel=2e-4)


def test_step_is_pure_and_params_are_traced():
    # Changing a drag constant changes the result without rebuilding the step (no recompilation).
    cfg = cd.cases.get("single-sphere")
    state, params = cd.init(cfg)
    step = cd.make_step(cfg)
    a = step(state, params)
    other = dataclasses.replace(params, drag=dataclasses.replace(params.drag, e=params.drag.e * 2))
    b = step(state, other)
    jax.block_until_ready(b)
    assert step._jitted._cache_size() == 1
    assert float(b.particles.velocity[0, 2]) != float(a.particles.velocity[0, 2])
    # The input state stays usable (its buffers are not donated) and the step is a function of it:
    # the same input gives the same step again.
    again = step(state, params)
    np.testing.assert_array_equal(np.asarray(again.particles.velocity), np.asarray(a.particles.velocity))
    assert float(again.time) == float(a.time) > 0.0


def test_uncoupled_run_keeps_the_fluid_at_rest():
    # coupling.two_way = false: particles feel drag and buoyancy from a fluid that never moves.
    cfg = cd.with_updates(cd.cases.get("small-cloud"), {"coupling.two_way": "false", "particles.count": "20"})
    state, params = cd.init(cfg)
    final, _ = cd.rollout(cd.make_step(cfg), state, params, n_steps=50, save_every=25)
    assert all(float(jnp.abs(u).max()) == 0.0 for u in final.fluid.u)
    assert float(final.fluid.eps.min()) == 1.0
    np.testing.assert_array_equal(np.asarray(final.fluid.p), np.asarray(state.fluid.p))
    assert float(final.velocity[:, 2].mean()) < -0.1  # settling


def test_the_documented_set_keys_all_work():
    # The --set names the README lists, each with a valid value, applied to the default case.
    good = {"fluid.rho": "998", "fluid.mu": "0.002", "particles.radius": "0.006", "particles.rho": "2600",
            "particles.count": "100", "drag.law": "gidaspow", "drag.slip": "interstitial", "drag.a": "3.5",
            "drag.b": "0.6", "drag.c": "1.4", "drag.d": "0.6", "drag.e": "4.5", "coupling.two_way": "false",
            "coupling.substeps": "60", "time.dt": "0.001", "time.t_end": "0.5"}
    cfg = cd.with_updates(cd.cases.get("small-cloud"), good)
    assert cfg.particles.radius == 0.006 and cfg.particles.radius_range is None
    assert cfg.drag.law == "gidaspow" and cfg.coupling.two_way is False and cfg.coupling.substeps == 60
    for law in ("di_felice", "stokes", "schiller_naumann"):
        assert cd.with_updates(cfg, {"drag.law": law}).drag.law == law


def test_import_is_fast_and_does_not_load_jax_md():
    import subprocess
    import sys

    code = "import sys, cfddem_jax; print('jax_md' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "False"


def test_a_neighbour_list_loads_only_the_jax_md_modules_it_needs():
    # jax-md's own __init__ imports every submodule (8-10 s on 2 cores, rigid_body 6 of them); a
    # list takes partition and space only, and a later `import jax_md` is whole, with the same classes.
    import sys

    state, _ = cd.init(cd.with_updates(cd.cases.get("small-cloud"), {"particles.count": 20}))
    assert state.neighbors is not None and "jax_md.partition" in sys.modules
    assert "jax_md" not in sys.modules and "jax_md.rigid_body" not in sys.modules
    import jax_md

    assert type(state.neighbors) is jax_md.partition.NeighborList and hasattr(jax_md, "rigid_body")


def test_cloud_case_summary_by_size_class():
    # The paper's cloud at a tiny size: the summary splits the particles into the four radius
    # classes and reports each class's mean settling speed (the coupled-versus-uncoupled
    # criteria hold at full size only; see docs/validation/report.md).
    cfg = cd.with_updates(cd.cases.get("cloud"), {
        "domain.size": (0.4, 0.4, 0.8), "domain.cells": (4, 4, 8), "particles.count": 60,
        "particles.region": ((0.1, 0.1, 0.5), (0.3, 0.3, 0.7)), "time.t_end": 0.1})
    state, params = cd.init(cfg)
    final, frames = cd.rollout(cd.make_step(cfg), state, params, n_steps=cfg.n_steps, save_every=cfg.save_every)
    s = cd.cases.summarize(cfg, final, frames)
    r = np.asarray(state.particles.radius)
    assert sum(s["class_count"].values()) == 60
    assert s["class_count"]["A"] == int(np.sum(r < 0.010)) and s["class_count"]["D"] == int(np.sum(r >= 0.020))
    assert all(v > 0 for v in s["class_mean_velocity"].values())
