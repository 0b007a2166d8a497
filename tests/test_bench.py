"""``cfddem bench``: the problems are the peers' (same constants), and every figure is reported.

No timing is asserted here (benchmarks print figures; docs/performance.md has them): these tests
check what is run and what is printed.
"""

import json
import math
import os

import numpy as np
import pytest

import cfddem_jax as cd

from cfddem_jax import cli
from cfddem_jax.config import contact_time
from cfddem_jax.lab import bench


def settle_csv(tmp_path, n_side=3, layers=2):
    # The settling column's format, written here independently: d = 5 mm spheres, 0.05 mm lattice gap.
    a = 0.005 + 0.00005
    g = np.stack(np.meshgrid(np.arange(n_side), np.arange(n_side), np.arange(layers), indexing="ij"), -1)
    pos = (g.reshape(-1, 3) + 0.5) * a
    vel = np.random.default_rng(1).uniform(-0.05, 0.05, pos.shape)
    box = (n_side * a, n_side * a, layers * a * 1.2)
    path = tmp_path / "settle.csv"
    np.savetxt(path, np.hstack([pos, vel]), delimiter=",", comments="# ",
               header=f"box={box[0]:.6f},{box[1]:.6f},{box[2]:.6f} d=0.005 rho=2500.0\nx,y,z,vx,vy,vz")
    return path, pos, vel, box


def test_settle_column_in_memory_is_the_file_format(tmp_path):
    # settle_column(18) is the 2 x 2 x 5 lattice of settle_csv (a square column about three times as
    # tall as wide, whole layers: 20 spheres; velocities from its own seed); the CSV it writes reads
    # back exactly, and the peers' script writes the same column for LIGGGHTS.
    import subprocess
    import sys

    path, pos, _, box = settle_csv(tmp_path, n_side=2, layers=5)
    p, v, b = bench.settle_column(18)
    np.testing.assert_allclose(p, pos, atol=1e-12)
    np.testing.assert_allclose(b, box, atol=1e-6)
    assert np.abs(v).max() <= 0.05
    out = tmp_path / "again.csv"
    bench.write_settle_csv(out, p, v, b)
    p2, v2, b2 = bench.read_settle_csv(out)
    np.testing.assert_allclose(p2, p, atol=1e-9)
    np.testing.assert_allclose(v2, v, atol=1e-9)
    script = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "peers", "settle_data.py")
    subprocess.run([sys.executable, script, "18", str(tmp_path / "peer")], check=True, capture_output=True,
                   env=dict(os.environ, PYTHONPATH=os.path.join(os.path.dirname(__file__), "..")))
    lines = (tmp_path / "peer.data").read_text().splitlines()
    assert lines[2] == "20 atoms" and sum(1 for line in lines if line.endswith(" 0 0 0")) == 20
    np.testing.assert_allclose(bench.read_settle_csv(tmp_path / "peer.csv")[0], p, atol=1e-9)


def test_goldschmidt_lattice_is_the_tutorials():
    # DPMFoam's tutorial starts from 24,750 centres on a 3 mm lattice: 5 x 50 x 99 sites from
    # (-6, -73.5, 1.5) mm, all inside the 15 x 150 x 450 mm column (x, y centred on 0).
    pos = bench.goldschmidt_positions()
    assert pos.shape == (24750, 3)
    np.testing.assert_allclose(pos.min(0), (-0.006, -0.0735, 0.0015))
    np.testing.assert_allclose(pos.max(0), (0.006, 0.0735, 0.2955))


