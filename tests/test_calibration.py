"""Calibration: data files, and the gradient of the loss through coupled rollouts (float64)."""

import json

import numpy as np
import pytest
from util import value_and_gradient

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
    assert rows[0].settling_velocity_err is None
    out = tmp_path / "out.csv"
    cal.write_csv(out, rows, ["again"])
    assert cal.read_csv(out) == rows
    # The optional uncertainty column survives the round trip.
    path = write(tmp_path, "voidage,settling_velocity,settling_velocity_err\n0.7,0.03,0.001\n", "err.csv")
    rows = cal.read_csv(path, ROW)
    assert rows[0].settling_velocity_err == 0.001
    cal.write_csv(out, rows)
    assert cal.read_csv(out) == rows


@pytest.mark.parametrize("text,line,column,why", [
    ("voidage,radius\n0.7,0.001\n", 1, "settling_velocity", "required column missing"),
    ("voidage,settling_velocity\n-0.2,0.03\n", 2, "voidage", r"must be in \[0\.4, 1\)"),
    ("voidage,settling_velocity\n0.8,0.03\n1.0,0.03\n", 3, "voidage", r"must be in \[0\.4, 1\)"),
    ("voidage,settling_velocity\n0.8,fast\n", 2, "settling_velocity", "'fast' is not a number"),
    ("voidage,settling_velocity\n0.8,-0.1\n", 2, "settling_velocity", "must be positive"),
    ("voidage,settling_velocity,settling_velocity_err\n0.8,0.03,0\n", 2, "settling_velocity_err",
     "must be a positive uncertainty"),
    ("voidage,settling_velocity,settling_velocity_err\n0.8,0.03,-1e-3\n", 2, "settling_velocity_err",
     "must be a positive uncertainty"),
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


FD_BOX = cal.SettlingBox(steps=20, substeps=10, save_every=4, replicas=1)  # 200 DEM substeps


def test_series_error_accounts_for_autocorrelation():
    # AR(1) series x_t = phi x_t-1 + noise: the variance of the mean of n samples is
    # var(x) (1 + phi) / (1 - phi) / n for large n (here 19 times the naive var(x) / n).
    rng = np.random.default_rng(1)
    phi, n, runs = 0.9, 2000, 200
    means, errors = [], []
    for _ in range(runs):
        x = np.zeros(n)
        noise = rng.normal(size=n)
        for t in range(1, n):
            x[t] = phi * x[t - 1] + noise[t]
        means.append(x.mean())
        errors.append(cal.series_error(x))
    assert np.median(errors) == pytest.approx(np.std(means), rel=0.2)
    assert np.median(errors) == pytest.approx(np.sqrt(1 / (1 - phi**2) * (1 + phi) / (1 - phi) / n), rel=0.15)
    # White noise: the naive error. A constant: zero.
    w = rng.normal(size=4000)
    assert cal.series_error(w) == pytest.approx(1 / np.sqrt(4000), rel=0.15)
    assert cal.series_error(np.full(10, 3.0)) == 0.0
    # row_statistics: the replicas' scatter where it exceeds the series' own error.
    series = np.array([[[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]])
    mean, se = cal.row_statistics(series)
    assert mean[0] == 1.5 and se[0] == pytest.approx(np.std([1.0, 2.0], ddof=1) / np.sqrt(2))


def test_uncertainty_names_a_constant_the_data_cannot_determine():
    from cfddem_jax.fitting import uncertainty

    # Two rows that only see a + b: the weak direction (1, -1) / sqrt 2 names both.
    jac = np.array([[1.0, 1.0], [2.0, 2.0]])
    std, singular, undetermined, _ = uncertainty(jac, np.array([0.1, -0.1]), ["a", "b"], {"a": 3.7, "b": 0.65}, 0,
                                                 scale=[1.0, 1.0])
    assert undetermined == ["a", "b"] and std["a"] == np.inf and singular[1] < 1e-12 * singular[0]
    # A well-posed pair: std = sqrt(diag((J^T J)^-1)), scaled by chi^2 / dof where that exceeds 1.
    jac = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    r = np.array([0.1, -0.1, 0.05])
    std, _, undetermined, cov = uncertainty(jac, r, ["a", "b"], {"a": 3.0, "b": 0.5}, 1)
    expected = np.linalg.inv(jac.T @ jac) * max(1.0, float(r @ r) / 1)
    assert undetermined == [] and np.allclose(cov, expected, rtol=1e-12)
    assert std["a"] == pytest.approx(np.sqrt(expected[0, 0]), rel=1e-12)
    assert std["b"] == pytest.approx(np.sqrt(expected[1, 1]), rel=1e-12)
    # The same b, held on its bound at 0, is not called undetermined for a std beyond its value.
    std, _, undetermined, _ = uncertainty(jac, r, ["a", "b"], {"a": 3.0, "b": 0.0}, 1, held={"b"})
    assert undetermined == [] and std["b"] == pytest.approx(np.sqrt(expected[1, 1]), rel=1e-12)


def test_a_row_in_its_own_units_settles_as_in_si():
    # The batched rows run in box units (side, fluid step, rho_f L^3); the same row simulated in SI
    # gives the same settling speed (the scaling is exact; the CG tolerance is relative).
    import math

    import cfddem_jax as cd
    from cfddem_jax.simulation import layout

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
    # and d loss / d K matches central differences within 1e-4 relative for K = a..e.
    row = cal.DataRow(voidage=0.8, settling_velocity=0.03, **ROW)
    prob = cal.problem([row], fit=cal.CONSTANTS, box=FD_BOX)
    assert prob.configs[0].n_steps * prob.configs[0].coupling.substeps >= 200
    f, g = value_and_gradient(cal.loss_function(prob), has_aux=True)  # f: (loss, (speeds, diagnostics))
    x = cal.initial_constants(prob)
    loss, (speeds, _) = f(x)
    grad = np.asarray(g(x))
    assert np.isfinite(float(loss)) and np.all(np.isfinite(grad))
    assert 0.0 < float(speeds[0]) < 0.2
    speed_differences = []
    for k, name in enumerate(cal.CONSTANTS):
        h = 1e-5 * float(x[k])
        e = np.zeros(len(x))
        e[k] = h
        (up, (up_speeds, _)), (down, (down_speeds, _)) = f(x + e), f(x - e)
        fd = (float(up) - float(down)) / (2 * h)
        assert grad[k] == pytest.approx(fd, rel=1e-4, abs=1e-9 * abs(float(loss)) / float(x[k])), name
        speed_differences.append((float(up_speeds[0]) - float(down_speeds[0])) / (2 * h))
    # The fit's Jacobian (one reverse pass over per-member constants) is the same derivative:
    # d speed / d K against central differences of the simulated speed (the loss's speed is
    # the mean of the Jacobian's series, checked here).
    series, jac, _ = cal.jacobian_function(prob)(x[None])
    assert np.all(np.isfinite(np.asarray(jac)))
    assert float(np.asarray(series).mean()) == pytest.approx(float(speeds[0]), rel=1e-12)
    for k, name in enumerate(cal.CONSTANTS):
        assert float(jac[0, 0, k]) == pytest.approx(speed_differences[k], rel=1e-4,
                                                    abs=1e-9 * float(speeds[0]) / float(x[k])), name
    # The adam path (--optimizer adam) on the same problem: it lowers the loss and keeps the best.
    result = cal.fit(prob, iterations=4, method="adam", lr=0.02)
    assert result.method == "adam" and len(result.history) == 4
    assert result.loss <= min(result.history) < result.history[0]


def test_fit_recovers_constants_from_data_no_box_made(tmp_path, capsys):
    # The recovery check without the inverse crime, through the commands a user runs: the data
    # are the Di Felice law's uniform-suspension force balance at a = 3.3, b = 0.5 (synth
    # --reference balance: no box computes them) at two Reynolds numbers (Re_t 6 and 36 with the
    # default constants), four voidages each; the boxes fit a and b back from 3.7, 0.65.
    parts = []
    for k, (rho_f, mu) in enumerate(((1153.0, 10.96e-3), (2745.0, 1.839e-3))):
        part = tmp_path / f"part{k}.csv"
        assert calibrate_cli.main(["synth", "--reference", "balance", "--set", "drag.a=3.3", "--set", "drag.b=0.5",
                                   "--voidage", "0.6,0.7,0.8,0.9", "--radius", "5.145e-4", "--rho-p", "2976",
                                   "--rho-f", str(rho_f), "--mu", str(mu), "--out", str(part)]) == 0
        parts += cal.read_csv(part)
    data, out, png = tmp_path / "synth.csv", tmp_path / "fit.json", tmp_path / "fit.png"
    cal.write_csv(data, parts)
    # One start (the notebook's fits run the default three): the recovery is the point here.
    assert calibrate_cli.main(["fit", "--data", str(data), "--fit", "a,b", "--init", "a=3.7,b=0.65", "--starts", "1",
                               "--out", str(out), "--plot", str(png), "--quiet"]) == 0
    result = json.loads(out.read_text())
    for name, true in (("a", 3.3), ("b", 0.5)):
        fitted, std = result["params"][name], result["params_std"][name]
        assert fitted == pytest.approx(true, rel=0.03) and abs(fitted - true) <= std, (name, fitted, std)
    assert {k: result["params"][k] for k in "cde"} == dict(c=1.5, d=0.63, e=4.8)
    assert result["converged"] and result["fitted"] == ["a", "b"] and result["undetermined"] == []
    assert len(result["row_residuals"]) == 8 and max(abs(x) for x in result["row_residuals"]) < 0.01
    assert result["loss"] == pytest.approx(min(result["history"]), rel=1e-9)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # An existing result is not replaced without --force.
    before = out.read_bytes()
    capsys.readouterr()
    assert calibrate_cli.main(["fit", "--data", str(data), "--out", str(out), "--quiet"]) == 2
    assert "already exists; pass --force" in capsys.readouterr().err and out.read_bytes() == before


def test_calibration_box_settles_at_the_force_balance():
    # The uniform box (one packing repeated in every cell) against the force balance, a number
    # no box computes: within 0.5% at Re_t 0.1 and 400, eps 0.6 and 0.95 (the convergence study
    # in docs/calibration.md measured <= 0.1% at 8 relaxation times). A random, untiled box of the
    # same size settles over 2% too fast at eps 0.6: its cells' voidage fluctuations grow.
    from cfddem_jax import exchange
    from cfddem_jax.drag import DiFelice

    law = DiFelice(3.7, 0.65, 1.5, 0.63, 4.8)
    slow = dict(radius=5e-4, rho_p=2500.0, rho_f=1000.0, mu=0.0903)  # Re_t = 0.1
    fast = dict(radius=5.145e-4, rho_p=10600.0, rho_f=1000.0, mu=1e-3)  # Re_t = 430, lead shot in water
    rows = [cal.DataRow(voidage=e, settling_velocity=1.0, **p) for p in (slow, fast) for e in (0.6, 0.95)]
    balance = np.array([exchange.settling_velocity(law, r.radius, r.rho_p, r.rho_f, r.mu, cal.GRAVITY, r.voidage)
                        for r in rows])
    measured = cal.synthesize(rows, {k: getattr(cal.DragConfig(), k) for k in cal.CONSTANTS})
    speeds = np.array([r.settling_velocity for r in measured])
    assert np.all(np.abs(speeds / balance - 1) < 0.005), speeds / balance - 1
    random_box = cal.SettlingBox(tiled=False, replicas=4)
    (first,) = cal.synthesize(rows[:1], {k: getattr(cal.DragConfig(), k) for k in cal.CONSTANTS}, random_box)
    assert first.settling_velocity / balance[0] - 1 > 0.02
