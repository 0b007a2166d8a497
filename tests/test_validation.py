"""The validation at reduced size: `cfddem validate --quick`, run once, row by row.

Two kinds of rows: verification (the solver against the model it implements) and validation
(against experiments, correlations and momentum balances). Every row is checked here against a
tolerance stated here, 3 to 10 times the error measured on the quick sweep, never the report's own
(a tolerance loosened in the package must not loosen the test); a row that deviates for a known
reason (a closure's published deviation) has that deviation pinned. The references that can be
computed without the package are recomputed.
"""

import json
import math

import pytest
from test_fluidized_bed import G, ergun_gradient
from test_single_sphere import analytic_terminal_velocity

from cfddem_jax import cli, correlations
from cfddem_jax.lab import fluidized_bed as sweeps, validation


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("validation")
    code = cli.main(["validate", "--quick", "--out", str(out)])
    results = json.loads((out / "results.json").read_text())
    return code, out, {s["key"]: s for s in results["sections"]}


# Each section's rows in the report's order: the start of the quantity and its check, on e = the
# simulated value over the reference, minus 1 ("rel", "dev", "band"), or their difference ("abs",
# "absdev"). "rel"/"abs": |e| <= tol; "dev"/"absdev": e is the known deviation d, |e - d| <= tol;
# "band": lo <= e <= hi; "in": lo <= simulated <= hi; "<=", ">": simulated against the reference;
# "shown": reported, not judged. The figures quoted are the quick sweep's, measured.
ROWS = {
    "single-sphere": [
        # Di Felice's runs against the analytic v_t of their law: 4.9e-5, 3.7e-5, 4.7e-5.
        ("v_t at Re", ("rel", 2e-4)),
        ("v_t at Re", ("rel", 2e-4)),
        ("v_t at Re", ("rel", 2e-4)),
        # Schiller-Naumann against the standard curve, which its fit follows to +3.9e-4 at Re 0.1,
        # -4.7e-3 at Re 11 and +7.7e-3 at Re 1170 (the solver adds 4e-5).
        ("v_t, Schiller-Naumann drag", ("rel", 2e-3)),
        # Dallavalle's C_D above the standard curve slows the sphere: the closure's deviation, pinned
        # to the solver's 2e-4.
        ("v_t, Di Felice drag (default)", ("dev", -0.00953, 2e-4)),
        ("v_t, Schiller-Naumann drag", ("rel", 0.02)),
        ("v_t, Di Felice drag (default)", ("dev", -0.08269, 2e-4)),
        ("v_t, Schiller-Naumann drag", ("rel", 0.03)),
        ("v_t, Di Felice drag (default)", ("dev", -0.14504, 2e-4)),
    ],
    "sphere-column": [
        # The self-induced excess over the isolated sphere's v_t: +1.97% at dx/d = 3, +1.25% at 4; held
        # within a third and three times that.
        ("dx/d = 3: v_t", ("band", 0.0066, 0.059)),
        ("dx/d = 4: v_t", ("band", 0.0042, 0.038)),
        # Momentum balance: +5.0e-5 and -1.5e-4 of the submerged weight; volume balance: 4.7e-9 and
        # 1.9e-9 of V_p v (CG to 1e-10).
        ("dx/d = 3: dp - rho_f g H", ("abs", 6e-4)),
        ("dx/d = 3: largest net volume flux", ("abs", 3e-8)),
        ("dx/d = 4: dp - rho_f g H", ("abs", 6e-4)),
        ("dx/d = 4: largest net volume flux", ("abs", 3e-8)),
    ],
    "packed-bed": [
        # Gidaspow (Ergun below eps 0.8) against Ergun: -1.8e-3 at Re 1, -8.1e-4 at Re 20.
        ("dp, gidaspow", ("rel", 6e-3)),
        ("dp, gidaspow", ("rel", 6e-3)),
        # Di Felice against its own bed balance: -9.6e-4; against Ergun its closure's -20.9%.
        ("dp, di_felice", ("rel", 5e-3)),
        ("dp, di_felice", ("dev", -0.2089, 5e-3)),
    ],
    "packed-bed-inlet": [
        # The lattice bed against Ergun (layer by layer is its mean voidage): +8.0e-4; the random bed
        # +3.1e-3 layer by layer, +6.3e-3 at the mean voidage (its denser end layers).
        ("dp across the bed, eps = 0.350 (bcc)", ("rel", 4e-3)),
        ("dp across the bed, eps = 0.350 (bcc)", ("rel", 4e-3)),
        ("dp across the bed, eps = 0.450 (relaxed)", ("rel", 0.01)),
        ("dp across the bed, eps = 0.450 (relaxed)", ("rel", 0.02)),
    ],
    "hindered-settling": [
        # One sphere alone against its analytic v_t: -3.9e-5.
        ("u_t0", ("rel", 2e-4)),
        # n against the model's force balance: +0.046.
        ("n from", ("abs", 0.15)),
        # Richardson & Zaki (1954): n from 2.39 (Re > 500) to 4.65 (Stokes).
        ("n inside Richardson-Zaki's band", ("in", 2.39, 4.65)),
        # The default closure's n below Garside & Al-Dibouni's: -0.29, pinned to the tolerance of n.
        ("n against Garside & Al-Dibouni", ("absdev", -0.29, 0.15)),
    ],
    "fluidized-bed": [
        # The fixed beds' drop below Ergun at their mean voidage, by their smeared surface: -3.2%, -2.8%.
        ("dp, U = 0.3 U_mf", ("band", -0.06, -0.01)),
        ("dp, U = 0.6 U_mf", ("band", -0.06, -0.01)),
        # The floating beds' voidage against the drag law's uniform bed: +0.0020 and -0.0132.
        ("voidage at U = 1.5 U_mf", ("abs", 0.01)),
        ("voidage at U = 3 U_mf", ("abs", 0.04)),
        # Their drop against their buoyant weight: -0.43%, -0.34%.
        ("dp, U = 1.5 U_mf", ("rel", 0.02)),
        # Their voidage against Richardson & Zaki: +0.007; at 3 U_mf +0.059, Gidaspow's Wen-Yu branch
        # (pinned to the voidage's tolerance).
        ("voidage at U = 1.5 U_mf", ("abs", 0.03)),
        ("dp, U = 3 U_mf", ("rel", 0.02)),
        ("voidage at U = 3 U_mf", ("absdev", 0.059, 0.04)),
        # U_mf against Wen & Yu (1966): +5.6%.
        ("U_mf where the fixed-bed branch meets the plateau", ("rel", 0.2)),
    ],
    "cloud": [
        # The paper's criteria: the coupled spread at most half the uncoupled (0.153 against 0.159);
        # class A faster coupled (0.98 against 0.88 m/s).
        ("class spread", ("<=",)),
        ("class A (r < 10 mm) mean speed", (">",)),
        ("class A mean speed", ("shown",)),
        ("class B mean speed", ("shown",)),
        ("class C mean speed", ("shown",)),
        ("class D mean speed", ("shown",)),
    ],
}


