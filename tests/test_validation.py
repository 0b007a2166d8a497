"""The validation tolerances at reduced size: `cfddem validate --quick`, run once, row by row.

Every row of the quick report is a check against an outside reference (analytic, Ergun,
Richardson–Zaki, the uncoupled run); here each section must pass, and the references that can
be computed without the package are recomputed.
"""

import json
import math

import pytest

from cfddem_jax import cli, validation
from test_single_sphere import analytic_terminal_velocity


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("validation")
    code = cli.main(["validate", "--quick", "--out", str(out)])
    results = json.loads((out / "results.json").read_text())
    return code, out, {s["key"]: s for s in results["sections"]}


@pytest.mark.parametrize("key", list(validation.SECTIONS))
def test_section_passes_its_tolerances(quick, key):
    _, _, sections = quick
    section = sections[key]
    failed = [r["quantity"] for r in section["rows"] if r["passed"] is False]
    assert not failed, f"{key}: {failed}"
    assert any(r["passed"] for r in section["rows"])  # at least one judged row


def test_report_has_tables_and_figures(quick):
    code, out, sections = quick
    assert code == 0
    text = (out / "report.md").read_text()
    for s in sections.values():
        assert f"## {s['title']}" in text
    # One PASS per judged row, plus one per section in the summary table at the top.
    rows_passed = sum(r["passed"] is True for s in sections.values() for r in s["rows"])
    assert text.count("| PASS |") == rows_passed + len(sections)
    for name in ("single_sphere", "packed_bed", "packed_bed_inlet", "hindered_settling", "cloud_speeds",
                 "cloud_distribution"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
        assert f"]({name}.png)" in text


def test_hindered_settling_rows_against_independent_numbers(quick):
    rows = {r["quantity"].split(" ")[0]: r for r in quick[2]["hindered-settling"]["rows"]}
    u0 = analytic_terminal_velocity(0.03, 2500.0, 1000.0, 1.0)
    assert rows["u_t0"]["simulated"] == pytest.approx(u0, rel=0.03)
    assert math.isclose(2 * 1000.0 * 0.03 * u0 / 1.0, 49.6, rel_tol=0.01)  # the paper's Re ~ 50
    n = rows["n"]["simulated"]
    assert 2.33 <= n <= 4.65


def test_cloud_rows_are_the_issue_criteria(quick):
    rows = quick[2]["cloud"]["rows"]
    spread, small = rows[0], rows[1]
    assert spread["simulated"] <= spread["reference"]  # coupled spread <= half the uncoupled
    assert small["simulated"] > small["reference"]  # class A faster coupled


def test_garside_al_dibouni_at_the_papers_reynolds_number():
    # Garside & Al-Dibouni (1977) at Re = 50: n = 3.25.
    assert validation.garside_al_dibouni_n(49.6) == pytest.approx(3.25, abs=0.01)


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