def test_dem_problem_is_the_peers(tmp_path):
    path, pos, vel, box = settle_csv(tmp_path)
    cfg = bench.dem_config(path, substeps=100)
    # in.settle: Hertz, E 5e6, nu 0.45, e 0.3, friction 0.5, dt 1e-5 s, six plane walls, gravity.
    c = cfg.contact
    assert (c.model, c.youngs_modulus, c.poisson, c.restitution, c.friction, c.wall_friction) == (
        "hertz", 5e6, 0.45, 0.3, 0.5, 0.5)
    assert cfg.time.dt / cfg.coupling.substeps == pytest.approx(1e-5, rel=1e-12)
    assert all(cfg.domain.face(a, s) == "wall" for a in range(3) for s in range(2))
    assert cfg.domain.size == pytest.approx(box) and cfg.gravity == (0.0, 0.0, -9.81)
    assert not cfg.coupling.fluid_forces
    assert cfg.particles.radius == 0.0025 and cfg.particles.rho == 2500.0
    np.testing.assert_allclose(np.asarray(cfg.particles.positions), pos, atol=1e-7)
    np.testing.assert_allclose(np.asarray(cfg.particles.velocities), vel, atol=1e-7)
    # The DEM step resolves a Hertz contact at 1 m/s by the configured factor (20 steps).
    assert contact_time(cfg) / 1e-5 >= cfg.contact.dt_factor