def _meets(row, check):
    sim, ref = row["simulated"], row["reference"]
    kind, *args = check
    if kind == "rel":
        return abs(sim / ref - 1.0) <= args[0]
    if kind == "abs":
        return abs(sim - ref) <= args[0]
    if kind == "dev":
        return abs(sim / ref - 1.0 - args[0]) <= args[1]
    if kind == "absdev":
        return abs(sim - ref - args[0]) <= args[1]
    if kind == "band":
        return args[0] <= sim / ref - 1.0 <= args[1]
    if kind == "in":
        return args[0] <= sim <= args[1]
    if kind == "<=":
        return sim <= ref
    if kind == ">":
        return sim > ref
    assert kind == "shown"
    return math.isfinite(sim) and math.isfinite(ref)


def test_the_report_has_the_sections_checked_here(quick):
    assert list(quick[2]) == list(ROWS)


@pytest.mark.parametrize("key", list(ROWS))
def test_every_row_meets_the_tolerance_stated_here(quick, key):
    rows = quick[2][key]["rows"]
    assert [r["quantity"][:len(q)] for r, (q, _) in zip(rows, ROWS[key])] == [q for q, _ in ROWS[key]]
    assert len(rows) == len(ROWS[key])
    failed = [(r["quantity"], r["simulated"], r["reference"], check) for r, (_, check) in zip(rows, ROWS[key])
              if not _meets(r, check)]
    assert not failed, failed
    # The report judges every validation row, and fails none without its known cause.
    assert all(r["passed"] is not None for r in rows if r["kind"] == "validation")
    assert not [r["quantity"] for r in rows if r["passed"] is False and not r["explanation"]]


def test_every_case_has_a_validation_row(quick):
    # References no line of the solver computes, in every case but two verification cases: the inlet
    # bed (Gidaspow is Ergun there) and the cloud (coupled against uncoupled).
    for key, section in quick[2].items():
        has = any(r["kind"] == "validation" for r in section["rows"])
        assert has == (key not in ("packed-bed-inlet", "cloud")), key


