"""The peer comparison in the report: reading benchmarks/goldschmidt_peer.py's JSON, the weight
shares from momentum, the report's third part, and bad files turned into one-line errors."""

import json
import os

import pytest

from cfddem_jax import cli
from cfddem_jax.lab import peer, report
from cfddem_jax.lab.validation import PEER

SHIPPED = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "goldschmidt_peer.json")
G = 9.81


def _run(decel_share, dp, t_end=0.1, every=0.002):
    """A run whose mean velocity falls with a constant share ``decel_share`` of the weight carried
    and a constant interval pressure drop ``dp`` (Pa)."""
    n = int(round(t_end / every))
    series = [dict(t=every * k, vz=-(1.0 - decel_share) * G * every * k, dp_mean=dp) for k in range(1, n + 1)]
    frames = [dict(t=0.0, dp=None, h90=0.27, h99=0.30, z_mean=0.15),
              dict(t=t_end, dp=dp, h90=0.25, h99=0.28, z_mean=0.13)]
    return dict(code="test", wall_s=1.0, fluid_steps=n, particles=100, series=series, frames=frames)


def _result(ours_share=0.6, peer_share=0.5):
    return dict(problem="test column", time=0.1, bed_weight_per_area_pa=1005.0, air_column_pa=5.0,
                runs={"DPMFoam": _run(peer_share, 405.0), "ours-configured": _run(ours_share, 505.0)})


def test_weight_shares_from_momentum_and_pressure_drop():
    # A mean velocity falling at 0.4 g carries 0.6 of the weight; a drop of 505 Pa less the 5 Pa air
    # column over a bed of 1000 Pa is 0.5 through the fluid, so the contacts carry 0.1.
    shares = peer.weight_shares(_run(0.6, 505.0), 1000.0, 5.0)
    assert len(shares) == 50
    for row in shares:
        assert row["carried"] == pytest.approx(0.6, rel=1e-9)
        assert row["fluid"] == pytest.approx(0.5, rel=1e-12)
        assert row["contacts"] == pytest.approx(0.1, abs=1e-9)


def test_weight_shares_are_per_interval_not_since_the_start():
    # Free fall for 10 ms, then the bed carried whole (v constant): every interval after the first
    # 10 ms carries exactly 1, which an average since t = 0 would not give.
    series = [dict(t=0.002 * k, vz=-G * 0.002 * min(k, 5), dp_mean=0.0) for k in range(1, 11)]
    shares = peer.weight_shares(dict(series=series), 1000.0, 0.0)
    assert [round(r["carried"], 12) for r in shares] == [0.0] * 5 + [1.0] * 5
    assert peer.mean_over(shares, 0.0, 0.01, "carried") == pytest.approx(0.0, abs=1e-12)
    assert peer.mean_over(shares, 0.01, 0.02, "carried") == pytest.approx(1.0)
    assert peer.mean_over(shares, 0.02, 0.03, "carried") is None


def test_section_rows_are_peer_rows_with_relative_differences(tmp_path):
    path = tmp_path / "cmp.json"
    path.write_text(json.dumps(_result()))
    s = peer.section(str(path))
    assert s.rows and all(r.kind == PEER and r.passed is None for r in s.rows)
    v = {r.quantity: r for r in s.rows}["mean particle v_z at t = 0.1 s (m/s), ours as configured"]
    assert v.simulated == pytest.approx(-0.4 * G * 0.1)
    assert v.reference == pytest.approx(-0.5 * G * 0.1)
    assert v.error == pytest.approx(0.2)
    assert s.passed  # reported rows never fail the report
    # The section's shares take the bed's buoyant weight without the air column:
    # (505 - 5) / (1005 - 5) = 0.5 through our fluid, (405 - 5) / 1000 = 0.4 through DPMFoam's.
    assert s.data["shares"]["ours-configured"][3]["fluid"] == pytest.approx(0.5)
    assert s.data["shares"]["DPMFoam"][3]["fluid"] == pytest.approx(0.4)


def test_report_has_a_peer_part_and_figure(tmp_path):
    path = tmp_path / "cmp.json"
    path.write_text(json.dumps(_result()))
    out = tmp_path / "report"
    report.write([peer.section(str(path))], str(out), "test", 1.0, quick=True)
    text = (out / "report.md").read_text()
    assert "## Against a peer" in text and "| mean particle v_z at t = 0.1 s (m/s), ours as configured |" in text
    assert "read from a file" in text
    assert (out / "dpmfoam_goldschmidt.png").stat().st_size > 10_000


