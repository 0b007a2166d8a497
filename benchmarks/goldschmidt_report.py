"""The Goldschmidt comparison's report section: ours beside DPMFoam, from the runs' JSON.

``goldschmidt_peer.py`` runs DPMFoam's "Goldschmidt" tutorial and ``bench.goldschmidt_config``
(the same 24,750 spheres at the same centres, air, inlet 1.875 m/s, grid, fluid step and DEM
substeps; DPMFoam's ErgunWenYu drag is our Gidaspow) and writes one JSON file. DPMFoam takes about
an hour on two cores for 0.1 s, so the validation report does not run it: this module turns the
runs into the report's finished section (rows reported, not judged: a peer is neither the model nor
an experiment; the tables; the paragraphs that say what the variants found, each verdict computed
from the numbers it rests on) and its figure, and writes them into the same JSON as ``section``,
the figure a PNG beside it. ``cfddem validate --peer FILE`` reads that section back
(``cfddem_jax.lab.peer``) and knows nothing of the comparison.

The runs (``runs``: ``DPMFoam``, ``ours-configured`` and optional variants, each with ``series``,
every sampling interval: ``t`` (s), ``vz`` (mean vertical particle velocity, m/s), ``dp_mean``
(pressure drop inlet to outlet averaged over the interval, Pa); and ``frames`` at write times with
``h90``, ``h99``, ``z_mean`` (sphere-centre heights, m) and ``dp``; ``bed_weight_per_area_pa``, the
suspended bed's buoyant weight per area plus the air column's weight ``air_column_pa``) are
described in ``goldschmidt_peer.py``.

    python benchmarks/goldschmidt_report.py [FILE] [--figure PNG]

rewrites FILE's section (default ``benchmarks/goldschmidt_peer.json``) from its runs, and its
figure (default: FILE with .png), running nothing.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Dict, List

from cfddem_jax.correlations import GRAVITY

G = GRAVITY  # m/s^2, the tutorial's gravity
REQUIRED_RUNS = ("DPMFoam", "ours-configured")
ROW_TIMES = (0.002, 0.01, 0.02, 0.05, 0.1)  # s: the start, the falling phase, the end
KEY, TITLE = "dpmfoam-goldschmidt", "Against a peer: DPMFoam's Goldschmidt column"
HERE = os.path.dirname(os.path.abspath(__file__))
SHIPPED = os.path.join(HERE, "goldschmidt_peer.json")


class ComparisonError(ValueError):
    """Runs that cannot make the section; the message names the file and what is wrong."""


def load(path: str) -> dict:
    """The comparison written by ``goldschmidt_peer.py``, checked for what the section needs."""
    try:
        with open(path) as f:
            result = json.load(f)
    except (OSError, ValueError) as e:
        raise ComparisonError(f"{path}: not a comparison JSON ({e})") from None
    check(result, path)
    return result


def check(result, path: str = "the comparison") -> None:
    """Raise ComparisonError naming ``path`` and the first thing the section would miss."""
    runs = result.get("runs") if isinstance(result, dict) else None
    missing = [name for name in REQUIRED_RUNS if not isinstance(runs, dict) or name not in runs]
    if missing:
        raise ComparisonError(f"{path}: runs {', '.join(missing)} missing (it needs {', '.join(REQUIRED_RUNS)})")
    for key in ("bed_weight_per_area_pa", "air_column_pa"):
        if not _number(result.get(key)):
            raise ComparisonError(f"{path}: {key} missing or not a number")
    for name, run in runs.items():
        problem = _run_problem(run)
        if problem:
            raise ComparisonError(f"{path}: run {name}: {problem}")


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _run_problem(run) -> str:
    """What is wrong with one run's record, or ''."""
    if not isinstance(run, dict):
        return "not an object"
    for key, needs in (("series", ("t", "vz")), ("frames", ("t", "h90"))):
        rows = run.get(key)
        if not isinstance(rows, list) or not rows:
            return f"no {key}"
        for row in rows:
            if not isinstance(row, dict) or not all(_number(row.get(k)) for k in needs):
                return f"a {key} row without numeric {' and '.join(needs)}"
    return ""


def at(rows: List[dict], t: float, key: str):
    """``key`` of the sample at time ``t`` (within 0.1 ms), or None."""
    best = min(rows, key=lambda r: abs(r["t"] - t)) if rows else None
    return best.get(key) if best is not None and abs(best["t"] - t) < 1e-4 else None


