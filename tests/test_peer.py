"""The peer comparison: benchmarks/goldschmidt_report.py's numbers (rows, weight shares, the
quantities its verdicts rest on) against hand-computed ones, the package's reader of the finished
section and its one-line errors, and the committed JSON's section against its own runs."""

import json
import os
import shutil
import sys

import pytest

from cfddem_jax import cli
from cfddem_jax.lab import peer, report
from cfddem_jax.lab.validation import PEER

BENCHMARKS = os.path.join(os.path.dirname(__file__), "..", "benchmarks")
sys.path.insert(0, BENCHMARKS)
import goldschmidt_report as comparison  # noqa: E402

SHIPPED = os.path.join(BENCHMARKS, "goldschmidt_peer.json")
G = 9.81


def _run(decel_share, dp, t_end=0.1, every=0.002):
    """A run whose mean velocity falls with a constant share ``decel_share`` of the weight carried
    and a constant interval pressure drop ``dp`` (Pa): v_z(t) = -(1 - share) g t."""
    n = int(round(t_end / every))
    series = [dict(t=every * k, vz=-(1.0 - decel_share) * G * every * k, dp_mean=dp) for k in range(1, n + 1)]
    frames = [dict(t=0.0, dp=None, h90=0.27, h99=0.30, z_mean=0.15),
              dict(t=t_end, dp=dp, h90=0.25, h99=0.28, z_mean=0.13)]
    return dict(code="test", wall_s=1.0, fluid_steps=n, particles=100, series=series, frames=frames)


def _v(share, t=0.1):
    """The hand-computed mean velocity of ``_run(share, ...)`` at ``t``."""
    return -(1.0 - share) * G * t


def _result(ours_share=0.6, peer_share=0.5):
    return dict(problem="test column", time=0.1, bed_weight_per_area_pa=1005.0, air_column_pa=5.0,
                runs={"DPMFoam": _run(peer_share, 405.0), "ours-configured": _run(ours_share, 505.0)})


def _rows(result):
    return {r["quantity"]: r for r in comparison.rows(result)}


# ---------------------------------------------------------------------------
# the comparison's numbers


def test_weight_shares_from_momentum_and_pressure_drop():
    # A mean velocity falling at 0.4 g carries 0.6 of the weight; a drop of 505 Pa less the 5 Pa air
    # column over a bed of 1000 Pa is 0.5 through the fluid, so the contacts carry 0.1.
    shares = comparison.weight_shares(_run(0.6, 505.0), 1000.0, 5.0)
    assert len(shares) == 50
    for row in shares:
        assert row["carried"] == pytest.approx(0.6, rel=1e-9)
        assert row["fluid"] == pytest.approx(0.5, rel=1e-12)
        assert row["contacts"] == pytest.approx(0.1, abs=1e-9)
    # The section's shares take the bed's buoyant weight without the air column:
    # (505 - 5) / (1005 - 5) = 0.5 through our fluid, (405 - 5) / 1000 = 0.4 through DPMFoam's.
    shares = comparison.all_shares(_result())
    assert shares["ours-configured"][3]["fluid"] == pytest.approx(0.5)
    assert shares["DPMFoam"][3]["fluid"] == pytest.approx(0.4)


def test_weight_shares_are_per_interval_not_since_the_start():
    # Free fall for 10 ms, then the bed carried whole (v constant): every interval after the first
    # 10 ms carries exactly 1, which an average since t = 0 would not give.
    series = [dict(t=0.002 * k, vz=-G * 0.002 * min(k, 5), dp_mean=0.0) for k in range(1, 11)]
    shares = comparison.weight_shares(dict(series=series), 1000.0, 0.0)
    assert [round(r["carried"], 12) for r in shares] == [0.0] * 5 + [1.0] * 5
    assert comparison.mean_over(shares, 0.0, 0.01, "carried") == pytest.approx(0.0, abs=1e-12)
    assert comparison.mean_over(shares, 0.01, 0.02, "carried") == pytest.approx(1.0)
    assert comparison.mean_over(shares, 0.02, 0.03, "carried") is None


