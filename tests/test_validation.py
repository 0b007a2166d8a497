"""The validation tolerances at reduced size: `cfddem validate --quick`, run once, row by row.

Two kinds of rows: verification (the solver against the model it implements) and validation
(against experiments, correlations and momentum balances). Here every verification row must
pass, every validation row must be judged and pass unless it carries the explanation of a known
closure deviation, and the references that can be computed without the package are recomputed.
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


@pytest.mark.parametrize("key", list(validation.SECTIONS))
def test_section_passes_its_tolerances(quick, key):
    _, _, sections = quick
    rows = sections[key]["rows"]
    unexplained = [r["quantity"] for r in rows if r["passed"] is False and not r["explanation"]]
    assert not unexplained, f"{key}: {unexplained}"
    verification_failed = [r["quantity"] for r in rows if r["kind"] == "verification" and r["passed"] is False]
    assert not verification_failed, f"{key}: {verification_failed}"
    assert any(r["passed"] for r in rows)  # at least one judged row
    assert all(r["passed"] is not None for r in rows if r["kind"] == "validation")  # validation is judged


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


def test_standard_drag_curve_against_published_values():
    # Brown & Lawler's fit (2003) against an independent one of the same standard curve: Clift, Grace &
    # Weber's recommended correlations (1978, table 5.2) give 27.2 (Re = 1: 24 (1 + 0.1315)),
    # 1.09 (Re = 100: 0.24 (1 + 0.1935 * 100^0.6305)) and 0.471 (Re = 1000: log10 C_D = 1.6435 - 1.1242 w
    # + 0.1558 w^2, w = 3). Brown & Lawler give 27.6, 1.073 and 0.463: within 2%.
    for re, table in ((1.0, 27.2), (100.0, 1.09), (1000.0, 0.471)):
        assert correlations.brown_lawler_cd(re) == pytest.approx(table, rel=0.02)
    # Stokes' limit: v_t = (rho_p - rho_f) g d^2 / (18 mu) for a 0.1 mm glass sphere in glycerol-like fluid.
    v = correlations.terminal_velocity(correlations.brown_lawler_cd, 1e-4, 2500.0, 1000.0, 1.0)
    assert v == pytest.approx(1500 * 9.81 * 1e-8 / 18.0, rel=1e-4)


def test_sphere_column_balances_hold(quick):
    rows = quick[2]["sphere-column"]["rows"]
    balances = [r for r in rows if r["kind"] == "validation"]
    assert len(balances) >= 4 and all(r["passed"] for r in balances)
    # The self-induced excess of the terminal velocity is small but present, and shrinks with dx/d.
    excess = [r["simulated"] / r["reference"] - 1 for r in rows if r["kind"] == "verification"]
    assert all(0.0 < e < 0.05 for e in excess) and excess == sorted(excess, reverse=True)


def test_hindered_settling_rows_against_independent_numbers(quick):
    rows = {r["quantity"].split(" ")[0]: r for r in quick[2]["hindered-settling"]["rows"]}
    u0 = analytic_terminal_velocity(0.03, 2500.0, 1000.0, 1.0)
    assert rows["u_t0"]["simulated"] == pytest.approx(u0, rel=0.03)
    assert math.isclose(2 * 1000.0 * 0.03 * u0 / 1.0, 49.6, rel_tol=0.01)  # the paper's Re ~ 50
    n = rows["n"]["simulated"]
    assert 2.33 <= n <= 4.65


def test_cloud_rows_are_the_papers_criteria(quick):
    rows = quick[2]["cloud"]["rows"]
    spread, small = rows[0], rows[1]
    assert spread["simulated"] <= spread["reference"]  # coupled spread <= half the uncoupled
    assert small["simulated"] > small["reference"]  # class A faster coupled


def _fluidized_runs(quick):
    runs = quick[2]["fluidized-bed"]["runs"]
    assert [r["velocity_ratio"] for r in runs] == list(validation.FLUIDIZED_RATIOS_QUICK)
    return {r["velocity_ratio"]: r for r in runs}


def test_fluidized_bed_carries_its_weight(quick):
    # Above U_mf the pressure drop is the bed's buoyant weight over the cross-section: a momentum
    # balance of the whole column, no closure in it (measured 0.995-0.997 of it at 1.5-3 U_mf). The
    # second half of a run holds 20 frames, a few periods of the bed's voidage waves.
    runs = _fluidized_runs(quick)
    for ratio in (1.5, 3.0):  # 2.0 runs in test_fluidized_bed (model B, other materials)
        s = runs[ratio]
        assert s["pressure_drop"] == pytest.approx(s["bed_weight_pressure"], rel=0.02)
        assert s["inlet_wall_load_fraction"] < 0.01  # floating: nothing rests on the distributor
        assert s["freeboard_clear"]
    weight = 1000 * math.pi / 6 * (2e-3) ** 3 * 1500 * G / (0.012 * 0.012)
    assert runs[0.3]["bed_weight_pressure"] == pytest.approx(weight, rel=1e-6)


def test_fixed_bed_follows_ergun(quick):
    # Below U_mf the bed rests on the inlet wall and the fluid flows through it: Gidaspow is Ergun
    # below eps = 0.8. Inside the bed, away from the inlet and the surface, the gradient is Ergun's
    # at the cells' voidage (measured 0.6% below it at 0.3 and 0.6 U_mf); the whole bed's drop, its
    # smeared surface included, Ergun at the mean voidage over the bed height (3% below it).
    d, rho, mu = 2e-3, 1000.0, 1e-3
    for ratio in (0.3, 0.6):
        s = _fluidized_runs(quick)[ratio]
        u = s["superficial_velocity"]
        assert s["inlet_wall_load_fraction"] > 0.5
        assert 0.38 < s["voidage"] < 0.43  # a poured random packing
        assert s["ergun_pressure_drop"] == pytest.approx(
            ergun_gradient(u, s["voidage"], d, rho, mu) * s["bed_height"], rel=1e-9)
        interior = ergun_gradient(u, s["interior_voidage"], d, rho, mu)
        assert s["interior_pressure_gradient"] == pytest.approx(interior, rel=0.02)
        assert s["pressure_drop"] == pytest.approx(s["ergun_pressure_drop"], rel=0.05)
        assert s["max_overlap"] < 0.015  # soft contacts, yet overlaps of about 1% of d at most


def test_minimum_fluidization_velocity_and_expansion(quick):
    # U_mf where Ergun at the fixed bed's voidage meets the plateau, against Wen & Yu's correlation.
    runs = _fluidized_runs(quick)
    u_mf = sweeps.measured_minimum_fluidization_velocity(list(runs.values()))
    assert u_mf == pytest.approx(correlations.wen_yu_minimum_fluidization_velocity(2e-3, 2500, 1000, 1e-3), rel=0.2)
    # The bed expands with U; its voidage is the drag law's uniform-bed balance (the model's own
    # prediction, measured within 0.014 from 1.5 to 3 U_mf) and lies near Richardson & Zaki (the
    # closure differs from their correlation: up to 0.06 above it here).
    voidage = [runs[r]["voidage"] for r in (0.6, 1.5, 3.0)]
    assert voidage == sorted(voidage) and voidage[-1] > voidage[0] + 0.2
    for ratio in (1.5, 3.0):
        s = runs[ratio]
        assert s["voidage"] == pytest.approx(s["force_balance_voidage"], abs=0.02)
        assert abs(s["voidage"] - s["richardson_zaki_voidage"]) < 0.1


def test_garside_al_dibouni_at_the_papers_reynolds_number():
    # Garside & Al-Dibouni (1977) at Re = 50: n = 3.25.
    assert correlations.garside_al_dibouni_n(49.6) == pytest.approx(3.25, abs=0.01)


def test_exponent_fit_recovers_a_power_law():
    eps = [0.6, 0.7, 0.8, 0.9]
    n, r2 = validation.fit_exponent(eps, [e**3.1 for e in eps])
    assert n == pytest.approx(3.1, rel=1e-12) and r2 == pytest.approx(1.0)


def test_validate_refuses_to_overwrite_and_unknown_sections(tmp_path, capsys):
    (tmp_path / "report.md").write_text("keep me")
    assert cli.main(["validate", "--quick", "--out", str(tmp_path)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (tmp_path / "report.md").read_text() == "keep me"
    assert cli.main(["validate", "--only", "sphere", "--out", str(tmp_path / "x")]) == 2
    assert "single-sphere" in capsys.readouterr().err