def test_bench_dem_prints_its_figures_as_json(tmp_path, capsys):
    path, pos, _, _ = settle_csv(tmp_path)
    assert cli.main(["bench", "dem", "--data", str(path), "--steps", "50", "--repeats", "1", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    r = json.loads(out[-1])
    assert r["particles"] == len(pos) and r["steps"] == 50
    assert r["particle_steps_per_s"] == pytest.approx(r["particles"] * r["steps"] / r["wall_s"])
    assert r["compile_s"] >= 0 and math.isfinite(r["particle_steps_per_s"])
    assert {"cpu", "cores", "jax", "device"} <= set(r) and "particle-steps/s" in out[0]
    # The whole run: one rate per window of window_steps DEM steps, and the total with the compilation.
    assert r["window_steps"] == 50 and len(r["window_rates"]) == 1
    assert r["total_s"] == pytest.approx(r["compile_s"] + r["wall_s"])


def test_bench_dem_runs_a_generated_column(capsys):
    # --particles N: the column made in memory (the settle_column of the peers' script), no file.
    assert cli.main(["bench", "dem", "--particles", "18", "--steps", "20", "--json"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["particles"] == 20 and r["steps"] == 20 and r["particle_steps_per_s"] > 0


def test_bench_errors_name_the_argument(tmp_path, capsys):
    assert cli.main(["bench", "dem", "--data", str(tmp_path / "none.csv")]) == 2
    assert "--data" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,z\n0,0,0\n")
    assert cli.main(["bench", "dem", "--data", str(bad)]) == 2
    assert "settle_data.py" in capsys.readouterr().err
    assert cli.main(["bench", "goldschmidt", "--positions", str(tmp_path / "none.csv")]) == 2
    assert "none.csv: no such file" in capsys.readouterr().err


def test_goldschmidt_problem_is_the_tutorials(tmp_path):
    # A few centres in the tutorial's file format (domain x, y centred on 0).
    path = tmp_path / "pos.csv"
    path.write_text("# centres (m)\nx,y,z\n-0.006,-0.0735,0.0015\n0.006,0.07,0.2\n")
    cfg = bench.goldschmidt_config(path, t_end=0.0004)
    assert cfg.domain.size == (0.015, 0.15, 0.45) and cfg.domain.cells == (2, 30, 90)
    assert (cfg.domain.z_lo, cfg.domain.z_hi, cfg.domain.inlet_velocity) == ("inlet", "outlet", 1.875)
    assert cfg.fluid.rho == 1.2 and cfg.fluid.mu == pytest.approx(1.2 * 1e-5)
    assert cfg.particles.radius == 0.00125 and cfg.particles.rho == 2526.0
    assert cfg.time.dt == 2e-5 and cfg.coupling.substeps == 12 and cfg.drag.law == "gidaspow"
    assert cfg.contact.restitution == 0.97 and cfg.n_steps == 20
    np.testing.assert_allclose(np.asarray(cfg.particles.positions)[0], (0.0015, 0.0015, 0.0015), atol=1e-12)


def test_bench_fluid_and_grad_report_their_keys(capsys):
    assert cli.main(["bench", "fluid", "--cells", "8", "--steps", "2", "--repeats", "1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["cells"] == 512 and r["cell_steps_per_s"] == pytest.approx(512 * 2 / r["wall_s"])
    r = bench.grad(substeps=50, particles=8, repeats=1)
    assert r["substeps"] == 50 and r["particles"] == 8
    assert r["ratio"] == pytest.approx(r["value_and_grad_s"] / r["value_s"])


def test_gradient_cloud_of_more_spheres_keeps_its_solid_fraction_and_contact_time():
    # bench grad --particles 20000: radii scaled by s = (150 / 20000)^(1/3), the stiffness by s^3, so
    # the solid volume in the region and the contact time (pi sqrt(m* / k) for the linear law) stay
    # the case's; fewer spheres than 150 keep their radii.
    base, big = bench.gradient_cloud(), bench.gradient_cloud(20000)
    s = (150 / 20000) ** (1 / 3)
    np.testing.assert_allclose(big.particles.radius_range, np.asarray(base.particles.radius_range) * s, rtol=1e-12)
    assert contact_time(big) == pytest.approx(contact_time(base), rel=1e-12)
    r_lo, r_hi = base.particles.radius_range
    expected = 150 * 4 / 3 * math.pi * (r_hi**4 - r_lo**4) / (4 * (r_hi - r_lo))  # 150 E[V], r uniform
    radius = np.asarray(cd.init(big)[0].particles.radius)
    assert radius.shape == (20000,)
    assert 4 / 3 * math.pi * np.sum(radius.astype(float) ** 3) == pytest.approx(expected, rel=0.01)  # 20,000 draws
    assert bench.gradient_cloud(8).particles.radius_range == base.particles.radius_range


def test_neighbour_occupancy_counts_entries_and_touching_pairs():
    from types import SimpleNamespace

    from cfddem_jax.lab.bench import neighbour_occupancy

    # Three spheres of radius 1 on a line at 0, 1.9 and 4: the first two overlap, the last two sit
    # 0.1 apart within the list's reach; 3 slots each, N = 3 marks an empty slot.
    idx = np.array([[1, 3, 3], [0, 2, 3], [1, 3, 3]])
    state = SimpleNamespace(neighbors=SimpleNamespace(idx=idx),
                            particles=SimpleNamespace(position=np.array([[0.0, 0, 0], [1.9, 0, 0], [4.0, 0, 0]]),
                                                      radius=np.ones(3)))
    assert neighbour_occupancy(state) == dict(neighbour_slots=3, neighbour_entries=4, contact_pairs=1)


def _compare_script():
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "compare.py")
    spec = importlib.util.spec_from_file_location("compare_script", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_compare_finds_the_peers_beside_it_or_names_the_option(tmp_path, monkeypatch, capsys):
    # The package holds all that `cfddem bench` runs; only benchmarks/compare.py needs the peers'
    # scripts, from its own folder, $CFDDEM_PEERS or --peers.
    compare = _compare_script()
    monkeypatch.delenv("CFDDEM_PEERS", raising=False)
    peers = compare.parse([]).peers
    assert os.path.samefile(peers, os.path.join(os.path.dirname(__file__), "..", "benchmarks", "peers"))
    monkeypatch.setenv("CFDDEM_PEERS", peers)
    assert compare.parse([]).peers == peers
    with pytest.raises(SystemExit):
        compare.parse(["--peers", str(tmp_path)])
    err = capsys.readouterr().err
    assert f"--peers {tmp_path}: not the peers' folder" in err
    assert compare.parse(["--peers", str(tmp_path), "--from-json", "x.json"]).from_json == "x.json"