def test_rows_are_ours_and_dpmfoam_with_the_relative_difference():
    rows = comparison.rows(_result())
    # v_z at the five sampled times, the pressure drop at three, the bed's two heights at the end.
    assert len(rows) == 10
    assert all(r["kind"] == PEER and r["tolerance"] == "reported" and r["reference_name"] == "DPMFoam"
               for r in rows)
    for r, t in zip(rows[:5], comparison.ROW_TIMES):
        assert (r["simulated"], r["reference"]) == (pytest.approx(_v(0.6, t)), pytest.approx(_v(0.5, t)))
        assert r["error"] == pytest.approx(0.2)  # 0.4 g against 0.5 g
    for r in rows[5:8]:
        assert (r["simulated"], r["reference"], r["error"]) == (505.0, 405.0, pytest.approx(100.0 / 405.0))
    assert [(r["simulated"], r["reference"], r["error"]) for r in rows[8:]] == [(0.25, 0.25, 0.0), (0.13, 0.13, 0.0)]
    # A reference of zero has no relative difference.
    result = _result()
    result["runs"]["DPMFoam"]["series"][-1]["dp_mean"] = 0.0
    assert comparison.rows(result)[7]["error"] is None


def test_rows_of_the_perturbed_lattices_and_the_paired_variants():
    result = _result(ours_share=0.6, peer_share=0.4)
    runs = result["runs"]
    runs["ours-perturbed-1"] = _run(0.65, 505.0)
    runs["ours-perturbed-2"] = _run(0.55, 505.0)
    runs["ours-perturbed-1+liggghts"] = _run(0.5, 505.0)  # not a lattice of its own: left out of the means
    runs["DPMFoam-perturbed-1"] = _run(0.45, 405.0)
    runs["DPMFoam-perturbed-1+cells-5x25x75"] = _run(0.4, 405.0)
    runs["ours-perturbed-1+cells-5x25x75"] = _run(0.46, 505.0)
    runs["DPMFoam-perturbed-1+no-drag"] = _run(0.2, 405.0)
    runs["ours-perturbed-1+no-drag"] = _run(0.3, 505.0)
    rows = comparison.rows(result)
    assert len(rows) == 10 + 4
    # Our two perturbed lattices' mean (0.4 g) against DPMFoam on the exact lattice (0.6 g), then
    # against DPMFoam's perturbed lattice (0.55 g).
    mean, both, even, dems = rows[8:12]
    assert (mean["simulated"], mean["reference"], mean["error"]) == (
        pytest.approx(_v(0.6)), pytest.approx(_v(0.4)), pytest.approx(1 / 3))
    assert (both["simulated"], both["reference"], both["error"]) == (
        pytest.approx(_v(0.6)), pytest.approx(_v(0.45)), pytest.approx(1 - 0.4 / 0.55))
    # Ours 0.54 g against DPMFoam's 0.6 g on the even grid; the DEMs alone 0.7 g against 0.8 g.
    assert (even["simulated"], even["reference"], even["error"]) == (
        pytest.approx(_v(0.46)), pytest.approx(_v(0.4)), pytest.approx(0.1))
    assert (dems["simulated"], dems["reference"], dems["error"]) == (
        pytest.approx(_v(0.3)), pytest.approx(_v(0.2)), pytest.approx(0.125))
    # Each pair's row names the runs' shared setting; no two rows share a quantity.
    assert len({r["quantity"] for r in rows}) == len(rows)
    assert comparison.perturbed_ends(runs, 0.1) == [pytest.approx(_v(0.65)), pytest.approx(_v(0.55))]
    assert comparison.perturbed_spread(runs, 0.1) == (pytest.approx(_v(0.55)), pytest.approx(_v(0.65)), 2)
    assert comparison.peer_perturbed_ends(runs, 0.1) == [pytest.approx(_v(0.45))]
    assert comparison.perturbed_spread(_result()["runs"], 0.1) is None


def test_dems_alone_measure_their_difference_and_the_x_faces_share():
    # Without drag ours at 0.3 g and DPMFoam at 0.2 g: 0.7 / 0.8 - 1 = 12.5% at every time, more
    # than a third of a 16.7% gap; ours with the x walls a radius out at 0.21 g: 1.25%, under half of it.
    runs = {"DPMFoam-perturbed-1+no-drag": _run(0.2, 405.0), "ours-perturbed-1+no-drag": _run(0.3, 505.0)}
    parts = []
    d = comparison._dem_alone(runs, 0.1, 1 / 6, parts)
    assert len(parts) == 1 and parts[0]
    assert (d["worst"], d["end"], d["agree"], d["faces"], d["faces_worst"]) == (
        pytest.approx(0.125), pytest.approx(0.125), False, False, None)
    runs[comparison.DEM_ALONE_FACES] = _run(0.21, 505.0)
    d = comparison._dem_alone(runs, 0.1, 1 / 6, [])
    assert d["faces"] and d["faces_worst"] == pytest.approx(0.0125)
    runs["ours-perturbed-1+no-drag"] = _run(0.2, 505.0)
    d = comparison._dem_alone(runs, 0.1, 1 / 6, [])
    assert d["agree"] and d["worst"] == pytest.approx(0.0, abs=1e-12)
    assert comparison._dem_alone({}, 0.1, 1 / 6, []) is None


