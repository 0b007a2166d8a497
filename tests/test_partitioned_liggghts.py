"""Partitioned coupling with LIGGGHTS 3.8 as the DEM (through its C library).

The reference is the monolithic run of the same case (for the single sphere, the force balance that
run meets to 4e-5): a different DEM code (its integrator, its contact implementation and its drag
beta (u - v) with beta frozen over an interval) gives the same physics, measured within 3.8e-5 (a
single sphere's terminal velocity), 1.8e-4 (hindered settling) and 2.0e-3 (the small cloud's mean
velocity over time); the tolerances are 5 or 6 times those.
Skipped, with what to install, where LIGGGHTS is missing, except under CI=true, where that fails:
.ci/run installs it.
"""

import numpy as np
import pytest
from test_single_sphere import analytic_terminal_velocity
from util import monolithic, partitioned, require

import cfddem_jax as cd
from cfddem_jax import cases, partitioned as pt
from cfddem_jax.lab.validation import mu_for_reynolds


def liggghts_available():
    try:
        from cfddem_jax.partitioned.liggghts import _library

        _library()
        return True
    except pt.PartitionError:
        return False


HAVE_LIGGGHTS = liggghts_available()


@pytest.fixture(autouse=True)
def needs_liggghts():
    require(HAVE_LIGGGHTS, "LIGGGHTS' library (ctypes 'liggghts')",
            "apt-get install liggghts libliggghts3, as .ci/run does")


@pytest.mark.parametrize("re", [1.0, 10.0, 100.0])
def test_liggghts_single_sphere_terminal_velocity(re):
    # Against Dallavalle's force balance, which the monolithic run of these cases meets to 4e-5
    # (tests/test_single_sphere.py, and the validation's single-sphere rows, whose Re = 10 run is this one).
    base = cases.get("single-sphere")
    mu = mu_for_reynolds(base, re)
    cfg = cd.with_updates(base, {"fluid.mu": mu, "time.t_end": 0.3 if re < 100 else 0.6})
    expected = analytic_terminal_velocity(0.001, 2500.0, 1000.0, mu)
    for scheme in ("serial", "parallel"):
        final, frames = partitioned(cfg, pt.InProcess(pt.dem_factory("liggghts")), scheme, save_every=cfg.save_every)
        got = cases.summarize(cfg, final, frames)
        assert got["terminal_velocity"] == pytest.approx(expected, rel=2e-4), scheme  # measured 2.2e-5 to 3.8e-5
        assert got["reynolds"] == pytest.approx(re, rel=2e-4), scheme


@pytest.mark.parametrize("count", [1500, 6000])  # a dilute and a dense suspension
def test_liggghts_hindered_settling(count):
    cfg = cd.with_updates(cases.get("hindered-settling"), {"particles.count": count})
    mono, frames = monolithic(cfg, save_every=cfg.save_every)
    ref = cases.hindered_settling_measurement(cfg, frames)
    final, frames = partitioned(cfg, pt.InProcess(pt.dem_factory("liggghts")), save_every=cfg.save_every)
    got = cases.hindered_settling_measurement(cfg, frames)
    assert ref["measurement_frames"] >= 3
    # Measured 1.8e-4 apart in speed (both counts), 6e-6 and 4.6e-5 in voidage.
    assert got["settling_velocity"] == pytest.approx(ref["settling_velocity"], rel=1e-3)
    assert got["voidage"] == pytest.approx(ref["voidage"], rel=3e-4)


def test_liggghts_small_cloud_mean_velocity():
    cfg = cases.get("small-cloud")
    mono, frames_m = monolithic(cfg, save_every=cfg.save_every)
    final, frames_p = partitioned(cfg, pt.InProcess(pt.dem_factory("liggghts")), save_every=cfg.save_every)
    vm, vp = (np.asarray(f.velocity)[:, :, 2].mean(axis=1) for f in (frames_m, frames_p))
    assert vm[-1] < -0.1  # falling, well past the start
    np.testing.assert_allclose(vp, vm, rtol=0.01)  # measured 2.0e-3 at most, in the first frames
    assert final.position.shape == (150, 3)


def _two_spheres(tmp_path, cfg, ids=(1, 2), extra=()):
    """A user's input file with two spheres under ids ``ids`` (the first at x = 0.03 m)."""
    from cfddem_jax.partitioned import liggghts

    data = tmp_path / "two.data"
    liggghts.write_data(str(data), cfg, np.array([[0.03, 0.04, 0.2], [0.05, 0.04, 0.25]]), np.zeros((2, 3)),
                        np.array([0.001, 0.0008]))
    lines = data.read_text().split("\n")
    for i, line in enumerate(lines):  # the Atoms and Velocities rows: seven words, the id first
        words = line.split()
        if len(words) == 7:
            lines[i] = " ".join([str(ids[int(words[0]) - 1])] + words[1:])
    data.write_text("\n".join(lines))
    commands = liggghts.input_commands(cfg, str(data)) + list(extra)
    path = tmp_path / "in.two"
    path.write_text("\n".join(commands) + "\n")
    return path


