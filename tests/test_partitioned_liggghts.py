"""Partitioned coupling with LIGGGHTS 3.8 as the DEM (through its C library).

The reference is the monolithic run of the same case: a different DEM code (its integrator,
its contact implementation and its drag beta (u - v) with beta frozen over an interval) gives
the same physics within 1% (a single sphere's terminal velocity), 3% (hindered settling) and 5%
(the small cloud's mean velocity over time). Skipped, with what to install, where LIGGGHTS is
missing; CI installs it (.ci/run).
"""

import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import cases, partitioned as pt
from cfddem_jax.validation import mu_for_reynolds
from util import monolithic, partitioned


def liggghts_available():
    try:
        from cfddem_jax.partitioned.liggghts import _library

        _library()
        return True
    except pt.PartitionError:
        return False


pytestmark = pytest.mark.skipif(not liggghts_available(),
                                reason="LIGGGHTS not installed (apt-get install liggghts libliggghts3)")


@pytest.mark.parametrize("re", [1.0, 10.0, 100.0])
def test_liggghts_single_sphere_terminal_velocity_within_1_percent(re):
    base = cases.get("single-sphere")
    cfg = cd.with_updates(base, {"fluid.mu": mu_for_reynolds(base, re), "time.t_end": 0.3 if re < 100 else 0.6})
    mono, frames = monolithic(cfg, save_every=cfg.save_every)
    ref = cases.summarize(cfg, mono, frames)
    for scheme in ("serial", "parallel"):
        final, frames = partitioned(cfg, pt.InProcess(pt.dem_factory("liggghts")), scheme, save_every=cfg.save_every)
        got = cases.summarize(cfg, final, frames)
        assert got["terminal_velocity"] == pytest.approx(ref["terminal_velocity"], rel=0.01), scheme
    assert ref["reynolds"] == pytest.approx(re, rel=0.3)


@pytest.mark.parametrize("count", [1500, 3000, 6000])
def test_liggghts_hindered_settling_within_3_percent(count):
    cfg = cd.with_updates(cases.get("hindered-settling"), {"particles.count": count})
    mono, frames = monolithic(cfg, save_every=cfg.save_every)
    ref = cases.hindered_settling_measurement(cfg, frames)
    final, frames = partitioned(cfg, pt.InProcess(pt.dem_factory("liggghts")), save_every=cfg.save_every)
    got = cases.hindered_settling_measurement(cfg, frames)
    assert ref["measurement_frames"] >= 3
    assert got["settling_velocity"] == pytest.approx(ref["settling_velocity"], rel=0.03)
    assert got["voidage"] == pytest.approx(ref["voidage"], rel=0.01)


def test_liggghts_small_cloud_mean_velocity_within_5_percent():
    cfg = cases.get("small-cloud")
    mono, frames_m = monolithic(cfg, save_every=cfg.save_every)
    final, frames_p = partitioned(cfg, pt.InProcess(pt.dem_factory("liggghts")), save_every=cfg.save_every)
    vm, vp = (np.asarray(f.velocity)[:, :, 2].mean(axis=1) for f in (frames_m, frames_p))
    assert vm[-1] < -0.1  # falling, well past the start
    np.testing.assert_allclose(vp, vm, rtol=0.05)
    assert final.position.shape == (150, 3)


def test_liggghts_own_input_file_brings_its_particles(tmp_path):
    """A user's input file replaces the written one; its particles are the run's."""
    from cfddem_jax.partitioned import liggghts

    cfg = cases.get("single-sphere")
    data = tmp_path / "two.data"
    liggghts.write_data(str(data), cfg, np.array([[0.03, 0.04, 0.2], [0.05, 0.04, 0.25]]), np.zeros((2, 3)),
                        np.array([0.001, 0.001]))
    lines = liggghts.input_commands(cfg, str(data))
    (tmp_path / "in.two").write_text("\n".join(lines) + "\n")
    final, _ = partitioned(cfg, pt.InProcess(pt.dem_factory(f"liggghts:{tmp_path / 'in.two'}")), n_steps=10)
    assert final.particles.position.shape == (2, 3)
    assert np.all(np.asarray(final.velocity)[:, 2] < 0)