def test_even_grid_and_walls_on_dpmfoams_x_faces_measure_the_codes_apart():
    # On the even grid ours at 0.45 g (0.55 g t) and DPMFoam at 0.44 g (0.56 g t): 1.8% apart.
    runs = {comparison.EVEN_GRID[0]: _run(0.44, 405.0), comparison.EVEN_GRID[1]: _run(0.45, 505.0)}
    assert comparison._even_grid(runs, 0.1, 1 / 6, []) == pytest.approx(1 - 0.55 / 0.56)
    # DPMFoam with x walls there at 0.44 g, with its symmetry planes at 0.4 g; ours at 0.46 g:
    # 0.54 / 0.56 and 0.54 / 0.6 of them.
    runs = {comparison.PEER_X_WALLS[0][0]: _run(0.44, 405.0), comparison.EVEN_GRID[0]: _run(0.4, 405.0),
            comparison.EVEN_GRID[1]: _run(0.46, 505.0)}
    walls, planes = comparison._peer_x_walls(runs, 0.1, [])
    assert (walls, planes) == (pytest.approx(1 - 0.54 / 0.56), pytest.approx(0.1))
    assert comparison._peer_x_walls({}, 0.1, []) is None


def test_even_grid_candidates_close_or_leave_the_difference():
    # Ours on the even grid at 0.46 g (0.54 g t), DPMFoam with x walls at 0.44 g (0.56): 0.02 g t
    # apart. Our central advection at 0.448 g (0.552) closes 60% of it, binned voidage at 0.47 g
    # (0.53) moves away, DPMFoam's cell interpolation at 0.455 g (0.545) closes 75%.
    central, centroid, cell = (name for name, _, _ in comparison.EVEN_GRID_CANDIDATES)
    runs = {comparison.EVEN_GRID[1]: _run(0.46, 505.0), comparison.PEER_X_WALLS[0][0]: _run(0.44, 405.0),
            central: _run(0.448, 505.0), centroid: _run(0.47, 505.0), cell: _run(0.455, 405.0)}
    c = comparison._even_grid_candidates(runs, 0.1, [])
    causes = {name: cause for name, cause, _ in comparison.EVEN_GRID_CANDIDATES}
    assert c["ruled_out"] == [causes[centroid]]
    (cause_a, apart_a, worst_a, _), (cause_b, apart_b, worst_b, _) = c["closes"]
    assert (cause_a, apart_a, worst_a) == (causes[central], pytest.approx(1 - 0.552 / 0.56), pytest.approx(
        1 - 0.552 / 0.56))
    assert (cause_b, apart_b, worst_b) == (causes[cell], pytest.approx(1 - 0.54 / 0.545), pytest.approx(
        1 - 0.54 / 0.545))
    assert comparison._even_grid_candidates({}, 0.1, []) is None


def test_binned_runs_measure_their_difference_and_the_layers_crossing():
    ours, theirs, _ = comparison.BINNED_ALIKE[0]
    runs = {ours: _run(0.47, 505.0), theirs: _run(0.459, 405.0)}
    b = comparison._binned_alike(runs, 0.1, [])
    assert b["worst"] == pytest.approx(1 - 0.53 / 0.541)
    # 47% of the spheres leave their starting layer of cells between 22 and 24 ms.
    run = runs[ours]
    run["series"] = [dict(r, crossed=0.01 if r["t"] < 0.023 else 0.48) for r in run["series"]]
    assert comparison.crossings(run) == [(pytest.approx(0.024), 0.01, 0.48)]
    assert comparison.crossings(_run(0.5, 505.0)) == []
    # A fall slowed abruptly in the interval ending at 24 ms (10% less speed there).
    jolted = _run(0.459, 405.0)
    jolted["series"][11] = dict(jolted["series"][11], vz=0.9 * jolted["series"][11]["vz"])
    assert comparison._jolted(jolted, 0.024) and not comparison._jolted(_run(0.459, 405.0), 0.024)
    worst, when = comparison._largest_difference(jolted, _run(0.459, 405.0))
    assert (worst, when) == (pytest.approx(0.1), pytest.approx(0.024))
    assert comparison._substep_count("ours-perturbed-1+substeps-4") == 4
    assert comparison._substep_count("ours-perturbed-1") is None