def _broken(change):
    result = _result()
    change(result)
    return json.dumps(result)


@pytest.mark.parametrize("content, words", [
    (None, "no such file"),
    ("{not json", "not a comparison JSON"),
    (json.dumps({"runs": {"DPMFoam": {}}}), "ours-configured missing"),
    (_broken(lambda r: r.pop("bed_weight_per_area_pa")), "bed_weight_per_area_pa missing or not a number"),
    (_broken(lambda r: r.update(air_column_pa="5 Pa")), "air_column_pa missing or not a number"),
    (_broken(lambda r: r["runs"].update(DPMFoam=[1, 2])), "run DPMFoam: not an object"),
    (_broken(lambda r: r["runs"]["DPMFoam"].pop("series")), "run DPMFoam: no series"),
    (_broken(lambda r: r["runs"]["ours-configured"].update(frames=[])), "run ours-configured: no frames"),
    (_broken(lambda r: r["runs"]["DPMFoam"]["series"][3].pop("vz")), "a series row without numeric t and vz"),
])
def test_bad_peer_file_is_one_line_before_any_run(tmp_path, capsys, content, words):
    path = tmp_path / "cmp.json"
    if content is not None:
        path.write_text(content)
    out = tmp_path / "report"
    code = cli.main(["validate", "--quick", "--peer", str(path), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and words in err and str(path) in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()  # failed before computing anything


def test_shipped_comparison_reads_and_matches_at_the_start():
    # The committed comparison: in the first 20 ms, with the same superficial inflow, the mean
    # velocities agree within 2% at 2 ms and 7% at 20 ms (measured 1.2% and 6.5%).
    s = peer.section(SHIPPED)
    rows = {r.quantity: r for r in s.rows}
    assert rows["mean particle v_z at t = 0.002 s (m/s), ours as configured"].error < 0.02
    assert rows["mean particle v_z at t = 0.02 s (m/s), ours as configured"].error < 0.07
    result = s.data["result"]
    assert {"DPMFoam", "ours-configured"} <= set(result["runs"])
    assert result["runs"]["DPMFoam"]["particles"] == result["runs"]["ours-configured"]["particles"] == 24750


def test_perturbed_spread_judges_the_peer_end():
    # Ours falls at 0.4 g (v = -0.392 at 0.1 s); two perturbed lattices at 0.35 g and 0.45 g span
    # -0.441 to -0.343: DPMFoam at 0.42 g (-0.412) lies inside, at 0.6 g (-0.589) 25% of its value beyond; a
    # spread as wide as this makes it the problem's sensitivity, not the exact lattice's symmetry.
    for peer_share, inside in ((0.58, True), (0.4, False)):
        result = _result(ours_share=0.6, peer_share=peer_share)
        result["runs"]["ours-perturbed-1"] = _run(0.65, 505.0)
        result["runs"]["ours-perturbed-2"] = _run(0.55, 505.0)
        lo, hi, count = peer.perturbed_spread(result["runs"], 0.1)
        assert (lo, hi, count) == (pytest.approx(-0.45 * G * 0.1), pytest.approx(-0.35 * G * 0.1), 2)
        text = peer._explanation(result, {n: peer.weight_shares(r, 1000.0, 5.0) for n, r in result["runs"].items()})
        assert ("DPMFoam's -0.4120 lies inside their spread." in text) == inside
        assert ("25.0% beyond them" in text) == (not inside)
        assert "**The problem's own sensitivity.**" in text and "special case" not in text
        assert ("**What remains.**" in text) == inside and ("**What is not explained.**" in text) != inside
    assert peer.perturbed_spread(_result()["runs"], 0.1) is None


def test_peer_on_a_perturbed_lattice_and_another_dem_are_judged_from_their_numbers():
    # Ours 0.6 g carried on the exact lattice, 0.5 g on perturbed ones (v = -0.4905 at 0.1 s: they
    # move 25%); DPMFoam at 0.4 g on both lattices (-0.5886): the lattice is ours alone. Our fluid
    # with LIGGGHTS on perturbed-1 at 0.49 g (-0.4807) is 2% from our DEM and 18.3% from DPMFoam.
    result = _result(ours_share=0.6, peer_share=0.4)
    runs = result["runs"]
    runs["ours-perturbed-1"] = _run(0.5, 505.0)
    runs["ours-perturbed-2"] = _run(0.5, 505.0)
    runs["DPMFoam-perturbed-1"] = _run(0.4, 405.0)
    runs["ours-perturbed-1+liggghts"] = _run(0.51, 505.0)
    text = peer._explanation(result, {n: peer.weight_shares(r, 1000.0, 5.0) for n, r in runs.items()})
    assert "ends at -0.5886 m/s at 0.1 s, 0.0% from its exact lattice (-0.5886), where ours moves 25.0%" in text
    assert "the difference between the codes is not the lattice" in text
    assert "ends at -0.4807 m/s at 0.1 s, against -0.4905 with our DEM on the same lattice (2.0%)" in text
    assert "(18.3%). So the contact implementation is not the cause" in text
    assert "DPMFoam on a perturbed lattice stays near its exact one" in text
    assert "LIGGGHTS as our DEM ends near ours, so the DEM's implementation is not the cause either" in text
    rows = {r.quantity: r for r in peer._section(result).rows}
    both = rows["mean particle v_z at t = 0.1 s (m/s), ours and DPMFoam on perturbed lattices (means)"]
    assert both.simulated == pytest.approx(-0.5 * G * 0.1) and both.reference == pytest.approx(-0.6 * G * 0.1)
    # A LIGGGHTS run nearer DPMFoam than our DEM says so instead.
    runs["ours-perturbed-1+liggghts"] = _run(0.41, 505.0)
    text = peer._explanation(result, {n: peer.weight_shares(r, 1000.0, 5.0) for n, r in runs.items()})
    assert "So our DEM's implementation accounts for much of the difference." in text


def test_formulation_and_dem_step_are_judged_from_their_numbers():
    # On perturbed lattices: ours carries 0.5 g (v = -0.4905 at 0.1 s), DPMFoam 0.4 g (-0.5886).
    # Ours in model B at 0.49 g (-0.5003, 2.0% from model A) and ours at 4 substeps at 0.52 g
    # (-0.4709) stay near ours: neither is the cause, and the paragraph that lists what is left
    # leaves both out; a model-B run at DPMFoam's end says it accounts for the difference.
    result = _result(ours_share=0.6, peer_share=0.4)
    runs = result["runs"]
    for name, share in (("ours-perturbed-1", 0.5), ("ours-perturbed-2", 0.5), ("DPMFoam-perturbed-1", 0.4),
                        ("ours-perturbed-1+liggghts", 0.51), ("ours-perturbed-1+model-b", 0.49),
                        ("ours-perturbed-1+substeps-4", 0.52)):
        runs[name] = _run(share, 505.0)
    runs["DPMFoam"].update(collision_subcycles=dict(min=2, max=5, mean=4.4), fluid_dt=2e-5)

    def explain():
        return peer._explanation(result, {n: peer.weight_shares(r, 1000.0, 5.0) for n, r in runs.items()})

    text = explain()
    assert "ends at -0.5003 m/s at 0.1 s, against -0.4905 in model A on the same lattice (2.0%)" in text
    assert "the formulation is not the cause." in text
    assert "2 to 5 per fluid step in its run (mean 4.4), a DEM step of 4 to 10 µs" in text
    assert "ours with 4 substeps ends at -0.4709, against -0.4905 with 12 and -0.5886 for DPMFoam" in text
    assert "a step as coarse as DPMFoam's moves ours little" in text
    left = text[text.index("The candidates left are"):]
    assert "model B" not in left and "subcycles" not in left and "fluid solvers" in left
    runs["ours-perturbed-1+model-b"] = _run(0.41, 505.0)
    text = explain()
    assert "the formulation accounts for a good part of the difference." in text
    assert "the formulations during the compaction" in text[text.index("The candidates left are"):]
    # DPMFoam with the cell's air velocity at 0.46 g (-0.5297) moves 10% towards our perturbed
    # lattices' -0.4905, 0.6 of the 16.7% gap: the peer's own sensitivity is of the gap's size.
    runs["DPMFoam-U-cell"] = _run(0.46, 405.0)
    text = explain()
    assert "it ends at -0.5297 m/s at 0.1 s, against -0.5886 (10.0%), towards ours (-0.4905" in text
    assert "end moves by 10.0% with how the air velocity reaches its parcels, 0.6 times the 16.7%" in text
    assert "DPMFoam's own end moves by 10.0% with its air-velocity interpolation alone (above)" in text
    # ... and at 0.35 g (-0.6377, 8.3% away from ours) with ours-centroid at 0.6 g (-0.3924) far off.
    runs["DPMFoam-U-cell"] = _run(0.35, 405.0)
    runs["ours-centroid"] = _run(0.6, 505.0)
    text = explain()
    assert "against -0.5886 (8.3%), away from ours" in text
    assert "ends at -0.3924, 38.5% from it, and its fluid carries 0.50 of the weight over 2-20 ms: the two codes " \
           "differ more with the same coupling than with their own." in text
    assert "they differ more, so the kernel is not what separates them" in text
    runs["DPMFoam-U-cell"] = _run(0.398, 405.0)
    assert "small beside the 16.7% between the codes, though its falling phase moves by" in explain()


def test_dems_alone_an_even_grid_and_the_air_are_judged_from_their_numbers():
    # Perturbed lattices: ours carries 0.5 g (v = -0.4905 at 0.1 s), DPMFoam 0.4 g (-0.5886), 16.7%
    # apart. Without drag both DEMs at 0.2 g agree: the contact models drop out of what is left; at
    # 0.3 g against 0.2 g (-0.6867 against -0.7848, 12.5%) they account for much of it.
    result = _result(ours_share=0.6, peer_share=0.4)
    runs = result["runs"]
    for name, share in (("ours-perturbed-1", 0.5), ("ours-perturbed-2", 0.5), ("DPMFoam-perturbed-1", 0.4),
                        ("ours-perturbed-1+liggghts", 0.51), ("DPMFoam-perturbed-1+no-drag", 0.2),
                        ("ours-perturbed-1+no-drag", 0.2)):
        runs[name] = _run(share, 505.0)

    def explain():
        return peer._explanation(result, {n: peer.weight_shares(r, 1000.0, 5.0) for n, r in runs.items()})

    text = explain()
    assert "end at -0.7848 (ours) and -0.7848 m/s (DPMFoam) at 0.1 s (0.0%)" in text
    assert "the contact models are not the cause." in text
    assert "DPMFoam's contact model" not in text[text.index("**What is not explained.**"):]
    runs["ours-perturbed-1+no-drag"] = _run(0.3, 505.0)
    text = explain()
    assert "So the DEMs themselves differ by up to 12.5% once the bed packs, against 16.7%" in text
    assert "DPMFoam's contact model" in text[text.index("The candidates left are"):]
    # Periodic x faces in ours (DPMFoam's are symmetry planes): without drag at 0.24 g (-0.7456, 5.0%
    # from DPMFoam's -0.7848); coupled at 0.45 g (-0.5396), half way from ours (-0.4905) to DPMFoam.
    runs["ours-perturbed-1+no-drag+x-periodic"] = _run(0.24, 505.0)
    runs["ours-perturbed-1+x-periodic"] = _run(0.45, 505.0)
    text = explain()
    assert "(*ours-perturbed-1+no-drag+x-periodic*) the difference is at most 5.0%." in text
    assert "ends at -0.5396 m/s at 0.1 s, against -0.4905 with walls (10.0%) and -0.5886 for DPMFoam (8.3%): " \
           "closer to DPMFoam, by 0.0491 m/s." in text
    assert "not the contact laws" not in text
    # Our x walls moved out by a radius (DPMFoam's symmetry planes for the spheres): at 0.21 g
    # (-0.7750, 1.2-1.3% from -0.7848, float rounding), under half the DEMs' 12.5%: the x faces,
    # not the contact laws.
    runs["ours-perturbed-1+no-drag+x-symmetry"] = _run(0.21, 505.0)
    text = explain()
    assert "the mean velocities differ by at most 1.3% from 10 ms on (at 86 ms) and end at -0.7750 m/s (1.2%)." \
        in text
    assert "most of that is where a sphere meets an x face (at its surface in ours, at its centre in DPMFoam), " \
           "not the contact laws." in text
    runs["ours-perturbed-1+no-drag+x-symmetry"] = _run(0.27, 505.0)
    assert "not the contact laws" not in explain()
    del runs["ours-perturbed-1+no-drag+x-periodic"], runs["ours-perturbed-1+x-periodic"]
    del runs["ours-perturbed-1+no-drag+x-symmetry"]
    # On the evenly binned grid ours at 0.45 g (-0.5396) and DPMFoam at 0.44 g (-0.5494) are 1.8%
    # apart, under a third of the 16.7%: the grid explains it; at 0.4 g against 0.5 g it does not.
    runs["DPMFoam-perturbed-1+cells-5x25x75"] = dict(_run(0.44, 405.0), initial_alphac=dict(min=0.697, max=0.848))
    runs["ours-perturbed-1+cells-5x25x75"] = _run(0.45, 505.0)
    text = explain()
    assert "ours ends at -0.5396 m/s at 0.1 s and DPMFoam at -0.5494 (1.8%, against 16.7% on the tutorial's" in text
    assert "(its spheres see 0.697 to 0.848" in text
    assert "**What remains.**" in text and "89% of the difference is the tutorial grid's binned voidage" in text
    assert "differ by up to 12.5% as the bed packs (12.5% at 0.1 s): what the even grid leaves is of that size" in text
    # At 0.46 g against 0.4 g (-0.5297 against -0.5886, 10.0%) the grid makes 40% of the 16.7%.
    runs["DPMFoam-perturbed-1+cells-5x25x75"] = _run(0.4, 405.0)
    runs["ours-perturbed-1+cells-5x25x75"] = _run(0.46, 505.0)
    text = explain()
    assert "makes 40% of the difference there." in text and "**What remains.**" in text
    # DPMFoam with walls on its x faces, on the even grid, at 0.44 g (-0.5494): 3.6% from ours
    # (-0.5297) against 10.0% with its planes; the faces make 39% of the 16.7%, and with the
    # binning's 40% more than two thirds are explained.
    runs["DPMFoam-perturbed-1+cells-5x25x75+x-walls"] = _run(0.44, 405.0)
    runs["DPMFoam-perturbed-1+x-walls"] = _run(0.41, 405.0)
    text = explain()
    assert "On the grid that bins the lattice evenly (*DPMFoam-perturbed-1+cells-5x25x75+x-walls*) it ends at " \
           "-0.5494 m/s at 0.1 s, against -0.5886 with its symmetry planes (6.7%); ours there ends at -0.5297, " \
           "3.6% from it (against 10.0%); on the tutorial's grid (*DPMFoam-perturbed-1+x-walls*)" in text
    assert "the codes end 3.6% apart on that grid (above), against 10.0% with its symmetry planes: the x faces " \
           "make 39% of the difference in the coupled run. The rest, 3.6%, was not isolated." in text
    assert "**What remains.**" in text
    # With our DEM matched to DPMFoam's faces without drag (1.3%), the rest is in the coupled codes.
    runs["ours-perturbed-1+no-drag+x-symmetry"] = _run(0.21, 505.0)
    text = explain()
    assert "though without the fluid they make most of the DEMs' 12.5%. The rest, 3.6%, lies in how the two " \
           "coupled codes answer the packing bed" in text
    # Even-grid runs with one candidate changed, against DPMFoam with x walls (-0.5494) and ours
    # (-0.5297): our central advection at 0.448 g (-0.5415) closes 60% of it; at 0.46 g (ours' own)
    # none, and binned voidage at 0.47 g (-0.5199) moves away: neither is the cause. DPMFoam's cell
    # interpolation at 0.455 g (-0.5346) closes 75%; at 0.43 g (-0.5592, ours 5.3% from it) it moves away.
    runs["ours-perturbed-1+cells-5x25x75+central"] = _run(0.448, 505.0)
    text = explain()
    assert "(*ours-perturbed-1+cells-5x25x75+central*) ends at -0.5415 m/s, 2.2% from its run above and 60% of " \
           "the way to DPMFoam (the codes then at most 1.4% apart from 10 ms on" in text
    assert "Our air's numerical viscosity makes most of the difference at the end: with it changed the codes end " \
           "1.4% apart." in text
    assert "Our air's numerical viscosity makes most of it at the end: with it changed the codes end 1.4% apart " \
           "(above)." in text
    runs["ours-perturbed-1+cells-5x25x75+central"] = _run(0.46, 505.0)
    runs["ours-perturbed-1+cells-5x25x75+centroid"] = _run(0.47, 505.0)
    text = explain()
    assert "(*ours-perturbed-1+cells-5x25x75+centroid*) ends at -0.5199 m/s, 1.9% from its run above and 5.4% " \
           "from DPMFoam, no closer (the codes then at most 5.4% apart" in text
    assert "Neither closes the difference: our air's numerical viscosity and our kernel's smoothing of the voidage " \
           "are not what separates the codes." in text
    assert "It is not our air's numerical viscosity or our kernel's smoothing of the voidage (above), and was " \
           "not isolated further." in text
    runs["DPMFoam-perturbed-1+cells-5x25x75+x-walls+U-cell"] = _run(0.455, 405.0)
    text = explain()
    assert "DPMFoam with the air velocity of the cell holding each parcel" in text
    assert "(*DPMFoam-perturbed-1+cells-5x25x75+x-walls+U-cell*) ends at -0.5346 m/s, 2.7% from its run above " \
           "and 75% of the way to ours (the codes then at most 0.9% apart" in text
    assert "DPMFoam's interpolation of the air velocity makes most of the difference at the end: with it changed " \
           "the codes end 0.9% apart." in text
    rows = {r.quantity: r for r in peer._section(result).rows}
    assert rows["mean particle v_z at t = 0.1 s (m/s), ours and DPMFoam on the even grid, walls on DPMFoam's x "
                "faces and its air velocity from the cell holding each parcel, perturbed lattice 1"].reference \
        == pytest.approx(-0.545 * G * 0.1)
    runs["DPMFoam-perturbed-1+cells-5x25x75+x-walls+U-cell"] = _run(0.43, 405.0)
    text = explain()
    assert "5.3% from ours, no closer (the codes then at most 5.3% apart" in text
    assert "None closes the difference: our air's numerical viscosity, our kernel's smoothing of the voidage and " \
           "DPMFoam's interpolation of the air velocity are not" in text
    assert "It is not our air's numerical viscosity, our kernel's smoothing of the voidage or DPMFoam's " \
           "interpolation of the air velocity (above)" in text
    del runs["ours-perturbed-1+cells-5x25x75+central"], runs["DPMFoam-perturbed-1+cells-5x25x75+x-walls+U-cell"]
    assert "It does not close the difference: our kernel's smoothing of the voidage is not what" in explain()
    del runs["ours-perturbed-1+cells-5x25x75+centroid"]
    # Matched DEMs that differ by 4.4% (0.235 g): the 3.6% left is of that size.
    runs["ours-perturbed-1+no-drag+x-symmetry"] = _run(0.235, 505.0)
    assert "The rest, 3.6%, is of the size of the DEMs' agreement with the faces matched (4.4%)." in explain()
    rows = {r.quantity: r for r in peer._section(result).rows}
    assert rows["mean particle v_z at t = 0.1 s (m/s), ours and DPMFoam on the even grid, walls on DPMFoam's x "
                "faces as on ours, perturbed lattice 1"].reference == pytest.approx(-0.56 * G * 0.1)
    # Walls that leave DPMFoam where it was: not explained.
    runs["DPMFoam-perturbed-1+cells-5x25x75+x-walls"] = _run(0.4, 405.0)
    text = explain()
    assert "make 0% of the difference in the coupled run" in text and "**What is not explained.**" in text
    # ... unless DPMFoam's cell interpolation there (0.459 g, -0.5307) ends 0.2% from ours: explained.
    runs[peer.PEER_U_CELL] = _run(0.459, 405.0)
    text = explain()
    assert "DPMFoam's interpolation of the air velocity makes most of it at the end: with it changed the codes " \
           "end 0.2% apart (above)." in text and "**What remains.**" in text
    # A jolt at 24 ms in it (10% slower: ours 10.9% from it) and in ours with binned voidage: named, and the moment matched.
    for name, share in ((peer.PEER_U_CELL, 0.459), ("ours-perturbed-1+cells-5x25x75+centroid", 0.47)):
        run = _run(share, 405.0)
        run["series"][11] = dict(run["series"][11], vz=0.9 * run["series"][11]["vz"])
        runs[name] = run
    text = explain()
    assert "end 0.2% apart, though they differ by up to 10.9% on the way (at 24 ms), where the bed packs." in text
    assert "Ours with the binned voidage is furthest from DPMFoam at the same moment (24 ms)" in text
    # The two binned runs side by side: 2.0% apart throughout (both jolted). Where the binned run's
    # spheres change their layer of cells (47% between 22 and 24 ms), ours with the kernel, not jolted,
    # is furthest from DPMFoam: named; without such a change, not.
    assert "leave the layer of cells" not in text
    centroid = runs["ours-perturbed-1+cells-5x25x75+centroid"]
    centroid["series"] = [dict(r, crossed=0.01 if r["t"] < 0.023 else 0.48) for r in centroid["series"]]
    assert peer.crossings(centroid) == [(pytest.approx(0.024), 0.01, 0.48)]
    text = explain()
    assert "On the even grid (*ours-perturbed-1+cells-5x25x75+centroid* beside " \
           "*DPMFoam-perturbed-1+cells-5x25x75+x-walls+U-cell*) they end at -0.5199 and -0.5307 m/s at 0.1 s (2.0%) " \
           "and differ by at most 2.0% from 10 ms on" in text
    assert "the centres leave the layer of cells they started in all but together, 47% of the spheres between 22 " \
           "and 24 ms:" in text
    assert "Both binned runs, ours and DPMFoam's, slow their fall abruptly in that interval; ours with the " \
           "trilinear kernel does not, and it is furthest from this DPMFoam run at 24 ms" in text
    assert "With both codes binning, they differ by at most 2.0% from 10 ms on" in text
    rows = {r.quantity: r for r in peer._section(result).rows}
    assert rows["mean particle v_z at t = 0.1 s (m/s), ours and DPMFoam on the even grid, both binning (our "
                "centroid kernel; DPMFoam's x faces walls, its air velocity the cell's), perturbed lattice 1"
                ].simulated == pytest.approx(-0.53 * G * 0.1)
    # On the tutorial's grid DPMFoam with the cell's velocity at 0.38 g (-0.6082) is further from ours
    # (-0.4905) than with cellPoint at 0.41 g (-0.5788): away; at 0.45 g (-0.5396), towards.
    runs[peer.BINNED_ALIKE[1][1]] = _run(0.38, 405.0)
    assert "On the tutorial's grid the cell's air velocity moves DPMFoam away from ours: ours with its kernel " \
           "(*ours-perturbed-1*) ends 19.4% from it, against 15.3% from DPMFoam with x walls and cellPoint. There " \
           "the binned voids" in explain()
    # Ours binned on that grid at 0.45 g (-0.5396, 11.3% from it), with central advection at 0.42 g (-0.5690, 6.5%).
    runs[peer.BINNED_ALIKE[1][0]] = _run(0.45, 505.0)
    assert "Ours binning with central advection" not in explain()
    runs[peer.BINNED_ALIKE_CENTRAL] = _run(0.42, 505.0)
    assert "(*ours-perturbed-1+centroid+central*), which on the exact lattice spreads the binned air at 10 ms " \
           "as much as DPMFoam handed its cell's air does (below), ends at -0.5690 m/s, 6.5% from that DPMFoam " \
           "run against 11.3% with upwinding: on the tutorial's grid the air's spread makes 43% of what keeps the binned codes apart." \
        in explain()
    runs[peer.BINNED_ALIKE_CENTRAL] = _run(0.44, 505.0)  # -0.5494, 9.7%: not the cause
    assert "the air's spread is not what keeps the binned codes apart." in explain()
    del runs[peer.BINNED_ALIKE[1][0]], runs[peer.BINNED_ALIKE_CENTRAL]
    runs[peer.BINNED_ALIKE[1][1]] = _run(0.45, 405.0)
    assert "moves DPMFoam towards ours: ours with its kernel (*ours-perturbed-1*) ends 9.1% from it, against " \
           "15.3% from DPMFoam with x walls and cellPoint." in explain()
    del runs[peer.BINNED_ALIKE[1][1]]
    kernel = runs["ours-perturbed-1+cells-5x25x75"]
    runs["ours-perturbed-1+cells-5x25x75"] = dict(kernel, series=[  # slowed there too: not said
        dict(r, vz=0.8 * r["vz"]) if abs(r["t"] - 0.024) < 1e-9 else r for r in kernel["series"]])
    assert "slow their fall abruptly" not in explain()
    runs["ours-perturbed-1+cells-5x25x75"] = kernel
    # Ours run again unchanged: the same numbers repeat bitwise; 0.461 g against 0.46 g (-0.5288
    # against -0.5297) is 0.2% apart, and changes of that size are not resolved.
    runs[peer.EVEN_GRID_REPEAT] = dict(runs["ours-perturbed-1+cells-5x25x75"])
    assert "(*ours-perturbed-1+cells-5x25x75+repeat-1*) repeats its first run to the last digit." in explain()
    runs[peer.EVEN_GRID_REPEAT] = _run(0.461, 505.0)
    assert "(*ours-perturbed-1+cells-5x25x75+repeat-1*) ends at -0.5288, 0.2% from its first run and at most 0.2% " \
           "from it from 10 ms on: the runs are not bitwise repeatable" in explain()
    del runs[peer.EVEN_GRID_REPEAT]
    ours_even = runs["ours-perturbed-1+cells-5x25x75"]
    jolted = dict(ours_even, series=[dict(r, vz=0.8 * r["vz"]) if abs(r["t"] - 0.024) < 1e-9 else r
                                     for r in ours_even["series"]])
    runs["ours-perturbed-1+cells-5x25x75"] = jolted  # ours with the kernel jolted there too: not named
    assert "at the same moment" not in explain()
    runs["ours-perturbed-1+cells-5x25x75"] = ours_even
    del runs[peer.PEER_U_CELL], runs["ours-perturbed-1+cells-5x25x75+centroid"]
    for name in ("DPMFoam-perturbed-1+cells-5x25x75+x-walls", "DPMFoam-perturbed-1+x-walls",
                 "ours-perturbed-1+no-drag+x-symmetry"):
        del runs[name]
    rows = {r.quantity: r for r in peer._section(result).rows}
    row = rows["mean particle v_z at t = 0.1 s (m/s), ours and DPMFoam on a grid that bins the lattice evenly "
               "(5 x 25 x 75), perturbed lattice 1"]
    assert (row.simulated, row.reference) == (pytest.approx(-0.54 * G * 0.1), pytest.approx(-0.6 * G * 0.1))
    assert "mean particle v_z at t = 0.1 s (m/s), ours and DPMFoam without drag, the DEMs alone, " \
           "perturbed lattice 1" in rows
    # DEMs that differ by 5.0% (0.24 g against 0.2 g) leave more than that unexplained.
    runs["ours-perturbed-1+no-drag"] = _run(0.24, 505.0)
    text = explain()
    assert "less than the 10.0% the even grid leaves" in text and "**What is not explained.**" in text
    runs["ours-perturbed-1+no-drag"] = _run(0.3, 505.0)
    runs["DPMFoam-perturbed-1+cells-5x25x75"] = _run(0.4, 405.0)
    runs["ours-perturbed-1+cells-5x25x75"] = _run(0.5, 505.0)
    text = explain()
    assert "is not what separates the codes." in text and "**What is not explained.**" in text
    assert "differ as much on a grid where the binned voidage is uniform" in text
    # How the air crosses the bed: a table of each run's numbers, and the channels named.
    stats = dict(t=0.01, alpha_min=0.48, alpha_max=0.91, uz_mean=2.3, uz_std=3.0, dense_cells=790,
                 dense_uz=0.01, loose_cells=830, loose_uz=5.05)
    result["air"] = {"DPMFoam": stats, "ours-centroid": dict(stats, uz_std=0.67, dense_uz=2.17, loose_uz=2.96),
                     "ours-configured": dict(stats, alpha_min=0.66, alpha_max=0.72, dense_cells=0, dense_uz=None,
                                             loose_cells=0, loose_uz=None)}
    text = explain()
    assert "| DPMFoam | 0.01 | 0.48-0.91 | 2.30 (3.00) | 790, 0.01 | 830, 5.05 |" in text
    assert "| ours-configured | 0.01 | 0.66-0.72 | 2.30 (3.00) | 0, - | 0, - |" in text
    assert "the air all but stops in the dense cells (0.01 m/s) and runs at 5.05 m/s" in text
    assert "binned voidage so differently was not isolated." in text
    # With DPMFoam handed the cell's air and ours advected by central differences: the gaps, run alike.
    result["air"]["DPMFoam-U-cell"] = dict(stats, uz_std=1.26, dense_uz=1.39, loose_uz=3.82)
    result["air"]["ours-centroid+central"] = dict(stats, uz_std=1.24, dense_uz=1.98, loose_uz=3.20)
    text = explain()
    assert "so differently was not isolated" not in text
    assert ("the spreads are 1.24 (ours) and 1.26 m/s (DPMFoam), and the dense and loose cells' speeds are "
            "0.62 m/s apart at most, against 0.86 with only DPMFoam's interpolation changed and 2.16 with each "
            "code's own settings.") in text


def _benchmark_script():
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "goldschmidt_peer.py")
    spec = importlib.util.spec_from_file_location("goldschmidt_peer_script", path)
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
