"""Calibration: data files, and the gradient of the loss through coupled rollouts (float64)."""

import json

import numpy as np
import pytest

from calibrate import cli as calibrate_cli
from cfddem_jax import calibration as cal

ROW = dict(radius=1e-3, rho_p=2500.0, rho_f=1000.0, mu=0.02)


def write(tmp_path, text, name="data.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_round_trip_with_comments_and_defaults(tmp_path):
    path = write(tmp_path, "# source: test\nvoidage,settling_velocity,weight\n0.7,0.03,2\n# mid comment\n0.9,0.06,1\n")
    rows = cal.read_csv(path, ROW)
    assert [r.voidage for r in rows] == [0.7, 0.9] and rows[0].weight == 2.0 and rows[1].mu == 0.02
    out = tmp_path / "out.csv"
    cal.write_csv(out, rows, ["again"])
    assert cal.read_csv(out) == rows


@pytest.mark.parametrize("text,line,column,why", [
    ("voidage,radius\n0.7,0.001\n", 1, "settling_velocity", "required column missing"),
    ("voidage,settling_velocity\n-0.2,0.03\n", 2, "voidage", r"must be in \[0\.4, 1\)"),
    ("voidage,settling_velocity\n0.8,0.03\n1.0,0.03\n", 3, "voidage", r"must be in \[0\.4, 1\)"),
    ("voidage,settling_velocity\n0.8,fast\n", 2, "settling_velocity", "'fast' is not a number"),
    ("voidage,settling_velocity\n0.8,-0.1\n", 2, "settling_velocity", "must be positive"),
])
def test_bad_csv_names_line_and_column(tmp_path, capsys, text, line, column, why):
    path = write(tmp_path, "# comment line counts\n" + text)
    with pytest.raises(cal.DataError, match=rf"line {line + 1}, column '{column}': .*{why}"):
        cal.read_csv(path, ROW)
    # The command reports the same in one line and exits with 2, writing nothing.
    out = tmp_path / "fit.json"
    code = calibrate_cli.main(["fit", "--data", str(path), "--radius", "1e-3", "--rho-p", "2500", "--rho-f", "1000",
                               "--mu", "0.02", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and f"line {line + 1}, column '{column}'" in err and not out.exists()


def test_missing_properties_are_named(tmp_path):
    path = write(tmp_path, "voidage,settling_velocity\n0.8,0.03\n")
    with pytest.raises(cal.DataError, match=r"column 'radius': missing: give a column 'radius' or --radius"):
        cal.read_csv(path, {})


FD_BOX = cal.SettlingBox(steps=20, substeps=10, save_every=4)  # 200 DEM substeps


def test_a_row_in_its_own_units_settles_as_in_si():
    # The batched rows run in box units (side, fluid step, rho_f L^3); the same row simulated in SI
    # gives the same settling speed (the scaling is exact; the CG tolerance is relative).
    import math

    import cfddem_jax as cd
    from cfddem_jax.setup import layout

    row = cal.DataRow(voidage=0.7, settling_velocity=0.03, **ROW)
    cfg = cal.row_config(row, box=FD_BOX)
    state, params = cd.init(cfg)
    _, frames = cd.rollout(cd.make_step(cfg), state, params, n_steps=cfg.n_steps, save_every=cfg.save_every)
    si = float(cal.settling_speed(layout(cfg), state.particles.radius, frames, frames.time.shape[0] // 2,
                                  math.prod(cfg.domain.size)))
    prob = cal.problem([row], fit=(), box=FD_BOX)
    scaled, _ = cal.simulate(prob, cal._to_law(prob.fixed, prob.dtype))
    assert 0.0 < si < 0.2 and float(scaled[0]) == pytest.approx(si, rel=1e-8)


def test_loss_gradient_matches_finite_differences_for_all_five_constants():
    # One row starting from rest (zero slip everywhere at t = 0): loss and gradient are finite,
    # and d loss / d log(K) matches central differences within 1e-4 relative for K = a..e.
    row = cal.DataRow(voidage=0.8, settling_velocity=0.03, **ROW)
    prob = cal.problem([row], fit=cal.CONSTANTS, box=FD_BOX)
    assert prob.configs[0].n_steps * prob.configs[0].coupling.substeps >= 200
    import jax

    f = jax.jit(cal.loss_function(prob))
    g = jax.jit(jax.grad(lambda t: cal.loss_function(prob)(t)[0]))
    theta = cal.theta_of(prob)
    loss, (speeds, _) = f(theta)
    grad = np.asarray(g(theta))
    assert np.isfinite(float(loss)) and np.all(np.isfinite(grad))
    assert 0.0 < float(speeds[0]) < 0.2
    h = 1e-5
    for k, name in enumerate(cal.CONSTANTS):
        e = np.zeros(len(theta))
        e[k] = h
        fd = (float(f(theta + e)[0]) - float(f(theta - e)[0])) / (2 * h)
        assert grad[k] == pytest.approx(fd, rel=1e-4, abs=1e-9 * abs(float(loss))), name
    # The adam path (--optimizer adam) on the same problem: it lowers the loss and keeps the best.
    result = cal.fit(prob, iterations=4, method="adam", lr=0.02)
    assert result.method == "adam" and result.evaluations == 4 and len(result.history) == 4
    assert result.loss == min(result.history) < result.history[0] == pytest.approx(float(loss), rel=1e-12)


def test_synth_then_fit_recovers_the_constants(tmp_path, capsys):
    # The recovery check, through the two commands a user runs: data made by the simulator with
    # a = 3.3, b = 0.5 (c, d, e default) at four voidages, then a and b fitted from 3.7 and 0.65.
    data, out, png = tmp_path / "synth.csv", tmp_path / "fit.json", tmp_path / "fit.png"
    assert calibrate_cli.main(["synth", "--set", "drag.a=3.3", "--set", "drag.b=0.5", "--voidage", "0.6,0.7,0.8,0.9",
                               "--out", str(data)]) == 0
    rows = cal.read_csv(data)
    # The boxes settle at the uniform-suspension force balance of the same drag law (2-5% faster
    # measured: each sphere's own deposited drag reduces its slip in cells of 2.5 d).
    from cfddem_jax.config import DragConfig
    from cfddem_jax.setup import settling_velocity

    for r in rows:
        balance = settling_velocity(cal.row_config(r, DragConfig(a=3.3, b=0.5)), r.voidage)
        assert r.settling_velocity == pytest.approx(balance, rel=0.08), r.voidage
    assert calibrate_cli.main(["fit", "--data", str(data), "--fit", "a,b", "--init", "a=3.7,b=0.65",
                               "--iterations", "200", "--out", str(out), "--plot", str(png), "--quiet"]) == 0
    result = json.loads(out.read_text())
    assert result["params"]["a"] == pytest.approx(3.3, rel=0.03)
    assert result["params"]["b"] == pytest.approx(0.5, rel=0.03)
    assert {k: result["params"][k] for k in "cde"} == dict(c=1.5, d=0.63, e=4.8)
    assert result["iterations"] <= 200 and result["converged"] and result["fitted"] == ["a", "b"]
    assert len(result["history"]) == result["iterations"] and result["loss"] == min(result["history"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # An existing result is not replaced without --force.
    before = out.read_bytes()
    capsys.readouterr()
    assert calibrate_cli.main(["fit", "--data", str(data), "--out", str(out), "--quiet"]) == 2
    assert "already exists; pass --force" in capsys.readouterr().err and out.read_bytes() == before