def test_tables_hold_each_runs_value_at_the_times():
    runs = _result()["runs"]
    text = comparison.table(runs, [0.002, 0.1, 0.123], "vz", "{:+.4f}")
    lines = text.splitlines()
    assert lines[0] == "| t (s) | DPMFoam | ours-configured |"
    assert lines[2] == f"| 0.002 | {_v(0.5, 0.002):+.4f} | {_v(0.6, 0.002):+.4f} |"
    assert lines[3] == f"| 0.100 | {_v(0.5):+.4f} | {_v(0.6):+.4f} |"
    assert lines[4] == "| 0.123 | - | - |"  # no sample within 0.1 ms


def test_section_holds_rows_notes_and_the_figure(tmp_path):
    # A handful of checks that the prose is there (the numbers it rests on are checked above).
    result = _result(ours_share=0.6, peer_share=0.4)
    bare = comparison.section(result)
    for name, share in (("ours-perturbed-1", 0.5), ("ours-perturbed-2", 0.5), ("DPMFoam-perturbed-1", 0.4),
                        ("ours-perturbed-1+liggghts", 0.51), ("DPMFoam-perturbed-1+no-drag", 0.2),
                        ("ours-perturbed-1+no-drag", 0.2)):
        result["runs"][name] = _run(share, 505.0)
    path = tmp_path / "cmp.json"
    s = comparison.write(result, str(path))
    assert (s["key"], s["title"]) == (comparison.KEY, comparison.TITLE)
    assert s["rows"] == json.loads(json.dumps(comparison.rows(result)))
    assert len(s["notes"]) == len(bare["notes"]) == 6 and all(n.strip() for n in s["notes"])
    assert len(s["notes"][-1]) > len(bare["notes"][-1])  # the variants' paragraphs
    assert s["figure"] == "cmp.png" and (tmp_path / "cmp.png").stat().st_size > 10_000
    written = json.loads(path.read_text())
    assert written["section"] == s and written["runs"] == result["runs"]


def test_comparison_refuses_runs_it_cannot_use(tmp_path):
    for change, words in ((lambda r: r["runs"].pop("ours-configured"), "ours-configured missing"),
                          (lambda r: r.pop("bed_weight_per_area_pa"), "bed_weight_per_area_pa missing"),
                          (lambda r: r["runs"]["DPMFoam"]["series"][3].pop("vz"), "run DPMFoam: a series row")):
        result = _result()
        change(result)
        with pytest.raises(comparison.ComparisonError, match=words):
            comparison.write(result, str(tmp_path / "cmp.json"))
        assert not (tmp_path / "cmp.json").exists()


# ---------------------------------------------------------------------------
# the package's reader


def test_shipped_section_is_its_runs_and_reads_into_the_report(tmp_path):
    # The committed section is what the code makes of the committed runs, to the last digit.
    with open(SHIPPED) as f:
        shipped = json.load(f)
    comparison.check(shipped, SHIPPED)
    made = json.loads(json.dumps(comparison.section(shipped, shipped["section"]["figure"])))
    assert shipped["section"] == made
    s = peer.read(SHIPPED)
    assert s.key == comparison.KEY and s.passed and all(r.kind == PEER and r.passed is None for r in s.rows)
    assert [(r.quantity, r.simulated, r.reference, r.error) for r in s.rows] == [
        (r["quantity"], r["simulated"], r["reference"], r["error"]) for r in made["rows"]]
    # In the first 20 ms, with the same superficial inflow, the mean velocities agree within 2% at
    # 2 ms and 7% at 20 ms (measured 1.2% and 6.5%).
    assert s.rows[0].error < 0.02 and s.rows[2].error < 0.07
    out = tmp_path / "report"
    report.write([s], str(out), "test", 1.0, quick=True)
    text = (out / "report.md").read_text()
    assert "## Against a peer" in text and "read from a file" in text
    assert f"| {s.rows[0].quantity} | {s.rows[0].simulated:.4g} | {s.rows[0].reference:.4g} (DPMFoam) |" in text
    assert all(note in text for note in s.notes)
    assert (out / "dpmfoam_goldschmidt.png").read_bytes() == open(s.figure, "rb").read()


def _peer_file(tmp_path, change=None):
    """A comparison file with a finished section (and its figure), ``change`` applied to its JSON."""
    result = _result()
    path = tmp_path / "cmp.json"
    comparison.write(result, str(path))
    content = json.loads(path.read_text())
    if change is not None:
        change(content)
    path.write_text(json.dumps(content))
    return path