def test_report_has_two_parts_tables_and_figures(quick):
    code, out, sections = quick
    assert code == 0
    text = (out / "report.md").read_text()
    verification, validation_part = text.index("## Verification"), text.index("## Validation")
    assert verification < validation_part < text.index("## The cases")
    for s in sections.values():
        assert f"### {s['title']}" in text
    # One PASS per judged row that passed, plus the summary table's cells that say PASS.
    rows_passed = sum(r["passed"] is True for s in sections.values() for r in s["rows"])
    assert text.count("| PASS |") == rows_passed + text.split("## Verification")[0].count("| PASS |")
    explained = [r for s in sections.values() for r in s["rows"] if r["explanation"]]
    assert text.count("**FAIL** (explained)") == len(explained)
    for r in explained:
        assert r["explanation"] in text
    for name in ("single_sphere", "sphere_column", "packed_bed", "packed_bed_inlet", "hindered_settling",
                 "cloud_speeds", "cloud_distribution"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
        assert f"]({name}.png)" in text


def _terminal_velocity(c_d, d, rho_p, rho_f, mu, g=9.81):
    """v_t where C_D(Re) rho_f v^2 / 2 pi d^2 / 4 = pi d^3 / 6 (rho_p - rho_f) g, by bisection."""
    lo, hi = 0.0, 100.0
    for _ in range(200):
        v = 0.5 * (lo + hi)
        lo, hi = (lo, v) if c_d(rho_f * v * d / mu) * v * v > 4 * g * d * (rho_p - rho_f) / (3 * rho_f) else (v, hi)
    return 0.5 * (lo + hi)


def _dallavalle(re):
    return (0.63 + 4.8 / math.sqrt(re)) ** 2  # Dallavalle (1948)


def _brown_lawler(re):
    return 24 / re * (1 + 0.150 * re**0.681) + 0.407 / (1 + 8710 / re)  # Brown & Lawler (2003)


def _schiller_naumann(re):
    return 24 / re * (1 + 0.15 * re**0.687) if re < 1000 else 0.44  # Schiller & Naumann (1933), Newton's 0.44 above


def test_single_sphere_rows_against_force_balances_solved_here(quick):
    # The quick sweep's targets Re = 0.1, 10, 1000 of Dallavalle's C_D fix v_t, hence mu = rho_f v_t d / Re.
    # The package's references meet the balances solved here to 1.2e-7 (its viscosity for a target
    # Re) and 1.1e-7; the simulated v_t to 4.9e-5 (Di Felice) and 3.7e-5 (Schiller-Naumann).
    rows = quick[2]["single-sphere"]["rows"]
    g, d, rho_p, rho_f = 9.81, 2e-3, 2500.0, 1000.0
    for k, re in enumerate((0.1, 10.0, 1000.0)):
        v = math.sqrt(4 * g * d * (rho_p - rho_f) / (3 * rho_f * _dallavalle(re)))
        mu = rho_f * v * d / re
        verification, schiller_naumann, di_felice = rows[k], rows[3 + 2 * k], rows[4 + 2 * k]
        assert verification["reference"] == pytest.approx(v, rel=1e-6)
        assert verification["simulated"] == pytest.approx(v, rel=2e-4)
        assert di_felice["simulated"] == verification["simulated"]  # the same run
        standard = _terminal_velocity(_brown_lawler, d, rho_p, rho_f, mu)
        assert schiller_naumann["reference"] == pytest.approx(standard, rel=1e-6)
        assert di_felice["reference"] == pytest.approx(standard, rel=1e-6)
        alone = _terminal_velocity(_schiller_naumann, d, rho_p, rho_f, mu)
        assert schiller_naumann["simulated"] == pytest.approx(alone, rel=2e-4)


def test_standard_drag_curve_against_published_values():
    # Brown & Lawler's own table of their fit (2003): 27.6 at Re = 1, 1.073 at 100, 0.463 at 1000; met to
    # the figures' rounding (8e-4 at most).
    for re, table in ((1.0, 27.6), (100.0, 1.073), (1000.0, 0.463)):
        assert correlations.brown_lawler_cd(re) == pytest.approx(table, rel=3e-3)
    # An independent fit of the same standard curve: Clift, Grace & Weber's recommended correlations
    # (1978, table 5.2) give 27.2 (Re = 1: 24 (1 + 0.1315)), 1.09 (Re = 100: 0.24 (1 + 0.1935 * 100^0.6305))
    # and 0.471 (Re = 1000: log10 C_D = 1.6435 - 1.1242 w + 0.1558 w^2, w = 3): the two fits are 1.5-1.6% apart.
    for re, table in ((1.0, 27.2), (100.0, 1.09), (1000.0, 0.471)):
        assert correlations.brown_lawler_cd(re) == pytest.approx(table, rel=0.05)
    # Stokes' limit: v_t = (rho_p - rho_f) g d^2 / (18 mu) for a 0.1 mm glass sphere in glycerol-like fluid
    # (Re = 8e-7: measured 1.1e-5 below it, the curve's 0.15 Re^0.681).
    v = correlations.terminal_velocity(correlations.brown_lawler_cd, 1e-4, 2500.0, 1000.0, 1.0)
    assert v == pytest.approx(1500 * 9.81 * 1e-8 / 18.0, rel=5e-5)


def test_sphere_column_excess_shrinks_with_the_cells(quick):
    # The self-induced excess of the terminal velocity (the rows' bands above) shrinks as dx/d grows.
    rows = quick[2]["sphere-column"]["rows"]
    excess = [r["simulated"] / r["reference"] - 1 for r in rows if r["kind"] == "verification"]
    assert len(excess) == 2 and excess == sorted(excess, reverse=True)


def test_hindered_settling_rows_against_independent_numbers(quick):
    rows = quick[2]["hindered-settling"]["rows"]
    u0 = analytic_terminal_velocity(0.03, 2500.0, 1000.0, 1.0)
    # One sphere alone: its simulated u_t0 is 3.9e-5 off Dallavalle's balance, the reference 4e-14.
    assert rows[0]["quantity"].startswith("u_t0")
    assert rows[0]["simulated"] == pytest.approx(u0, rel=2e-4)
    assert rows[0]["reference"] == pytest.approx(u0, rel=1e-12)
    assert 2 * 1000.0 * 0.03 * u0 / 1.0 == pytest.approx(49.6, rel=5e-3)  # the paper's Re ~ 50 (49.65)
    n = rows[1]["simulated"]
    assert 2.39 <= n <= 4.65  # Richardson & Zaki (1954): from Re > 500 to Stokes


def test_cloud_rows_are_the_papers_criteria(quick):
    rows = quick[2]["cloud"]["rows"]
    spread, small, classes = rows[0], rows[1], rows[2:]
    # The uncoupled spread recomputed from the class speeds (the classes' rows' references).
    uncoupled = [r["reference"] for r in classes]
    assert spread["reference"] == pytest.approx(0.5 * (max(uncoupled) - min(uncoupled)) / (sum(uncoupled) / 4),
                                                rel=1e-12)
    assert spread["simulated"] <= spread["reference"]  # coupled spread <= half the uncoupled
    assert small["simulated"] > small["reference"]  # class A faster coupled
    assert small["simulated"] == classes[0]["simulated"] and small["reference"] == classes[0]["reference"]


FLUIDIZED_RATIOS = (0.3, 0.6, 1.5, 3.0)  # the quick sweep's U / U_mf(Wen & Yu)


def _fluidized_runs(quick):
    runs = quick[2]["fluidized-bed"]["runs"]
    assert [r["velocity_ratio"] for r in runs] == list(FLUIDIZED_RATIOS)
    return {r["velocity_ratio"]: r for r in runs}


def test_fluidized_bed_carries_its_weight(quick):
    # Above U_mf the pressure drop is the bed's buoyant weight over the cross-section: a momentum
    # balance of the whole column, no closure in it (measured 0.43% and 0.34% below it at 1.5 and 3 U_mf).
    # The second half of a run holds 20 frames, a few periods of the bed's voidage waves.
    runs = _fluidized_runs(quick)
    weight = 1000 * math.pi / 6 * (2e-3) ** 3 * 1500 * G / (0.012 * 0.012)
    for ratio in (1.5, 3.0):  # 2.0 runs in test_fluidized_bed (model B, other materials)
        s = runs[ratio]
        assert s["bed_weight_pressure"] == pytest.approx(weight, rel=1e-12)
        assert s["pressure_drop"] == pytest.approx(weight, rel=0.02)
        # Floating: nothing rests on the distributor (measured 3.1e-3 and 3.7e-4 of the weight).
        assert s["inlet_wall_load_fraction"] < 0.01
        assert s["freeboard_clear"]


def test_fixed_bed_follows_ergun(quick):
    # Below U_mf the bed rests on the inlet wall and the fluid flows through it: Gidaspow is Ergun
    # below eps = 0.8. Inside the bed, away from the inlet and the surface, the gradient is Ergun's
    # at the cells' voidage (measured 0.87% and 0.70% below it at 0.3 and 0.6 U_mf); the whole bed's
    # drop, its smeared surface included, is below Ergun at the mean voidage over the bed height
    # (3.2% and 2.8%).
    d, rho, mu = 2e-3, 1000.0, 1e-3
    for ratio in (0.3, 0.6):
        s = _fluidized_runs(quick)[ratio]
        u = s["superficial_velocity"]
        assert s["inlet_wall_load_fraction"] > 0.5  # resting (measured 0.82 and 0.56 of its weight)
        assert 0.38 < s["voidage"] < 0.43  # a poured random packing
        ergun = ergun_gradient(u, s["voidage"], d, rho, mu) * s["bed_height"]
        assert s["ergun_pressure_drop"] == pytest.approx(ergun, rel=1e-12)
        interior = ergun_gradient(u, s["interior_voidage"], d, rho, mu)
        assert s["interior_pressure_gradient"] == pytest.approx(interior, rel=0.03)
        assert -0.06 <= s["pressure_drop"] / ergun - 1 <= -0.01
        assert s["max_overlap"] < 0.015  # soft contacts, yet overlaps of about 1% of d at most (0.8%, 0.6%)


def test_minimum_fluidization_velocity_and_expansion(quick):
    # U_mf where Ergun at the fixed bed's voidage meets the plateau, against Wen & Yu's correlation
    # (measured 5.6% above it).
    runs = _fluidized_runs(quick)
    u_mf = sweeps.measured_minimum_fluidization_velocity(list(runs.values()))
    assert u_mf == pytest.approx(correlations.wen_yu_minimum_fluidization_velocity(2e-3, 2500, 1000, 1e-3), rel=0.2)
    # The bed expands with U (0.405, 0.476, 0.660 at 0.6, 1.5, 3 U_mf); its voidage is the drag law's
    # uniform-bed balance (the model's own prediction: measured +0.002 and -0.013) and lies near
    # Richardson & Zaki (the closure differs from their correlation: +0.007 and +0.059).
    voidage = [runs[r]["voidage"] for r in (0.6, 1.5, 3.0)]
    assert voidage == sorted(voidage) and voidage[-1] > voidage[0] + 0.2
    for ratio, balance in ((1.5, 0.01), (3.0, 0.04)):
        assert runs[ratio]["voidage"] == pytest.approx(runs[ratio]["force_balance_voidage"], abs=balance)
    assert runs[1.5]["voidage"] == pytest.approx(runs[1.5]["richardson_zaki_voidage"], abs=0.03)
    # At 3 U_mf Gidaspow's Wen-Yu branch expands the bed beyond Richardson & Zaki: that deviation, pinned
    # to the voidage's tolerance.
    assert runs[3.0]["voidage"] - runs[3.0]["richardson_zaki_voidage"] == pytest.approx(0.059, abs=0.04)


def test_garside_al_dibouni_at_the_papers_reynolds_number():
    # Garside & Al-Dibouni (1977) at Re = 50: n = 3.25 (measured 3.2509 at Re = 49.6; the published figure's rounding).
    assert correlations.garside_al_dibouni_n(49.6) == pytest.approx(3.25, abs=0.005)


def test_exponent_fit_recovers_a_power_law():
    # Exact data: the fit is exact to round-off.
    eps = [0.6, 0.7, 0.8, 0.9]
    n, r2 = validation.fit_exponent(eps, [e**3.1 for e in eps])
    assert n == pytest.approx(3.1, rel=1e-12) and r2 == pytest.approx(1.0, abs=1e-12)


def test_validate_refuses_to_overwrite_and_unknown_sections(tmp_path, capsys):
    (tmp_path / "report.md").write_text("keep me")
    assert cli.main(["validate", "--quick", "--out", str(tmp_path)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (tmp_path / "report.md").read_text() == "keep me"
    assert cli.main(["validate", "--only", "sphere", "--out", str(tmp_path / "x")]) == 2
    assert "single-sphere" in capsys.readouterr().err


def test_every_summary_key_of_the_sweeps_has_a_unit(quick):
    from cfddem_jax import cases

    keys = {k for section in quick[2].values() for run in section.get("runs") or [] for k in run}
    assert len(keys) > 40
    assert sorted(keys - set(cases.SUMMARY_UNITS)) == []