def test_liggghts_holds_a_sphere_in_a_cylindrical_column_as_our_dem_does():
    # A steel sphere (r = 5 mm) thrown sideways in water in a 6 cm cylinder: LIGGGHTS' written
    # input has the cylinder's wall (a zcylinder primitive) and no x or y planes, as ours. The
    # sphere bounces off the wall (it would reach the box's x face, 0.035 m from the axis, without
    # it) and its path stays ours to 0.6 mm through the first crossing (measured 0.5 mm; the
    # partitioned coupling's lag parts them later).
    cfg = cd.with_updates(cases.get("single-sphere"), {
        "fluid.mu": 1e-3, "particles.radius": 0.005, "particles.rho": 8000.0, "contact.stiffness": 5e3,
        "particles.positions": ((0.04, 0.04, 0.28),), "particles.velocities": ((1.0, 0.4, 0.0),),
        "domain.shape": "cylinder", "domain.diameter": 0.06, "domain.cells": (4, 4, 16), "time.t_end": 0.3})
    mono, frames_m = monolithic(cfg, save_every=cfg.save_every)
    final, frames_p = partitioned(cfg, pt.InProcess(pt.dem_factory("liggghts")), save_every=cfg.save_every)
    rho = [np.hypot(*(np.asarray(f.position)[:, 0, :2] - 0.04).T) for f in (frames_m, frames_p)]
    for r in rho:
        assert r.max() <= 0.025 + 5e-4  # R - r plus the contact's overlap
        assert r[0] > 0.02 and r[3] < 0.005  # out to the wall within 0.02 s, back across the axis by 0.08 s
    np.testing.assert_allclose(rho[1][:4], rho[0][:4], atol=6e-4)


def test_liggghts_own_input_file_brings_its_particles_in_id_order(tmp_path):
    """A user's input file replaces the written one: its particles are the run's, reported by id
    whatever LIGGGHTS' own storage order (ids swapped, atom sorting on)."""
    cfg = cases.get("single-sphere")
    runs = {}
    for ids, sort in (((1, 2), "sort 0 0"), ((2, 1), "sort 1 0.001")):
        path = _two_spheres(tmp_path, cfg, ids)
        path.write_text(path.read_text().replace("sort 0 0", sort))
        runs[ids], _ = partitioned(cfg, pt.InProcess(pt.dem_factory(f"liggghts:{path}")), n_steps=20)
    a, b = runs[(1, 2)], runs[(2, 1)]
    assert a.position.shape == (2, 3)
    np.testing.assert_allclose(np.asarray(b.position)[::-1], np.asarray(a.position), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(b.particles.radius), [0.0008, 0.001])
    # The bigger sphere falls faster (Re ~ 10: v_t grows with r), so the ids followed their spheres.
    va, vb = np.asarray(a.velocity)[:, 2]
    assert va < vb < 0


def test_liggghts_input_in_other_units_is_refused(tmp_path):
    cfg = cases.get("single-sphere")
    path = _two_spheres(tmp_path, cfg)
    path.write_text(path.read_text().replace("units si", "units cgs"))
    with pytest.raises(pt.PartitionError, match="units 'LIGGGHTS units cgs'"):
        partitioned(cfg, pt.InProcess(pt.dem_factory(f"liggghts:{path}")), n_steps=1)


def test_liggghts_error_in_a_child_process_is_reported_with_its_line(tmp_path):
    """LIGGGHTS ends its process on an error: in a child, the fluid side says so with LIGGGHTS' line."""
    from cfddem_jax.partitioned import transport

    cfg = cases.get("single-sphere")
    path = _two_spheres(tmp_path, cfg, extra=["fix broken all nonexistent/style"])
    with pytest.raises(pt.PartitionError, match=r"exited \(code \d+\) during the hello: ERROR"):
        pt.Coupled(cfg, transport.spawn(f"liggghts:{path}", timeout=60.0))


def test_liggghts_error_in_process_leaves_its_log_beside_the_output(tmp_path):
    """In this process LIGGGHTS' exit ends the run: the run says where LIGGGHTS logs, the log beside
    the output holds LIGGGHTS' ERROR line, and the exit note (even under --quiet) repeats it on
    stderr. A normal run's process exits cleanly (status 0, no crash at exit)."""
    import subprocess
    import sys

    cfg = cases.get("single-sphere")
    path = _two_spheres(tmp_path, cfg, extra=["fix broken all nonexistent/style"])
    out = tmp_path / "x.h5"
    p = subprocess.run([sys.executable, "-m", "cfddem_jax.cli", "run", "single-sphere", "--dem", f"liggghts:{path}",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode != 0
    log = f"{out}.liggghts.log"
    assert f"logs to {log}" in p.stderr and "Traceback" not in p.stderr
    assert 'ERROR: Invalid fix style: "nonexistent/style"' in open(log, errors="replace").read()
    quiet = subprocess.run([sys.executable, "-m", "cfddem_jax.cli", "run", "single-sphere", "--dem",
                            f"liggghts:{path}", "--out", str(tmp_path / "q.h5"), "--quiet"], capture_output=True,
                           text=True, timeout=300)
    (line,) = quiet.stderr.strip().splitlines()  # one line, ours
    assert quiet.returncode != 0
    assert line.startswith('cfddem: LIGGGHTS ended the process on an error: ERROR: Invalid fix style: '
                           '"nonexistent/style"') and line.endswith(f"(its log: {tmp_path / 'q.h5'}.liggghts.log)")
    good = subprocess.run([sys.executable, "-m", "cfddem_jax.cli", "run", "single-sphere", "--dem", "liggghts",
                           "--t-end", "0.02", "--out", str(tmp_path / "ok.h5"), "--quiet"], capture_output=True,
                          text=True, timeout=300)
    assert good.returncode == 0, good.stderr