def test_reader_takes_the_section_as_written(tmp_path):
    path = _peer_file(tmp_path)
    s = peer.read(str(path))
    want = comparison.rows(_result())
    assert [(r.quantity, r.simulated, r.reference, r.error, r.tolerance, r.reference_name) for r in s.rows] == [
        (r["quantity"], r["simulated"], r["reference"], r["error"], r["tolerance"], r["reference_name"])
        for r in want]
    assert s.figure == str(tmp_path / "cmp.png") and s.data == {}
    # The figure is found beside the file wherever the two are moved together.
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    shutil.move(str(path), moved / "cmp.json")
    shutil.move(str(tmp_path / "cmp.png"), moved / "cmp.png")
    assert peer.read(str(moved / "cmp.json")).figure == str(moved / "cmp.png")


def _set(keys, value):
    def change(content):
        d = content["section"]
        for k in keys[:-1]:
            d = d[k]
        if value is KeyError:
            del d[keys[-1]]
        else:
            d[keys[-1]] = value
    return change


@pytest.mark.parametrize("change, words", [
    ("missing", "no such file"),
    ("{not json", "not a comparison JSON"),
    (lambda c: c.pop("section"), "no section in it"),
    (_set(["title"], KeyError), "section.title missing"),
    (_set(["key"], 3), "section.key is not a string"),
    (_set(["rows"], []), "section.rows missing, empty or not a list"),
    (_set(["notes"], [1]), "section.notes is not a list of strings"),
    (_set(["rows", 2], "row"), "section.rows[2] is not an object"),
    (_set(["rows", 0, "simulated"], KeyError), "section.rows[0].simulated missing"),
    (_set(["rows", 1, "reference"], "0.5"), "section.rows[1].reference is not a number"),
    (_set(["rows", 1, "error"], "5%"), "section.rows[1].error is not a number"),
    (_set(["rows", 4, "kind"], "validation"), "section.rows[4].kind is 'validation', not 'peer'"),
    (_set(["rows", 4, "passed"], False), "section.rows[4].passed is set"),
    (_set(["figure"], "gone.png"), "section.figure gone.png: no such file beside it"),
])
def test_bad_peer_file_is_one_line_before_any_run(tmp_path, capsys, change, words):
    if change == "missing":
        path = tmp_path / "cmp.json"
    elif isinstance(change, str):
        path = tmp_path / "cmp.json"
        path.write_text(change)
    else:
        path = _peer_file(tmp_path, change)
    out = tmp_path / "report"
    code = cli.main(["validate", "--quick", "--peer", str(path), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and words in err and f"--peer {path}: " in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()  # failed before computing anything


def test_a_row_without_an_error_reads_as_none(tmp_path):
    path = _peer_file(tmp_path, _set(["rows", 0, "error"], None))
    assert peer.read(str(path)).rows[0].error is None


# ---------------------------------------------------------------------------
# the benchmark script


def _benchmark_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("goldschmidt_peer_script",
                                                  os.path.join(BENCHMARKS, "goldschmidt_peer.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _Reached(Exception):
    pass


@pytest.mark.parametrize("args", [[], ["--variants", "perturbed-1+cells-5x25x75+repeat-1"]])
def test_benchmark_options_are_checked_before_any_run(tmp_path, monkeypatch, args):
    # The script's own defaults, and a repeat, pass its checks and reach our first run (as configured).
    script = _benchmark_script()
    calls = []

    def run_ours(t_end, every, write_every, variant):
        calls.append(variant)
        raise _Reached

    monkeypatch.setattr(script, "run_ours", run_ours)
    with pytest.raises(_Reached):
        script.main(["--skip-peer", "--out", str(tmp_path / "x.json")] + args)
    assert calls == ["configured"]


def test_benchmark_refuses_x_symmetry_with_drag_in_one_line(tmp_path):
    with pytest.raises(SystemExit, match="x-symmetry widens the air column, so it runs only with no-drag"):
        _benchmark_script().main(["--skip-peer", "--variants", "x-symmetry", "--out", str(tmp_path / "x.json")])


def test_benchmark_writes_the_section_the_report_reads(tmp_path, capsys):
    # Merged runs and nothing to run: the script writes the runs, the section and its figure.
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps(_result()))
    out = tmp_path / "cmp.json"
    _benchmark_script().main(["--merge", str(earlier), "--skip-peer", "--variants", "", "--out", str(out)])
    s = peer.read(str(out))
    assert s.figure == str(tmp_path / "cmp.png")
    written = json.loads(out.read_text())
    assert [r.simulated for r in s.rows] == [r["simulated"] for r in comparison.rows(written)]
    assert s.rows[-3].simulated == pytest.approx(505.0)