def table(runs: Dict[str, dict], times, key: str, fmt: str) -> str:
    """A Markdown table of ``key`` at ``times``, one column per run (series or frames by key)."""
    names = list(runs)
    lines = ["| t (s) | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for t in times:
        cells = []
        for name in names:
            rows = runs[name]["series"] if key in ("vz", "dp_mean") else runs[name]["frames"]
            v = at(rows, t, key)
            cells.append("-" if v is None else fmt.format(v))
        lines.append(f"| {t:.3f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def weight_shares(run: dict, bed_weight: float, air_column: float) -> List[dict]:
    """Who carries the bed's buoyant weight, per sampling interval, from momentum alone.

    ``carried`` = 1 - (dv/dt) / (-g) of the mean particle velocity over the interval (all spheres
    are equal, so this is the mean upward force over the weight; the air's buoyancy, 5e-4 of it, is
    left out). ``fluid`` is the interval's pressure drop less the air column's weight
    ``air_column`` over the bed's buoyant weight per area ``bed_weight`` (Pa): the column's momentum
    balance makes the pressure drop times the cross-section the fluid's whole force on the
    particles, in either formulation, once the air's own acceleration is negligible (not in the
    first interval, while the inflow starts). ``contacts`` (the bottom wall through the packed
    layers) is the rest.
    """
    out, prev = [], dict(t=0.0, vz=0.0)
    for r in run["series"]:
        carried = 1.0 - (r["vz"] - prev["vz"]) / (-G * (r["t"] - prev["t"]))
        row = dict(t=r["t"], carried=carried)
        if r.get("dp_mean") is not None:
            row["fluid"] = (r["dp_mean"] - air_column) / bed_weight
            row["contacts"] = carried - row["fluid"]
        out.append(row)
        prev = r
    return out


def mean_over(rows: List[dict], t0: float, t1: float, key: str):
    """The mean of ``key`` over the rows with t0 < t <= t1 (None if there are none)."""
    vals = [r[key] for r in rows if t0 + 1e-9 < r["t"] <= t1 + 1e-9 and key in r]
    return sum(vals) / len(vals) if vals else None



def _row(quantity: str, ours, theirs) -> dict:
    """A peer row as the report's reader takes it: the relative difference to DPMFoam's value."""
    return dict(quantity=quantity, simulated=ours, reference=theirs, tolerance="reported",
                error=abs(ours - theirs) / abs(theirs) if theirs else None, reference_name="DPMFoam",
                kind="peer", explanation="")


def all_shares(result: dict) -> Dict[str, List[dict]]:
    """``weight_shares`` of every run, over the bed's buoyant weight without the air column."""
    air = result["air_column_pa"]
    return {name: weight_shares(run, result["bed_weight_per_area_pa"] - air, air)
            for name, run in result["runs"].items()}


def section(result: dict, figure: str = "") -> dict:
    """The report's finished section of checked runs (``check``): ``key``, ``title``, ``rows``,
    ``notes`` (Markdown paragraphs) and ``figure`` (the PNG's path relative to the JSON's folder, '' for
    none)."""
    shares = all_shares(result)
    return dict(key=KEY, title=TITLE, rows=rows(result), notes=_notes(result, shares), figure=figure)


def rows(result: dict) -> List[dict]:
    """Ours against DPMFoam at the sampled times, and each variant's pair at the end."""
    runs = result["runs"]
    ours, peer = runs["ours-configured"], runs["DPMFoam"]
    out = []
    for t in ROW_TIMES:
        a, b = at(ours["series"], t, "vz"), at(peer["series"], t, "vz")
        if a is not None and b is not None:
            out.append(_row(f"mean particle v_z at t = {t:g} s (m/s), ours as configured", a, b))
    for t in (0.01, 0.05, 0.1):
        a, b = at(ours["series"], t, "dp_mean"), at(peer["series"], t, "dp_mean")
        if a is not None and b is not None:
            out.append(_row(f"pressure drop, interval mean to t = {t:g} s (Pa)", a, b))
    t = ours["series"][-1]["t"]
    perturbed = perturbed_ends(runs, t)
    if len(perturbed) >= 2:
        out.append(_row(f"mean particle v_z at t = {t:g} s (m/s), ours on {len(perturbed)} perturbed lattices "
                         "(their mean)", sum(perturbed) / len(perturbed), at(peer["series"], t, "vz")))
    peer_perturbed = peer_perturbed_ends(runs, t)
    if perturbed and peer_perturbed:
        out.append(_row(f"mean particle v_z at t = {t:g} s (m/s), ours and DPMFoam on perturbed lattices (means)",
                         sum(perturbed) / len(perturbed), sum(peer_perturbed) / len(peer_perturbed)))
    for (name_peer, name_ours), what in PAIRS:
        a, b = _end(runs, name_ours, t), _end(runs, name_peer, t)
        if a is not None and b is not None:
            out.append(_row(f"mean particle v_z at t = {t:g} s (m/s), ours and DPMFoam {what}, perturbed lattice 1",
                             a, b))
    t_end = ours["frames"][-1]["t"]
    for key, what in (("h90", "bed height, 90th percentile of centres"), ("z_mean", "mean centre height")):
        a, b = at(ours["frames"], t_end, key), at(peer["frames"], t_end, key)
        if a is not None and b is not None:
            out.append(_row(f"{what} at t = {t_end:g} s (m)", a, b))
    return out


def write(result: dict, path: str, figure: str | None = None) -> dict:
    """Check ``result``, draw its figure (default: ``path`` with .png), add the finished section
    and write it all to ``path``; returns the section."""
    check(result, path)
    figure = figure or os.path.splitext(path)[0] + ".png"
    plot(result, figure)
    rel = os.path.relpath(os.path.abspath(figure), os.path.dirname(os.path.abspath(path)))
    result = dict(result, section=section(result, rel))
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f, indent=1)
    os.replace(tmp, path)
    return result["section"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("file", nargs="?", default=SHIPPED, help="the comparison (default: the committed one)")
    ap.add_argument("--figure", help="the PNG written (default: FILE with .png)")
    a = ap.parse_args(argv)
    try:
        s = write(load(a.file), a.file, a.figure)
    except ComparisonError as e:
        raise SystemExit(f"goldschmidt_report: {e}") from None
    print(f"{a.file}: section {s['key']}, {len(s['rows'])} rows, {len(s['notes'])} notes; figure {s['figure']}")



SPANS = ((0.002, 0.02), (0.02, 0.05), (0.05, 0.1))  # s: falling, reaching the wall, compacting


def _share(shares, name, t0, t1, key):
    return mean_over(shares.get(name, []), t0, t1, key)


def _notes(result: dict, shares: dict) -> List[str]:
    runs = result["runs"]
    ours, peer = runs["ours-configured"], runs["DPMFoam"]
    t_end = ours["series"][-1]["t"]
    times = [t for t in (0.002, 0.01, 0.02, 0.03, 0.05, 0.07, 0.1) if t <= t_end + 1e-9]
    free = dict(series=[dict(t=r["t"], vz=-G * r["t"]) for r in ours["series"]], frames=[])
    notes = [
        f"Both codes ran the same {ours.get('particles', 0):,} spheres from the same centres for "
        f"{t_end:g} s ({peer.get('code', 'DPMFoam')}: {peer.get('wall_s', float('nan')):.0f} s, "
        f"ours: {ours.get('wall_s', float('nan')):.0f} s wall on the machine the file was made on, "
        "compilation included). Made by `python benchmarks/goldschmidt_peer.py`; the report reads its JSON. "
        + (f"The problem: {result['setup']} " if isinstance(result.get("setup"), str) else "")
        + "*ours-configured* is ours as configured, on the tutorial's exact lattice; the other *ours-...* "
        "columns are variants that each test one candidate cause (below). Differences in per cent are "
        "relative to DPMFoam's value unless they compare two of our runs.",
        "**Mean vertical particle velocity** (m/s):\n\n" + table(dict(runs, **{"free fall": free}), times, "vz",
                                                                 "{:+.4f}"),
        "**Pressure drop** inlet to outlet, averaged over each 2 ms interval (Pa; DPMFoam: the inlet patch's "
        "area average every step, ours: the inlet cells' pressure extrapolated to the face every tenth step). "
        f"The suspended bed plus the air column is {result['bed_weight_per_area_pa']:.0f} Pa:\n\n"
        + table(runs, times, "dp_mean", "{:.0f}"),
        "**Bed height** (m), the 90th percentile of the sphere centres:\n\n"
        + table(runs, [f["t"] for f in ours["frames"]], "h90", "{:.4f}"),
    ]
    names = list(runs)
    lines = ["| interval (s) | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for t0, t1 in SPANS:
        if t1 > t_end + 1e-9:
            continue
        cells = []
        for n in names:
            v = [_share(shares, n, t0, t1, k) for k in ("carried", "fluid", "contacts")]
            cells.append("-" if None in v else " / ".join(f"{x:.2f}" for x in v))
        lines.append(f"| {t0:g}-{t1:g} | " + " | ".join(cells) + " |")
    notes.append("**Who carries the weight**, as shares of the bed's buoyant weight averaged over each "
                 "interval (carried / fluid / contacts, carried = fluid + contacts). *Carried* comes from the "
                 "mean particle acceleration "
                 "and *fluid* from the pressure drop (the column's momentum balance makes it the fluid's whole "
                 "force on the particles in either formulation). *Contacts* is the rest: the bottom wall "
                 "through the packed layers. The first 2 ms, while the inflow starts and the air's own "
                 "acceleration is not negligible, are left out:\n\n" + "\n".join(lines))
    notes.append(_explanation(result, shares))
    return notes


def perturbed_ends(runs: Dict[str, dict], t: float) -> List[float]:
    """Mean v_z at ``t`` of each perturbed-lattice variant alone (``ours-perturbed-N``, not combined)."""
    vals = (at(r["series"], t, "vz") for n, r in runs.items() if n.startswith("ours-perturbed-") and "+" not in n)
    return [v for v in vals if v is not None]


def peer_perturbed_ends(runs: Dict[str, dict], t: float) -> List[float]:
    """Mean v_z at ``t`` of DPMFoam on perturbed lattices alone (runs ``DPMFoam-perturbed-N``, not combined)."""
    vals = (at(r["series"], t, "vz") for n, r in runs.items() if n.startswith("DPMFoam-perturbed-") and "+" not in n)
    return [v for v in vals if v is not None]


def perturbed_spread(runs: Dict[str, dict], t: float):
    """(lowest, highest mean v_z at ``t``, count) over the perturbed-lattice variants (runs named
    ``ours-perturbed-N``, N a seed), or None with fewer than two."""
    vals = perturbed_ends(runs, t)
    if len(vals) < 2:
        return None
    return min(vals), max(vals), len(vals)


def _pct(a, b) -> str:
    return f"{abs(a / b - 1):.1%}"


def _explanation(result: dict, shares: dict) -> str:
    """What the variants say, each verdict computed from the numbers it rests on."""
    runs = result["runs"]
    ours, peer = runs["ours-configured"], runs["DPMFoam"]
    t_end = ours["series"][-1]["t"]
    falling = [t for t in (0.002 * k for k in range(1, 11))]
    diffs = [(abs(at(ours["series"], t, "vz") / at(peer["series"], t, "vz") - 1), t) for t in falling
             if at(ours["series"], t, "vz") is not None and at(peer["series"], t, "vz")]
    fluid = {n: _share(shares, n, 0.002, 0.02, "fluid") for n in runs}
    early_contacts = {n: _share(shares, n, 0.002, 0.02, "contacts") for n in ("ours-configured", "DPMFoam")}
    # The ends on perturbed lattices, DPMFoam's and ours (where the exact lattice is a special case).
    peer_pert, ours_pert = peer_perturbed_ends(runs, t_end), perturbed_ends(runs, t_end)
    peer_pert_mean = sum(peer_pert) / len(peer_pert) if peer_pert else None
    ours_pert_mean = sum(ours_pert) / len(ours_pert) if ours_pert else None
    base_substeps = ours.get("substeps", 12)
    text = ("**The formulations.** DPMFoam solves the fluid with the whole pressure gradient and gives the "
            "particles drag and gravity only (model B); its ErgunWenYu force on one sphere is exactly our "
            "Gidaspow force divided by the voidage (the form for particles that do not feel -V grad p). Ours "
            "gives the fluid -eps grad p and the particles drag plus -V grad p (model A). Where the fluid is "
            "in balance with the particles (steady, uniform), the two give each sphere the same force at the "
            "same slip. While the bed falls and compacts they need not.")
    formulation_not_cause = False
    for name, base_name in (("ours-perturbed-1+model-b", "ours-perturbed-1"), ("ours-model-b", "ours-configured")):
        var, base = runs.get(name), runs.get(base_name)
        if var is None or base is None:
            continue
        a, b = at(var["series"], t_end, "vz"), at(base["series"], t_end, "vz")
        ref = peer_pert_mean if "perturbed" in name and peer_pert else at(peer["series"], t_end, "vz")
        if None in (a, b, ref):
            continue
        formulation_not_cause = abs(a - b) < abs(a - ref) / 3
        text += (f" The variant *{name}* solves DPMFoam's formulation in our code (coupling.formulation = B) "
                 f"and ends at {a:+.4f} m/s at {t_end:g} s, against {b:+.4f} in model A on the same lattice "
                 f"({_pct(a, b)}) and {ref:+.4f} for DPMFoam ({_pct(a, ref)}): "
                 + ("the formulation is not the cause." if formulation_not_cause else
                    "the formulation accounts for a good part of the difference."))
        break
    parts = [text]
    contacts_low = False  # the falling phase differs while the contacts carry almost nothing
    if diffs and fluid.get("ours-configured") is not None and fluid.get("DPMFoam") is not None:
        contacts_low = None not in early_contacts.values() and max(early_contacts.values()) <= 0.05
        parts.append(
            f"**The falling phase, to 20 ms.** Sampled every 2 ms, the mean velocities differ by at most "
            f"{max(diffs)[0]:.1%} (at {1e3 * max(diffs)[1]:.0f} ms), and the fluid carries "
            f"{fluid['ours-configured']:.2f} of the weight in ours against {fluid['DPMFoam']:.2f} in DPMFoam "
            "(2-20 ms)."
            + (f" The contacts carry {early_contacts['ours-configured']:.2f} in ours and "
               f"{early_contacts['DPMFoam']:.2f} in DPMFoam over the same span: the difference has begun before the bed rests on anything, in the fluid "
               "and its coupling, not in the contacts." if contacts_low else ""))
    face = runs.get("ours-face-velocity")
    if face is not None and fluid.get("ours-face-velocity") is not None and fluid.get("DPMFoam"):
        ratio = fluid["DPMFoam"] / fluid["ours-face-velocity"]
        parts.append(
            "**The inlet.** DPMFoam's inlet (interstitialInletVelocity) lets a superficial 1.875 m/s in, as "
            "ours does. An inlet that sets the fluid velocity on the face lets in only eps times that "
            "through the bed's lowest cells, about 1.3 m/s here. The variant *ours-face-velocity* holds "
            f"the inflow at that value. Its fluid carries {fluid['ours-face-velocity']:.2f} of the weight "
            f"over 2-20 ms, against DPMFoam's {fluid['DPMFoam']:.2f}: a factor of {ratio:.1f}. Its "
            f"mean velocity at 20 ms is {at(face['series'], 0.02, 'vz'):+.4f} m/s, against "
            f"{at(peer['series'], 0.02, 'vz'):+.4f} for DPMFoam. "
            + (f"So an inlet of that kind cuts what the fluid carries by {ratio:.1f} times, and the superficial "
               "inlet ours has "
               f"now brings the fluid's share to within {abs(fluid['ours-configured'] - fluid['DPMFoam']):.2f} of "
               "DPMFoam's." if fluid.get("ours-configured") is not None else ""))
    cen = runs.get("ours-centroid")
    if cen is not None:
        a, b, c = ([at(r["series"], t, "vz") for t in (0.01, t_end)] for r in (cen, ours, peer))
        if None not in a + b + c:
            closer = [abs(x - z) < abs(y - z) for x, y, z in zip(a, b, c)]
            seen = peer.get("initial_alphac", {}).get("mean_seen")
            verdict = ("brings ours closer to DPMFoam at both times" if all(closer) else
                       "brings ours closer to DPMFoam at neither time" if not any(closer) else
                       f"brings ours closer to DPMFoam at {'10 ms' if closer[0] else f'{t_end:g} s'} only")
            parts.append(
                "**The voidage each drag sees.** DPMFoam bins particle volume into the cell holding each centre; "
                "the tutorial's lattice against its 5 mm cells makes layers of 0.48 to 0.91"
                + (f", and its spheres see {seen:.3f} on average at the start" if _number(seen) else "")
                + ". The variant *ours-centroid* bins the same way (coupling.kernel = centroid). It falls at "
                f"{a[0]:+.4f} m/s at 10 ms and {a[1]:+.4f} at {t_end:g} s, against {b[0]:+.4f} and {b[1]:+.4f} "
                f"for ours and {c[0]:+.4f} and {c[1]:+.4f} for DPMFoam: binning {verdict}."
                + (f" Its first 2 ms carry a pressure drop of {at(cen['series'], 0.002, 'dp_mean'):.0f} Pa, above "
                   f"the {result['bed_weight_per_area_pa']:.0f} Pa of the suspended bed and the air column: the "
                   "binned voidage starts the flow with a pressure spike that lifts the bed (its mean velocity at 2 ms "
                   f"is {at(cen['series'], 0.002, 'vz'):+.4f} m/s)." if _number(at(cen["series"], 0.002, "dp_mean"))
                   and _number(at(cen["series"], 0.002, "vz")) else ""))
    for name, label in (("ours-substeps-24", "twice the DEM substeps (24)"),
                        ("ours-no-kick", "the pressure-increment kick off (coupling.pressure_kick = false)")):
        var = runs.get(name)
        if var is not None:
            a, b, c = (at(r["series"], t_end, "vz") for r in (var, ours, peer))
            if None not in (a, b, c):
                side = "closer to" if abs(a - c) < abs(b - c) else "further from"
                parts.append(f"With {label} our mean velocity at {t_end:g} s moves by {_pct(a, b)} of ours, from "
                             f"{b:+.4f} to {a:+.4f} m/s, {side} DPMFoam's {c:+.4f}.")
    spread = perturbed_spread(runs, t_end)
    b_end, c_end = at(ours["series"], t_end, "vz"), at(peer["series"], t_end, "vz")
    if spread is not None:
        lo, hi, count = spread
        mid = 0.5 * (lo + hi)
        special = hi - lo < 0.5 * abs(mid - b_end)  # the perturbed runs agree, the exact lattice does not
        parts.append(
            ("**The exact lattice is a special case.**" if special else "**The problem's own sensitivity.**")
            + f" The tutorial's lattice is exactly regular. {count} "
            "variants *ours-perturbed-N* move each centre by less than 1 µm (0.04% of a diameter, random, "
            f"seed N). At {t_end:g} s they end within {(hi - lo) / abs(mid):.2%} of each other ({lo:+.4f} to "
            f"{hi:+.4f} m/s) and {_pct(mid, b_end)} from the exact lattice ({b_end:+.4f}). "
            + ("That fits a collapse onto the wall in which the exact lattice keeps a symmetry that any "
               "perturbation breaks the same way (not examined further). The perturbed runs are then our "
               "answer to the physical problem, and DPMFoam's " if special else
               "So the compaction phase is sensitive to the start itself, and DPMFoam's ")
            + f"{c_end:+.4f} lies " + ("inside their spread." if lo <= c_end <= hi else
                                     f"{_pct(lo if c_end < lo else hi, c_end)} beyond them."))
    lattice_ours = False  # the exact lattice's special case is ours alone (DPMFoam is not sensitive to it)
    if peer_pert and c_end:
        d = peer_pert_mean
        moved_peer = abs(d / c_end - 1)
        text = (f"**DPMFoam on a perturbed lattice.** DPMFoam run from {len(peer_pert)} perturbed lattice"
                f"{'s' if len(peer_pert) > 1 else ''} (the same displacements as ours) ends at {d:+.4f} m/s at "
                f"{t_end:g} s, {moved_peer:.1%} from its exact lattice ({c_end:+.4f})")
        if spread is not None:
            mid = 0.5 * (spread[0] + spread[1])
            ours_moved = abs(mid / b_end - 1)
            lattice_ours = moved_peer < ours_moved / 3
            text += (f", where ours moves {ours_moved:.1%}. On perturbed lattices both, the difference is "
                     f"{_pct(mid, d)} (ours {mid:+.4f}). "
                     + ("So the exact lattice's sensitivity is mostly our code's, not the problem's, and the "
                        "difference between the codes is not the lattice." if lattice_ours else
                        "Both codes are sensitive to the lattice."))
        parts.append(text + ("" if spread is not None else "."))
    dem_not_cause = False  # our fluid with LIGGGHTS ends near our own DEM, far from DPMFoam
    for name in ("ours-perturbed-1+liggghts", "ours-liggghts"):
        lig = runs.get(name)
        base = runs.get("ours-perturbed-1" if "perturbed" in name else "ours-configured")
        if lig is not None and base is not None:
            a, b = at(lig["series"], t_end, "vz"), at(base["series"], t_end, "vz")
            ref = peer_pert_mean if peer_pert and "perturbed" in name else c_end
            if None not in (a, b, ref):
                near_ours = dem_not_cause = abs(a - b) < abs(a - ref)
                parts.append(
                    f"**Another DEM.** Our fluid with LIGGGHTS 3.8 as the DEM (*{name}*: the partitioned "
                    "coupling, serial scheme, the same Hertz law in another code) ends at "
                    f"{a:+.4f} m/s at {t_end:g} s, against {b:+.4f} with our DEM on the same lattice "
                    f"({_pct(a, b)}) and {ref:+.4f} for DPMFoam ({_pct(a, ref)}). "
                    + ("So the contact implementation is not the cause: the difference lies in what the two "
                       "DEMs share here, the Hertz law and our fluid, or in DPMFoam's own DEM (its "
                       "spring-slider-dashpot, its rebound walls, three collision subcycles per fluid step)."
                       if near_ours else "So our DEM's implementation accounts for much of the difference."))
            break
    # Convergence in the substep count: on a perturbed lattice where that pair was run (the exact
    # lattice's collapse hangs on round-off, which the substep count changes).
    pair = ("ours-perturbed-1+substeps-24", "ours-perturbed-1")
    if not all(n in runs for n in pair):
        pair = ("ours-substeps-24", "ours-configured")
    moved = None
    if all(n in runs for n in pair):
        a, b = (at(runs[n]["series"], t_end, "vz") for n in pair)
        if a is not None and b is not None and c_end:
            gap = abs(b / c_end - 1)
            moved = abs(a / b - 1) > gap / 3  # the substep count moves the end by a third of the gap or more
            if pair[0].startswith("ours-perturbed"):
                parts.append(f"On the perturbed lattice, twice the substeps ends at {a:+.4f} against {b:+.4f} "
                             f"({_pct(a, b)}), " + (f"a third or more of the {gap:.1%} to DPMFoam: not converged "
                                                    "in the substep count." if moved else
                                                    f"small beside the {gap:.1%} to DPMFoam."))
    step_not_cause = False  # ours at DPMFoam's DEM step ends near ours as configured
    coarse = sorted((_substep_count(n), n) for n in runs
                    if n.startswith("ours-perturbed-1+substeps-") and _substep_count(n)
                    and _substep_count(n) < base_substeps)
    base = runs.get("ours-perturbed-1")
    ref = peer_pert_mean
    if coarse and base is not None and ref is not None:
        b = at(base["series"], t_end, "vz")
        ends = [(k, at(runs[n]["series"], t_end, "vz")) for k, n in coarse]
        ends = [(k, a) for k, a in ends if a is not None]
        if ends and b is not None:
            step_not_cause = all(abs(a - b) < abs(a - ref) / 3 for _, a in ends)
            sub = peer.get("collision_subcycles")
            dt = peer.get("fluid_dt", result.get("fluid_dt"))
            steps = (f" DPMFoam sizes its collision subcycles from the fastest sphere: {sub['min']} to {sub['max']} "
                     f"per fluid step in its run (mean {sub['mean']:.1f}), a DEM step "
                     + (f"of {1e6 * dt / sub['max']:.0f} to {1e6 * dt / sub['min']:.0f} µs" if _number(dt) else
                        "several times ours")
                     + f", where ours takes {base_substeps} substeps." if isinstance(sub, dict) and
                     all(_number(sub.get(k)) for k in ("min", "max", "mean")) else "")
            parts.append(
                "**DPMFoam's DEM step.**" + steps + " On the perturbed lattice ours "
                + " and ".join(f"with {k} substeps ends at {a:+.4f}" if i == 0 else f"with {k} at {a:+.4f}"
                               for i, (k, a) in enumerate(ends))
                + f", against {b:+.4f} with {base_substeps} and {ref:+.4f} for DPMFoam: "
                + ("a step as coarse as DPMFoam's moves ours little, not towards DPMFoam's end." if step_not_cause
                   else "a step as coarse as DPMFoam's moves ours a good part of the way."))
    interpolation = None  # (how far DPMFoam moves with the cell's air velocity, the gap to ours)
    same_coupling_worse = False  # ours and DPMFoam both on the cell's voidage and velocity differ more
    cellu = runs.get("DPMFoam-U-cell")
    if cellu is not None:
        a, b, c = (at(r["series"], t_end, "vz") for r in (cellu, ours, peer))
        b = ours_pert_mean if ours_pert else b
        if None not in (a, b, c) and b != c:
            interpolation = (abs(a / c - 1), abs(b / c - 1))
            toward = abs(a - b) < abs(c - b)
            f = [fluid.get(n) for n in ("DPMFoam-U-cell", "DPMFoam", "ours-configured")]
            text = ("**DPMFoam's air velocity at the parcels.** DPMFoam hands each parcel the air velocity "
                    "interpolated cell-to-point (the tutorial's cellPoint). With the value of the cell holding its "
                    f"centre (*DPMFoam-U-cell*) it ends at {a:+.4f} m/s at {t_end:g} s, against {c:+.4f} "
                    f"({_pct(a, c)}), {'towards' if toward else 'away from'} ours ({b:+.4f}"
                    + (", our perturbed lattices' mean)" if ours_pert else ")")
                    + (f", and falls at {a20:+.4f} at 20 ms against {c20:+.4f} ({_pct(a20, c20)})"
                       if None not in (a20 := at(cellu["series"], 0.02, "vz"), c20 := at(peer["series"], 0.02, "vz"))
                       else "")
                    + (f"; its fluid carries {f[0]:.2f} of the weight over 2-20 ms against {f[1]:.2f} (ours {f[2]:.2f})"
                       if None not in f else "") + ".")
            cen = runs.get("ours-centroid")
            x = at(cen["series"], t_end, "vz") if cen is not None else None
            if x is not None:
                same_coupling_worse = abs(x - a) > abs(b - c)
                f_cen = fluid.get("ours-centroid")
                text += (" Ours with the same coupling, the cell's voidage and velocity (*ours-centroid*), ends at "
                         f"{x:+.4f}, {_pct(x, a)} from it"
                         + (f", and its fluid carries {f_cen:.2f} of the weight over 2-20 ms"
                            if f_cen is not None else "")
                         + (": the two codes differ more with the same coupling than with their own."
                            if same_coupling_worse else "."))
            shift, gap = interpolation
            text += f" So DPMFoam's own end moves by {shift:.1%} with how the air velocity reaches its parcels, " + (
                f"{shift / gap:.1f} times the {gap:.1%} between the codes: at that size the comparison does not "
                "separate the codes from the details of the coupling." if shift >= 0.5 * gap else
                f"small beside the {gap:.1%} between the codes"
                + (f", though its falling phase moves by {_pct(a20, c20)}." if None not in (a20, c20) else "."))
            parts.append(text)
    gap = abs(ours_pert_mean / peer_pert_mean - 1) if ours_pert and peer_pert else (
        abs(at(ours["series"], t_end, "vz") / at(peer["series"], t_end, "vz") - 1))
    dem_alone = _dem_alone(runs, t_end, gap, parts)
    agree = dem_alone is not None and dem_alone["agree"]
    _x_faces(runs, t_end, parts)
    grid = _even_grid(runs, t_end, gap, parts)
    walls = _peer_x_walls(runs, t_end, parts)
    fluid_candidates = _even_grid_candidates(runs, t_end, parts)
    binned = _binned_alike(runs, t_end, parts)
    air_text = _air(result)
    if air_text:
        parts.append(air_text)
    contacts = {n: _share(shares, n, 0.02, 0.05, "contacts") for n in ("ours-configured", "DPMFoam")}
    late = {n: _share(shares, n, 0.02, 0.05, "fluid") for n in ("ours-configured", "DPMFoam")}
    h = {n: at(runs[n]["frames"], t_end, "z_mean") for n in ("ours-configured", "DPMFoam")}
    v = {n: at(runs[n]["series"], t_end, "vz") for n in ("ours-configured", "DPMFoam")}
    if None not in list(contacts.values()) + list(late.values()) + list(h.values()) + list(v.values()):
        c = v["DPMFoam"]
        part = None if grid is None or not gap else 1.0 - grid / gap
        # DPMFoam with walls on its x faces on the even grid: what the binning and its symmetry
        # planes leave between the codes (the DEMs' own difference then measured, not assumed).
        left = walls[0] if walls is not None and part is not None else None
        # What the even grid leaves is of the size of the DEMs' own difference without the fluid.
        rest_is_dem = (left is None and part is not None and part >= 1 / 3 and dem_alone is not None
                       and grid <= 1.25 * dem_alone["worst"])
        # A candidate on the even grid that leaves a third of the tutorial grid's difference or less.
        closed = left is not None and fluid_candidates is not None and any(
            rest <= gap / 3 for _, rest, _, _ in fluid_candidates["closes"])
        explained = (spread is not None and spread[0] <= c <= spread[1]) or rest_is_dem or (
            part is not None and part >= 2 / 3) or (left is not None and left <= gap / 3) or closed
        text = (
            ("**What remains.**" if explained else "**What is not explained.**")
            + " Once the lowest layer reaches the wall (the lattice leaves 0.25 mm "
            "under it and 0.5 mm between layers), our bed slows its fall sooner. From 20 to 50 ms our "
            f"contacts carry {contacts['ours-configured']:.2f} of the weight and DPMFoam's "
            f"{contacts['DPMFoam']:.2f}; our fluid carries {late['ours-configured']:.2f} and DPMFoam's "
            f"{late['DPMFoam']:.2f}. At {t_end:g} s our mean velocity is {v['ours-configured']:+.4f} m/s "
            f"against {v['DPMFoam']:+.4f}, and our mean centre height is "
            f"{1e3 * (h['ours-configured'] - h['DPMFoam']):+.1f} mm from DPMFoam's"
            + (f"; our perturbed lattices end at {spread[0]:+.4f} to {spread[1]:+.4f}" if spread is not None else "")
            + ". Both shares differ, so the cause need not be one.")
        if part is not None and part >= 1 / 3:
            text += (f" On perturbed lattices the codes end {gap:.1%} apart on the tutorial's grid and {grid:.1%} on "
                     f"a grid that bins the lattice evenly (above): {part:.0%} of the difference is the tutorial "
                     "grid's binned voidage, which changes from cell to cell where the lattice is uniform, and how "
                     "each fluid answers it (DPMFoam's air channels through the binned voids).")
            if left is not None:
                text += _after_faces(left, walls[1], gap, dem_alone, fluid_candidates, binned)
            elif dem_alone is not None:
                text += (f" Without the fluid the two DEMs differ by up to {dem_alone['worst']:.1%} as the bed packs "
                         f"({dem_alone['end']:.1%} at {t_end:g} s)"
                         + (": what the even grid leaves is of that size, in the packing itself (DPMFoam's "
                            "spring-slider-dashpot, its walls and symmetry planes against our Hertz contact), "
                            "which no run here separates further." if rest_is_dem else
                            f", less than the {grid:.1%} the even grid leaves: the packing itself (DPMFoam's "
                            "spring-slider-dashpot, its walls and symmetry planes against our Hertz contact) may "
                            "account for part of the rest; the remainder was not isolated."))
        elif explained:
            text += (" DPMFoam's end lies inside the spread of our perturbed lattices; the split between "
                     "contacts and fluid above is for the exact lattice.")
        elif moved:
            text += (" Our own run is not converged in the substep count in this phase (above), although the "
                     "substep resolves a Hertz collision in far more steps than it needs (docs/design.md). "
                     "That has to be understood before the contact models (DPMFoam's spring-slider-dashpot "
                     "with a rebound patch model at the walls, our Hertz contact) or the formulations can be "
                     "blamed.")
        elif spread is not None and lattice_ours:
            text += (" DPMFoam's end lies beyond our perturbed lattices too, and DPMFoam on a perturbed lattice "
                     "stays near its exact one: the lattice's symmetry explains only our own exact-lattice run. "
                     + (_left(formulation_not_cause, step_not_cause, contacts_low, interpolation, same_coupling_worse,
                              agree, part is not None and part < 1 / 3)
                        if dem_not_cause else
                        _open_candidates(agree)))
        elif spread is not None:
            text += (" DPMFoam's end lies beyond our perturbed lattices too, so the exact lattice's symmetry "
                     "explains only part of it. " + _open_candidates(agree))
        else:
            text += " " + _open_candidates(agree)
        parts.append(text)
    return "\n\n".join(parts)


def _after_faces(left: float, before: float, gap: float, dem_alone, fluid_candidates=None, binned=None) -> str:
    """What the even grid leaves once DPMFoam's x faces are walls too: ``left`` with walls, ``before``
    with its symmetry planes, ``gap`` on the tutorial's grid (relative differences at the end);
    ``dem_alone`` as ``_dem_alone`` returns it, or None; ``fluid_candidates`` as
    ``_even_grid_candidates`` returns it; ``binned`` as ``_binned_alike`` returns it."""
    text = (f" With walls on DPMFoam's x faces as on ours, the codes end {left:.1%} apart on that grid (above), "
            f"against {before:.1%} with its symmetry planes: the x faces make {max(before - left, 0.0) / gap:.0%} "
            "of the difference in the coupled run")
    faces = dem_alone is not None and dem_alone["faces"]
    if faces:
        text += f", though without the fluid they make most of the DEMs' {dem_alone['worst']:.1%}"
    matched = None if dem_alone is None else dem_alone["faces_worst"]
    if matched is not None and left <= 1.25 * matched:
        return text + (f". The rest, {left:.1%}, is of the size of the DEMs' agreement with the faces matched "
                       f"({matched:.1%}).")
    if faces:
        return text + (f". The rest, {left:.1%}, lies in how the two coupled codes answer the packing bed, their "
                       "fluid solvers and couplings: without the fluid the DEMs agree once the faces are matched "
                       "(above)."
                       + ("".join(f" {cause[0].upper() + cause[1:]} makes most of it at the end: with it changed "
                                  f"the codes end {rest:.1%} apart" + _on_the_way(rest, worst, when) + " (above)."
                                  for cause, rest, worst, when in fluid_candidates["closes"])
                          + (f" With both codes binning, they differ by at most {binned['worst']:.1%} from 10 ms on "
                             f"(at {1e3 * binned['when']:.0f} ms), the packing included: what separates the codes "
                             "on the way is how each hands a sphere its cell's voidage, binned or spread by our "
                             "kernel, not their physics (above)."
                             if binned is not None and binned["worst"] <= gap / 3 else "")
                          if fluid_candidates and fluid_candidates["closes"] else
                          f" It is not {_listed(fluid_candidates['ruled_out'], 'or')} (above), and was not "
                          "isolated further."
                          if fluid_candidates else " It was not isolated further."))
    return text + f". The rest, {left:.1%}, was not isolated."


def _open_candidates(dem_alone: bool) -> str:
    """What is left where the DEM's implementation was not ruled out by another DEM."""
    if dem_alone:
        return ("Without the fluid the two DEMs agree (above), so the contact models are not the cause; the "
                "candidate left is the formulations during the compaction, and it was not isolated.")
    return ("The candidates left are the contact models (DPMFoam's spring-slider-dashpot with a rebound patch "
            "model at the walls, our Hertz contact) and the formulations during the compaction; neither was "
            "isolated.")


DEM_ALONE = ("DPMFoam-perturbed-1+no-drag", "ours-perturbed-1+no-drag")
DEM_ALONE_FACES = "ours-perturbed-1+no-drag+x-symmetry"
EVEN_GRID = ("DPMFoam-perturbed-1+cells-5x25x75", "ours-perturbed-1+cells-5x25x75")
EVEN_GRID_REPEAT = EVEN_GRID[1] + "+repeat-1"  # the same run again: how far two runs of one setup differ


def _dem_alone(runs: Dict[str, dict], t_end: float, gap: float, parts: List[str]):
    """Appends the paragraph on the two DEMs without the fluid; returns ``agree`` (within a third of
    ``gap``), ``worst`` (the largest relative difference from 10 ms on), ``end``, ``faces`` (with DPMFoam's
    x faces stood in for in ours the difference is at most half of ``worst``) and ``faces_worst`` (that
    largest difference, None without the run), or None."""
    peer, ours = (runs.get(n) for n in DEM_ALONE)
    if peer is None or ours is None:
        return None
    times = [r["t"] for r in ours["series"] if r["t"] >= 0.01 - 1e-9]
    diffs = _differences(ours, peer, times)
    a, b = at(ours["series"], t_end, "vz"), at(peer["series"], t_end, "vz")
    if not diffs or a is None or not b:
        return None
    worst, when = max(diffs)
    agree = worst < gap / 3
    xp = runs.get("ours-perturbed-1+no-drag+x-periodic")
    x_diffs = [] if xp is None else [d for d, _ in _differences(xp, peer, times)]
    xs = runs.get(DEM_ALONE_FACES)
    s_diffs = [] if xs is None else _differences(xs, peer, times)
    s_end = None if xs is None else at(xs["series"], t_end, "vz")
    # Most of the DEMs' difference is where DPMFoam's spheres meet its x faces.
    faces = bool(s_diffs) and s_end is not None and max(s_diffs)[0] <= worst / 2
    parts.append(
        "**The DEMs alone.** Both codes ran again without drag (DPMFoam: gravity only; ours: the Di Felice law "
        "with both C_D constants 1e-9, the rest of the coupled step unchanged) on the perturbed-1 lattice: the "
        "bed falls onto the bottom wall and packs under gravity and its contacts alone. The mean velocities "
        f"end at {a:+.4f} (ours) and {b:+.4f} m/s (DPMFoam) at {t_end:g} s ({_pct(a, b)}), against "
        f"{-G * t_end:+.4f} in free fall, and differ by at most {worst:.1%} from 10 ms on (at {1e3 * when:.0f} ms). "
        + _start_offsets(ours, peer)
        + (f"DPMFoam's x faces are symmetry planes, with no wall contact; with periodic x faces in ours "
           f"(*ours-perturbed-1+no-drag+x-periodic*) the difference is at most {max(x_diffs):.1%}. "
           if x_diffs else "")
        + (f"With our x walls moved out by a radius (*{DEM_ALONE_FACES}*), so that a sphere meets one only "
           "when its centre reaches the face and has nothing beyond it, as at DPMFoam's symmetry planes, the "
           f"mean velocities differ by at most {max(s_diffs)[0]:.1%} from 10 ms on (at "
           f"{1e3 * max(s_diffs)[1]:.0f} ms) and end at {s_end:+.4f} m/s ({_pct(s_end, b)}). "
           if s_diffs and s_end is not None else "")
        + (f"So the DEMs, contacts, walls and collision subcycles, agree to within {worst:.1%}, small beside the "
           f"{gap:.1%} between the coupled runs: the contact models are not the cause." if agree else
           f"So the DEMs differ by up to {worst:.1%} once the bed packs, against {gap:.1%} between the coupled "
           "runs at the end, and most of that is where a sphere meets an x face (at its surface in ours, at "
           "its centre in DPMFoam), not the contact laws." if faces else
           f"So the DEMs themselves differ by up to {worst:.1%} once the bed packs, against {gap:.1%} between "
           "the coupled runs at the end."))
    return dict(agree=agree, worst=worst, end=abs(a / b - 1), faces=faces,
                faces_worst=max(s_diffs)[0] if s_diffs else None)


def _differences(run: dict, ref: dict, times) -> List[tuple]:
    """(|v_z of ``run`` / v_z of ``ref`` - 1|, t) at each of ``times`` where both have a value."""
    return [(abs(a / b - 1), t) for t in times
            if (a := at(run["series"], t, "vz")) is not None and (b := at(ref["series"], t, "vz"))]


def _start_offsets(ours: dict, peer: dict) -> str:
    """How far each drag-free run is from free fall at 2 ms (mm/s), or ''."""
    a, b, dt = at(ours["series"], 0.002, "vz"), at(peer["series"], 0.002, "vz"), peer.get("fluid_dt")
    if a is None or b is None or not _number(dt):
        return ""
    return (f"At 2 ms ours is {1e3 * (a + G * 0.002):+.2f} mm/s from free fall, the upward push of the pressure "
            "that starts the air through the bed in the first fluid step (model A's -V grad p), and DPMFoam's "
            f"logged velocity {1e3 * (b + G * (0.002 + dt)):+.2f} mm/s from free fall one fluid step later. ")


def _x_faces(runs: Dict[str, dict], t_end: float, parts: List[str]) -> None:
    """Appends what periodic x faces (DPMFoam's symmetry planes) do to the coupled run, where it was run."""
    xp, base, peer = (runs.get(n) for n in ("ours-perturbed-1+x-periodic", "ours-perturbed-1", "DPMFoam-perturbed-1"))
    if xp is None or base is None or peer is None:
        return
    a, b, c = (at(r["series"], t_end, "vz") for r in (xp, base, peer))
    if None in (a, b, c):
        return
    parts.append("**DPMFoam's symmetry planes.** The coupled run with periodic x faces "
                 f"(*ours-perturbed-1+x-periodic*) ends at {a:+.4f} m/s at {t_end:g} s, against {b:+.4f} with walls "
                 f"({_pct(a, b)}) and {c:+.4f} for DPMFoam ({_pct(a, c)}): "
                 + (f"closer to DPMFoam, by {abs(b - c) - abs(a - c):.4f} m/s." if abs(a - c) < abs(b - c)
                    else "no closer to DPMFoam."))


# DPMFoam with walls on its x faces, as ours, beside ours and DPMFoam with its symmetry planes.
PEER_X_WALLS = (("DPMFoam-perturbed-1+cells-5x25x75+x-walls", "ours-perturbed-1+cells-5x25x75",
                 "DPMFoam-perturbed-1+cells-5x25x75", "on the grid that bins the lattice evenly"),
                ("DPMFoam-perturbed-1+x-walls", "ours-perturbed-1", "DPMFoam-perturbed-1", "on the tutorial's grid"))


def _peer_x_walls(runs: Dict[str, dict], t_end: float, parts: List[str]):
    """Appends the paragraph on DPMFoam with walls on its x faces; returns, on the even grid, the
    codes' relative difference at ``t_end`` with DPMFoam's walls and with its symmetry planes (None
    without those runs)."""
    even, sentences = None, []
    for walls, ours, planes, where in PEER_X_WALLS:
        a, b, c = (_end(runs, n, t_end) for n in (walls, planes, ours))
        if None in (a, b, c) or not a or not b:
            continue
        if walls == PEER_X_WALLS[0][0]:
            even = (abs(c / a - 1), abs(c / b - 1))
        sentences.append(f"{where} (*{walls}*) it ends at {a:+.4f} m/s at {t_end:g} s, against {b:+.4f} with its "
                         f"symmetry planes ({_pct(a, b)}); ours there ends at {c:+.4f}, {_pct(c, a)} from it "
                         f"(against {_pct(c, b)})")
    if sentences:
        joined = "; ".join(sentences)
        parts.append("**DPMFoam with walls on its x faces.** DPMFoam ran again with its x faces made walls for "
                     "the spheres, as ours are: they meet them in its wall contact model, at their surface, not "
                     "their centre. Its air slips along them as before (a no-slip face would pull the air "
                     "velocity its cellPoint interpolation hands the parcels to zero one cell away). "
                     + joined[0].upper() + joined[1:] + ".")
    return even


# A run of either code on the even grid with one candidate cause changed: its name, the cause, how
# the run differs.
EVEN_GRID_CANDIDATES = (("ours-perturbed-1+cells-5x25x75+central", "our air's numerical viscosity",
                         "with central differences for the air's momentum in place of first-order upwinding, whose "
                         "numerical viscosity (about u dx / 2) is hundreds of times air's at these cells"),
                        ("ours-perturbed-1+cells-5x25x75+centroid", "our kernel's smoothing of the voidage",
                         "with the voidage and the drag's reaction binned into the cell holding each centre, as "
                         "DPMFoam bins them, in place of our trilinear kernel"),
                        ("DPMFoam-perturbed-1+cells-5x25x75+x-walls+U-cell",
                         "DPMFoam's interpolation of the air velocity",
                         "with the air velocity of the cell holding each parcel in place of the tutorial's "
                         "cellPoint interpolation, which near its no-slip y walls pulls the velocity a parcel sees "
                         "towards the walls' zero (ours takes the outermost cells' there)"))


PEER_U_CELL = EVEN_GRID_CANDIDATES[2][0]


def _listed(items: List[str], conjunction: str) -> str:
    """``a``, ``a and b``, ``a, b and c`` (with ``conjunction`` for "and")."""
    return ", ".join(items[:-1]) + (f" {conjunction} " if len(items) > 1 else "") + items[-1]


def _largest_difference(run: dict, ref: dict):
    """The largest |v_z of ``run`` / v_z of ``ref`` - 1| from 10 ms on and its time, or (None, None)."""
    diffs = _differences(run, ref, [r["t"] for r in run["series"] if r["t"] >= 0.01 - 1e-9])
    return max(diffs) if diffs else (None, None)


def _on_the_way(end: float, worst, when) -> str:
    """'', or the clause saying the runs that end ``end`` apart were ``worst`` apart at ``when`` (s)."""
    if worst is None or worst <= 2 * end:
        return ""
    return f", though they differ by up to {worst:.1%} on the way (at {1e3 * when:.0f} ms), where the bed packs"


def _even_grid_candidates(runs: Dict[str, dict], t_end: float, parts: List[str]):
    """Appends the paragraph on the even-grid runs with one of ``EVEN_GRID_CANDIDATES`` changed, ours
    against DPMFoam with walls on its x faces there; returns ``closes`` (whether one closes at least half
    of the codes' difference: a list of (cause, the codes' relative difference at the end with it changed,
    their largest from 10 ms on, when)) and
    ``ruled_out`` (the causes of those that do not), or None without the runs."""
    base, peer = _end(runs, EVEN_GRID[1], t_end), _end(runs, PEER_X_WALLS[0][0], t_end)
    found = [(name, cause, words, v) for name, cause, words in EVEN_GRID_CANDIDATES
             if (v := _end(runs, name, t_end)) is not None]
    if base is None or not peer or not found:
        return None
    gap = abs(base - peer)
    sentences, ruled_out, closing, jolts = [], [], [], {}
    for name, cause, words, v in found:
        ours_side = name.startswith("ours-")
        other, ref = (peer, base) if ours_side else (base, peer)  # what v is compared with, and its own run
        c = (gap - abs(v - other)) / gap if gap else 0.0
        apart = abs(v / peer - 1) if ours_side else abs(base / v - 1)  # ours against DPMFoam, one changed
        # The codes' largest difference from 10 ms on with the candidate changed, and when.
        worst, when = (_largest_difference(runs[name], runs[PEER_X_WALLS[0][0]]) if ours_side else
                       _largest_difference(runs[EVEN_GRID[1]], runs[name]))
        jolts[name] = when
        sentences.append(("ours " if ours_side else "DPMFoam ") + f"{words} (*{name}*) ends at {v:+.4f} m/s, "
                         f"{_pct(v, ref)} from its run above and "
                         + (f"{c:.0%} of the way to " + ("DPMFoam" if ours_side else "ours") if c > 0 else
                            f"{apart:.1%} from " + ("DPMFoam" if ours_side else "ours") + ", no closer")
                         + (f" (the codes then at most {worst:.1%} apart from 10 ms on, at {1e3 * when:.0f} ms)"
                            if worst is not None else ""))
        if c < 0.5:
            ruled_out.append(cause)
        else:
            closing.append((cause, apart, worst, when))
    joined = "; ".join(sentences)
    none = "It does not close" if len(found) == 1 else "Neither closes" if len(found) == 2 else "None closes"
    verdict = (none + " the difference: " + _listed(ruled_out, "and")
               + (" is" if len(ruled_out) == 1 else " are") + " not what separates the codes."
               if not closing else "; ".join(f"{cause[0].upper() + cause[1:]} makes most of the difference at "
                                             f"the end: with it changed the codes end {left:.1%} apart"
                                             + _on_the_way(left, worst, when) for cause, left, worst, when in closing)
               + ".")
    # Both binned runs (DPMFoam's always bins) furthest from the other code at one moment, and ours with
    # the kernel not: a layer's step in the binned voidage.
    binned = [jolts.get(n) for n in (EVEN_GRID_CANDIDATES[1][0], PEER_U_CELL)]
    kernel_when = _largest_difference(runs[EVEN_GRID[1]], runs[PEER_X_WALLS[0][0]])[1]
    same_jolt = (None not in binned and abs(binned[0] - binned[1]) <= 0.002 + 1e-9
                 and (kernel_when is None or abs(kernel_when - binned[0]) > 0.002 + 1e-9))
    again = _end(runs, EVEN_GRID_REPEAT, t_end)
    if again:
        worst_again, _ = _largest_difference(runs[EVEN_GRID_REPEAT], runs[EVEN_GRID[1]])
        repeat = (f" Ours run again with nothing changed (*{EVEN_GRID_REPEAT}*) "
                  + ("repeats its first run to the last digit." if not worst_again and again == base else
                     f"ends at {again:+.4f}, {_pct(again, base)} from its first run"
                     + (f" and at most {worst_again:.1%} from it from 10 ms on" if worst_again is not None else "")
                     + ": the runs are not bitwise repeatable, and a change smaller than that is not resolved."))
    else:
        repeat = ""
    parts.append(f"**Candidates on the even grid.** Ours there ends at {base:+.4f} m/s at {t_end:g} s, DPMFoam "
                 f"with walls on its x faces at {peer:+.4f} ({_pct(base, peer)}). With one setting changed, "
                 + joined + ". " + verdict
                 + (f" Ours with the binned voidage is furthest from DPMFoam at the same moment ({1e3 * binned[0]:.0f} "
                    "ms), and ours with the trilinear kernel is not jolted there: the mark of a step in the binned "
                    "voidage, as when a lattice layer's centres cross a cell face together, which the kernel "
                    "spreads over a cell's travel." if same_jolt else "") + repeat)
    return dict(closes=closing, ruled_out=ruled_out)


# Ours with the voidage and drag binned per cell beside DPMFoam with its walls on the x faces and
# the cell's air velocity: each sphere sees its own cell's voidage and air in both codes.
BINNED_ALIKE_CENTRAL = "ours-perturbed-1+centroid+central"  # ours binned on the tutorial's grid, not upwinded
BINNED_ALIKE = ((EVEN_GRID_CANDIDATES[1][0], PEER_U_CELL, "on the even grid"),
                ("ours-perturbed-1+centroid", "DPMFoam-perturbed-1+x-walls+U-cell", "on the tutorial's grid"))

# The (DPMFoam run, our run) pairs the rows compare at the end, after the perturbed-lattice rows,
# with what the pair shares.
PAIRS = ((EVEN_GRID, "on a grid that bins the lattice evenly (5 x 25 x 75)"),
         (DEM_ALONE, "without drag, the DEMs alone"),
         ((DEM_ALONE[0], DEM_ALONE_FACES), "without drag, our x walls a radius out (a sphere meets them at its "
                                           "centre, as DPMFoam's symmetry planes)"),
         (PEER_X_WALLS[0][:2], "on the even grid, walls on DPMFoam's x faces as on ours"),
         (PEER_X_WALLS[1][:2], "on the tutorial's grid, walls on DPMFoam's x faces as on ours"),
         ((PEER_U_CELL, EVEN_GRID[1]), "on the even grid, walls on DPMFoam's x faces and its air velocity from the "
                                       "cell holding each parcel"),
         ((BINNED_ALIKE[1][1], "ours-perturbed-1"), "on the tutorial's grid, walls on DPMFoam's x faces and its air "
                                                    "velocity from the cell holding each parcel"),
         *(((peer, ours), f"{where}, both binning (our centroid kernel; DPMFoam's x faces walls, its air velocity "
                          "the cell's)") for ours, peer, where in BINNED_ALIKE))


def crossings(run: dict, share: float = 0.2) -> List[tuple]:
    """(t, share before, share after) for each sample interval in which ``share`` or more of the
    spheres left the layer of cells their centre started in (the series' ``crossed``), or []."""
    rows = [r for r in run["series"] if _number(r.get("crossed"))]
    return [(b["t"], a["crossed"], b["crossed"]) for a, b in zip(rows, rows[1:])
            if b["crossed"] - a["crossed"] >= share]


def _jolted(run: dict, t: float) -> bool:
    """Whether the run's mean v_z changes over the sample interval ending at ``t`` by less than half
    the mean change over the intervals either side: its fall slowed abruptly there."""
    v = [at(run["series"], t + k * 0.002, "vz") for k in (-2, -1, 0, 1)]
    if None in v:
        return False
    return v[2] - v[1] > 0.25 * ((v[1] - v[0]) + (v[3] - v[2]))


def _binned_alike(runs: Dict[str, dict], t_end: float, parts: List[str]):
    """Appends the paragraph on the codes run alike, both binning (``BINNED_ALIKE``); returns, on the
    even grid, the codes' largest relative difference from 10 ms on and when, or None."""
    sentences, even = [], None
    for ours, peer, where in BINNED_ALIKE:
        a, b = _end(runs, ours, t_end), _end(runs, peer, t_end)
        if a is None or not b:
            continue
        worst, when = _largest_difference(runs[ours], runs[peer])
        if worst is None:
            continue
        if ours == BINNED_ALIKE[0][0]:
            even = dict(worst=worst, when=when)
        sentences.append(f"{where} (*{ours}* beside *{peer}*) they end at {a:+.4f} and {b:+.4f} m/s at {t_end:g} s "
                         f"({_pct(a, b)}) and differ by at most {worst:.1%} from 10 ms on (at {1e3 * when:.0f} ms)")
    if not sentences:
        return None
    text = ("**Both codes binning.** With our voidage and drag binned per cell and DPMFoam's air velocity taken "
            "from the cell (its x faces walls), each sphere sees its own cell's voidage and air in both codes. "
            + "; ".join(sentences)[0].upper() + "; ".join(sentences)[1:] + ".")
    crossed = crossings(runs[BINNED_ALIKE[0][0]]) if BINNED_ALIKE[0][0] in runs else []
    kernel_when = (_largest_difference(runs[EVEN_GRID[1]], runs[PEER_U_CELL])[1]
                   if EVEN_GRID[1] in runs and PEER_U_CELL in runs else None)
    if crossed:
        shares = [f"{after - before:.0%}" + (" more" if k else " of the spheres")
                  + f" between {1e3 * (t - 0.002):.0f} and {1e3 * t:.0f} ms"
                  for k, (t, before, after) in enumerate(crossed)]
        text += (" In the binned run on the even grid the centres leave the layer of cells they started in all but "
                 "together, " + _listed(shares, "and") + ": the lattice's layers, two to a 6 mm cell, reach the "
                 "faces together, and the binned voidage and drag change in steps as they cross.")
        binned_slow = all(n in runs and _jolted(runs[n], t) for n in (BINNED_ALIKE[0][0], PEER_U_CELL)
                          for t, _, _ in crossed)
        kernel_slow = EVEN_GRID[1] in runs and any(_jolted(runs[EVEN_GRID[1]], t) for t, _, _ in crossed)
        at_crossing = kernel_when is not None and any(abs(kernel_when - t) <= 0.002 + 1e-9 for t, _, _ in crossed)
        if binned_slow and not kernel_slow:
            text += (" Both binned runs, ours and DPMFoam's, slow their fall abruptly in "
                     + ("that interval" if len(crossed) == 1 else "each of these intervals")
                     + "; ours with the trilinear kernel does not"
                     + (f", and it is furthest from this DPMFoam run at {1e3 * kernel_when:.0f} ms"
                        if at_crossing else "")
                     + ": the kernel spreads each sphere over its cell's travel.")
    tut_cell, tut_walls = BINNED_ALIKE[1][1], PEER_X_WALLS[1][0]
    a, b, c = (_end(runs, n, t_end) for n in ("ours-perturbed-1", tut_cell, tut_walls))
    if None not in (a, b, c) and b and c:
        away = abs(a / b - 1) > abs(a / c - 1)
        binned_tut = _end(runs, BINNED_ALIKE[1][0], t_end)
        text += (" On the tutorial's grid the cell's air velocity moves DPMFoam " + ("away from" if away else "towards")
                 + f" ours: ours with its kernel (*ours-perturbed-1*) ends {_pct(a, b)} from it, against "
                 f"{_pct(a, c)} from DPMFoam with x walls and cellPoint"
                 + (f", and binning alike leaves the codes {_pct(binned_tut, b)} apart" if binned_tut else "")
                 + (". There the binned voids, through which DPMFoam's air channels (below), matter more than the "
                    "interpolation: with the cell's velocity a parcel sees its own cell's channel or still air, with "
                    "cellPoint a blend of its neighbours' (how the air crosses the bed, below)." if away else "."))
        central = _end(runs, BINNED_ALIKE_CENTRAL, t_end)
        if binned_tut and central and binned_tut != b:
            closed = 1 - abs(central / b - 1) / abs(binned_tut / b - 1)
            text += (f" Ours binning with central advection as well (*{BINNED_ALIKE_CENTRAL}*), which on the "
                     "exact lattice spreads the binned air at 10 ms as much as DPMFoam handed its cell's air does "
                     "(below), ends at "
                     f"{central:+.4f} m/s, {_pct(central, b)} from that DPMFoam run against {_pct(binned_tut, b)} "
                     "with upwinding: on the tutorial's grid the air's spread "
                     + ("is not what keeps the binned codes apart." if closed < 0.25 else
                        f"makes {closed:.0%} of what keeps the binned codes apart."))
    parts.append(text)
    return even


def _even_grid(runs: Dict[str, dict], t_end: float, gap: float, parts: List[str]):
    """Appends the paragraph on the grid that bins the tutorial's lattice evenly; returns the codes'
    relative difference at ``t_end`` there (``gap``: on the tutorial's grid), None without those runs."""
    peer, ours = (runs.get(n) for n in EVEN_GRID)
    if peer is None or ours is None:
        return None
    a, b = at(ours["series"], t_end, "vz"), at(peer["series"], t_end, "vz")
    a20, b20 = at(ours["series"], 0.02, "vz"), at(peer["series"], 0.02, "vz")
    if a is None or not b:
        return None
    seen = peer.get("initial_alphac", {})
    spread = (f" (its spheres see {seen['min']:.3f} to {seen['max']:.3f}, the higher in the bed's top layer)"
              if _number(seen.get("min")) and _number(seen.get("max")) else "")
    even = abs(a / b - 1)
    part = 1.0 - even / gap if gap else 0.0  # the share of the tutorial grid's difference the grid removes
    parts.append(
        "**A grid that bins the lattice evenly.** The tutorial's 5 mm cells hold one or two lattice layers "
        "(3 mm apart) in z and in y, and two or three columns in x, so DPMFoam's binned voidage starts at "
        "0.48 to 0.91 where the lattice is uniform. On 5 x 25 x 75 cells (3 x 6 x 6 mm, each holding one "
        "column by two by two layers) binning gives every bed cell the lattice's own voidage, 0.697"
        + spread + ". There, on the perturbed-1 lattice, ours ends at "
        f"{a:+.4f} m/s at {t_end:g} s and DPMFoam at {b:+.4f} ({_pct(a, b)}, against {gap:.1%} on the "
        "tutorial's grid)"
        + (f"; at 20 ms {a20:+.4f} against {b20:+.4f} ({_pct(a20, b20)})" if a20 is not None and b20 else "")
        + (f". DPMFoam's own end moves by {_pct(b, b_tut)} with the grid (from {b_tut:+.4f}), ours by "
           f"{_pct(a, a_tut)} (from {a_tut:+.4f})"
           if None not in (a_tut := _end(runs, "ours-perturbed-1", t_end),
                           b_tut := _end(runs, "DPMFoam-perturbed-1", t_end)) else "")
        + ". " + ("So most of the difference on the tutorial's grid comes from the voidage's cell-to-cell "
                  "variation there, which the physical problem does not have." if part >= 2 / 3 else
                  f"So the binned voidage's cell-to-cell variation on the tutorial's grid, which the physical "
                  f"problem does not have, makes {part:.0%} of the difference there." if part >= 1 / 3 else
                  "So the binned voidage's cell-to-cell variation is not what separates the codes."))
    return even


def _end(runs: Dict[str, dict], name: str, t: float):
    """Mean v_z at ``t`` of run ``name``, None where it is missing."""
    return at(runs[name]["series"], t, "vz") if name in runs else None


def _air(result: dict) -> str:
    """The table of how the air crosses the bed (the JSON's ``air``, written by ``--air-at``), or ''."""
    air = result.get("air")
    if not isinstance(air, dict) or not air:
        return ""

    def speed(x):
        return "-" if not _number(x) else f"{x:.2f}"

    lines = ["| run | t (s) | voidage in the bed | air speed, mean (std) | cells < 0.6: count, speed | "
             "cells > 0.8: count, speed |", "|---|---|---|---|---|---|"]
    for name, a in air.items():
        lines.append(f"| {name} | {a['t']:g} | {a['alpha_min']:.2f}-{a['alpha_max']:.2f} | {a['uz_mean']:.2f} "
                     f"({a['uz_std']:.2f}) | {a['dense_cells']}, {speed(a['dense_uz'])} | "
                     f"{a['loose_cells']}, {speed(a['loose_uz'])} |")
    text = ("**How the air crosses the bed.** Short runs of each code (`--air-at`), the interstitial vertical "
            "air speed (m/s) at the cell centres of the layers below 0.25 m, over all of them and over the cells "
            "denser than 0.6 and looser than 0.8 voidage:\n\n" + "\n".join(lines))
    peer, cen = air.get("DPMFoam"), air.get("ours-centroid")
    if peer and cen and _number(peer.get("dense_uz")) and _number(peer.get("loose_uz")) \
            and _number(cen.get("dense_uz")) and _number(cen.get("loose_uz")):
        text += ("\n\nIn DPMFoam the air all but stops in the dense cells "
                 f"({peer['dense_uz']:.2f} m/s) and runs at {peer['loose_uz']:.2f} m/s through the loose ones: it "
                 "channels through the voids that binning a 3 mm lattice into 5 mm cells makes in a uniform bed. "
                 f"Ours on the same binned voidage (*ours-centroid*) carries {cen['dense_uz']:.2f} and "
                 f"{cen['loose_uz']:.2f} m/s there, and on its own kernel a nearly uniform flow.")
        text += _air_alike(air, peer, cen)
    even = air.get("DPMFoam-cells-5x25x75")
    if peer and even:
        text += (f" On the grid that bins the lattice evenly DPMFoam's bed has one voidage "
                 f"({even['alpha_min']:.3f}) and its air a nearly uniform speed ({even['uz_mean']:.2f} m/s, "
                 f"spread {even['uz_std']:.2f}, against {peer['uz_std']:.2f} on the tutorial's grid): the "
                 "channels were the binning's.")
    return text


def _air_alike(air: dict, peer: dict, cen: dict) -> str:
    """What the runs that hand each parcel its own cell's air (*DPMFoam-U-cell*) and advect ours
    without upwinding (*ours-centroid+central*) say of the two fluids' answers to the binned voidage;
    without them, that it was not isolated."""
    cell, central = air.get("DPMFoam-U-cell"), air.get("ours-centroid+central")
    keys = ("dense_uz", "loose_uz", "uz_std")
    if not (cell and central and all(_number(x.get(k)) for x in (cell, central) for k in keys)):
        return " Why the two solvers answer the same binned voidage so differently was not isolated."

    def gap(a, b):
        return max(abs(a[k] - b[k]) for k in ("dense_uz", "loose_uz"))

    return (f" Two runs take that apart. DPMFoam with the air velocity of the cell holding each parcel "
            f"(*DPMFoam-U-cell*) carries {cell['dense_uz']:.2f} m/s in the dense cells and {cell['loose_uz']:.2f} "
            f"in the loose ones (spread {cell['uz_std']:.2f}, against {peer['uz_std']:.2f} with cellPoint): with "
            "cellPoint a parcel in a dense cell is handed a blend that includes its faster neighbours' air, "
            "and the reaction of its drag, taken in its own cell, goes on slowing that cell's air after the "
            "cell's own air has all but stopped (the mechanism inferred, not measured). Ours on the binned "
            "voidage with central differences for the air's momentum (*ours-centroid+central*) carries "
            f"{central['dense_uz']:.2f} and {central['loose_uz']:.2f} m/s (spread {central['uz_std']:.2f}, against "
            f"{cen['uz_std']:.2f} with first-order upwinding): upwinding's numerical viscosity, about u dx / 2, "
            "smooths the air from cell to cell. Run alike, each parcel handed its own cell's air and neither "
            f"fluid upwinded to first order, the spreads are {central['uz_std']:.2f} (ours) and "
            f"{cell['uz_std']:.2f} m/s (DPMFoam), and the dense and loose cells' speeds are "
            f"{gap(cell, central):.2f} m/s apart at most, against {gap(cell, cen):.2f} with only DPMFoam's "
            f"interpolation changed and {gap(peer, cen):.2f} with each code's own settings. So the channelling "
            "in DPMFoam's tutorial run is mostly cellPoint's blend over the binned voids, our upwinding narrows "
            "the binned flow's spread, and what is left between the two fluids' answers (the dense and loose "
            "cells' speeds) was not isolated.")


def _substep_count(name: str):
    """N of a run named ``...+substeps-N``, else None."""
    tail = name.rsplit("+substeps-", 1)
    return int(tail[1]) if len(tail) == 2 and tail[1].isdigit() else None


def _left(formulation_not_cause: bool, step_not_cause: bool, early: bool, interpolation=None,
          same_coupling_worse: bool = False, dem_alone: bool = False, even_grid: bool = False) -> str:
    """What remains once LIGGGHTS as our DEM has ended near ours, given what the other variants found
    (``dem_alone``: the two DEMs agree without the fluid; ``even_grid``: an evenly binning grid left the
    difference nearly as it is)."""
    text = "LIGGGHTS as our DEM ends near ours, so the DEM's implementation is not the cause either. "
    ruled = (["DPMFoam's formulation (model B) in our code"] * formulation_not_cause
             + ["ours at DPMFoam's DEM step"] * step_not_cause)
    if ruled:
        text += " and ".join(ruled) + (" end near ours as well. " if len(ruled) > 1 else " ends near ours as well. ")
    if dem_alone:
        text += "Without the fluid the two DEMs agree (above), so neither contact model is the cause. "
    left = [] if dem_alone else [
        "DPMFoam's contact model (its spring-slider-dashpot, its rebound walls) against the Hertz law both "
        "our DEMs use"]
    if not step_not_cause:
        left.append("its collision subcycles")
    if not formulation_not_cause:
        left.append("the formulations during the compaction (DPMFoam's model B, our model A)")
    if even_grid:
        left.append("the two codes' fluid solvers, which differ as much on a grid where the binned voidage is "
                    "uniform (above)")
    elif same_coupling_worse:
        left.append("the two codes' fluid solvers (DPMFoam's PIMPLE on collocated cells, our projection on a "
                    "staggered grid) and how each answers a voidage that changes from cell to cell: with the "
                    "same coupling, the cell's voidage and velocity in both, they differ more, so the kernel is "
                    "not what separates them"
                    + (", and the falling phase shows the difference beginning" if early else ""))
    else:
        left.append("the two codes' fluid solvers and how each hands the fluid to the particles (DPMFoam: "
                    "the cell-binned voidage and the fluid velocity interpolated cell-to-point, a PIMPLE "
                    "solver; ours: the trilinear kernel and a projection)"
                    + (", where the falling phase shows the difference beginning" if early else ""))
    listed = left[0] if len(left) == 1 else "; ".join(left[:-1]) + "; and " + left[-1]
    return (text + ("The candidate left is " if len(left) == 1 else "The candidates left are ") + listed + "."
            + (f" DPMFoam's own end moves by {interpolation[0]:.1%} with its air-velocity interpolation alone "
               "(above)." if interpolation is not None else "")
            + " None of them was isolated.")


# The runs the figure names, with their styles: each code on the tutorial's lattice and on
# perturbed lattice 1, on the even grid, without drag, and with the x faces matched. The other
# variants are drawn thin and grey, unnamed: with all of them named the legend hid the axes.
PLOT_STYLES = {
    "DPMFoam": dict(color="k", lw=2), "ours-configured": dict(color="tab:blue", lw=2),
    "DPMFoam-perturbed-1": dict(color="k", ls="--", lw=1.2), "ours-perturbed-1": dict(color="tab:blue", ls="--"),
    EVEN_GRID[0]: dict(color="tab:red", lw=1.5), EVEN_GRID[1]: dict(color="tab:orange", lw=1.5),
    PEER_X_WALLS[0][0]: dict(color="tab:red", ls=":", lw=1.5), PEER_X_WALLS[1][0]: dict(color="k", ls=":", lw=1.2),
    DEM_ALONE[0]: dict(color="tab:green", lw=1.5), DEM_ALONE[1]: dict(color="tab:olive", lw=1.5),
    DEM_ALONE_FACES: dict(color="tab:olive", ls=":", lw=1.5),
    PEER_U_CELL: dict(color="tab:purple", lw=1.5), BINNED_ALIKE[0][0]: dict(color="tab:orange", ls=":", lw=1.5),
}


def plot(result: dict, path: str) -> str:
    """Mean vertical velocity, pressure drop and bed height against time, one line per run (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfddem_jax.plot import save_png

    fig, axes = plt.subplots(1, 3, figsize=(13, 5.2))
    runs = result["runs"]
    # The named runs last, so that the grey ones lie under them.
    order = [n for n in runs if n not in PLOT_STYLES] + [n for n in PLOT_STYLES if n in runs]
    for name in order:
        run = runs[name]
        named = name in PLOT_STYLES
        st = dict(PLOT_STYLES[name], label=name) if named else dict(color="0.75", lw=0.7)
        s = run["series"]
        axes[0].plot([0.0] + [r["t"] for r in s], [0.0] + [r["vz"] for r in s], **st)
        m = [r for r in s if r.get("dp_mean") is not None]
        if m:
            axes[1].plot([r["t"] for r in m], [r["dp_mean"] for r in m], **st)
        f = run["frames"]
        axes[2].plot([r["t"] for r in f], [r["h90"] for r in f], marker="o" if named else None, ms=3,
                     **dict(st, label=None))
    t = [r["t"] for r in runs["ours-configured"]["series"]]
    axes[0].plot([0.0] + t, [0.0] + [-G * x for x in t], ":", color="gray", label="free fall")
    axes[1].axhline(result["bed_weight_per_area_pa"], color="gray", ls=":", label="suspended bed + air column")
    axes[0].plot([], [], color="0.75", lw=0.7, label="other variants")
    axes[0].set(xlabel="t (s)", ylabel="mean particle v_z (m/s)")
    axes[1].set(xlabel="t (s)", ylabel="pressure drop, 2 ms means (Pa)")
    axes[2].set(xlabel="t (s)", ylabel="bed height, 90th percentile (m)")
    for ax in axes:
        ax.grid(alpha=0.3)
    handles, labels = [], []
    for ax in axes[:2]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7, frameon=False)
    fig.suptitle(result.get("problem", "Goldschmidt column"), fontsize=9)
    fig.tight_layout(rect=(0, 0.2, 1, 1))
    save_png(fig, path)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main()
