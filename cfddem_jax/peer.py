"""A peer on the same problem: the Goldschmidt column beside OpenFOAM's DPMFoam.

``benchmarks/goldschmidt_peer.py`` runs DPMFoam's "Goldschmidt" tutorial and
``bench.goldschmidt_config`` (the same 24,750 spheres at the same centres, air, inlet 1.875 m/s,
grid, fluid step and DEM substeps; DPMFoam's ErgunWenYu drag is our Gidaspow) and writes one JSON
file. DPMFoam takes about an hour on two cores for 0.1 s, so ``cfddem validate --peer FILE`` reads
a finished comparison instead of running it: :func:`section` turns the file into the report's
section (rows reported, not judged: a peer is neither the model nor an experiment), and
:func:`plot` draws its figure.

The JSON (``runs``: ``DPMFoam``, ``ours-configured`` and optional variants, each with ``series``,
every sampling interval: ``t`` (s), ``vz`` (mean vertical particle velocity, m/s), ``dp_mean``
(pressure drop inlet to outlet averaged over the interval, Pa); and ``frames`` at write times with
``h90``, ``h99``, ``z_mean`` (sphere-centre heights, m) and ``dp``) is described in the script.
"""

from __future__ import annotations

import json
import os
from typing import Dict, List

from .validation import PEER, Row, Section

G = 9.81  # m/s^2, the tutorial's gravity
REQUIRED_RUNS = ("DPMFoam", "ours-configured")
ROW_TIMES = (0.002, 0.01, 0.02, 0.05, 0.1)  # s: the start, the falling phase, the end


class PeerFileError(ValueError):
    """A comparison file that cannot be read; the message names the file and what is wrong."""


def load(path: str) -> dict:
    """The comparison written by ``benchmarks/goldschmidt_peer.py``, checked for what the report needs."""
    if not os.path.isfile(path):
        raise PeerFileError(f"--peer {path}: no such file (write it with benchmarks/goldschmidt_peer.py)")
    try:
        with open(path) as f:
            result = json.load(f)
    except (OSError, ValueError) as e:
        raise PeerFileError(f"--peer {path}: not a comparison JSON ({e})") from None
    runs = result.get("runs") if isinstance(result, dict) else None
    missing = [name for name in REQUIRED_RUNS if not isinstance(runs, dict) or name not in runs]
    if missing:
        raise PeerFileError(f"--peer {path}: runs {', '.join(missing)} missing (it needs {', '.join(REQUIRED_RUNS)})")
    for name, run in runs.items():
        if not run.get("series") or not run.get("frames"):
            raise PeerFileError(f"--peer {path}: run {name} has no series or frames")
    if "bed_weight_per_area_pa" not in result:
        raise PeerFileError(f"--peer {path}: bed_weight_per_area_pa missing")
    return result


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
    are equal, so this is the mean upward force over the weight). The fluid's share is the
    interval's pressure drop less the air column's weight over the bed weight per area: the
    column's momentum balance (the air's inertia is negligible) makes the pressure drop times the
    cross-section the fluid's total force on the particles, in either formulation. ``contacts``
    (the bottom wall through the packed layers) is the rest.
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


def _mean_over(rows: List[dict], t0: float, t1: float, key: str):
    vals = [r[key] for r in rows if t0 - 1e-9 < r["t"] <= t1 + 1e-9 and key in r]
    return sum(vals) / len(vals) if vals else None


def _row(quantity: str, ours, theirs) -> Row:
    err = abs(ours - theirs) / abs(theirs) if theirs else None
    return Row(quantity, ours, theirs, "reported", None, err, "DPMFoam", PEER)


def section(path: str) -> Section:
    """The report's section of a finished comparison (see the module docstring)."""
    result = load(path)
    runs = result["runs"]
    ours, peer = runs["ours-configured"], runs["DPMFoam"]
    rows = []
    for t in ROW_TIMES:
        a, b = at(ours["series"], t, "vz"), at(peer["series"], t, "vz")
        if a is not None and b is not None:
            rows.append(_row(f"mean particle v_z at t = {t:g} s (m/s)", a, b))
    for t in (0.01, 0.05, 0.1):
        a, b = at(ours["series"], t, "dp_mean"), at(peer["series"], t, "dp_mean")
        if a is not None and b is not None:
            rows.append(_row(f"pressure drop, interval mean to t = {t:g} s (Pa)", a, b))
    t_end = ours["frames"][-1]["t"]
    for key, what in (("h90", "bed height, 90th percentile of centres"), ("z_mean", "mean centre height")):
        a, b = at(ours["frames"], t_end, key), at(peer["frames"], t_end, key)
        if a is not None and b is not None:
            rows.append(_row(f"{what} at t = {t_end:g} s (m)", a, b))
    bed = result["bed_weight_per_area_pa"]
    air = result.get("air_column_pa", 0.0)
    shares = {name: weight_shares(run, bed - air, air) for name, run in runs.items()}
    data = dict(result=result, shares=shares)
    return Section("dpmfoam-goldschmidt", "Against a peer: DPMFoam's Goldschmidt column", rows, data=data,
                   notes=_notes(result, shares))


def _fmt_share(shares, name, t0, t1, key):
    v = _mean_over(shares.get(name, []), t0, t1, key)
    return "-" if v is None else f"{v:.2f}"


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
        "compilation included). Made by `python benchmarks/goldschmidt_peer.py`; the report reads its JSON.",
        "**Mean vertical particle velocity** (m/s):\n\n" + table(dict(runs, **{"free fall": free}), times, "vz",
                                                                 "{:+.4f}"),
        "**Pressure drop** inlet to outlet, averaged over each 2 ms interval (Pa; DPMFoam: the inlet patch's "
        "area average every step, ours: the inlet cells' pressure extrapolated to the face every tenth step). "
        f"The suspended bed plus the air column is {result['bed_weight_per_area_pa']:.0f} Pa:\n\n"
        + table(runs, times, "dp_mean", "{:.0f}"),
        "**Bed height** (m), the 90th percentile of the sphere centres:\n\n"
        + table(runs, [f["t"] for f in ours["frames"]], "h90", "{:.4f}"),
    ]
    spans = [(0.0, 0.02), (0.02, 0.05), (0.05, t_end)]
    lines = ["| interval (s) | " + " | ".join(f"{n}: carried / fluid / contacts" for n in ("DPMFoam", "ours-configured"))
             + " |", "|---|---|---|"]
    for t0, t1 in spans:
        if t1 > t_end + 1e-9 or t1 <= t0:
            continue
        cells = ["/".join(_fmt_share(shares, n, t0 + 1e-6, t1, k) for k in ("carried", "fluid", "contacts"))
                 for n in ("DPMFoam", "ours-configured")]
        lines.append(f"| {t0:g}-{t1:g} | " + " | ".join(cells) + " |")
    notes.append("**Who carries the weight** (share of the bed's buoyant weight, interval means): *carried* from "
                 "the mean particle acceleration, *fluid* from the pressure drop (the column's momentum balance "
                 "makes it the fluid's whole force on the particles in either formulation), *contacts* the rest "
                 "(the bottom wall through the packed layers):\n\n" + "\n".join(lines))
    notes.append(_explanation(result))
    return notes


def _explanation(result: dict) -> str:
    runs = result["runs"]
    ours, peer = runs["ours-configured"], runs["DPMFoam"]
    parts = [
        "**The formulations.** DPMFoam solves the fluid with the whole pressure gradient and gives the "
        "particles drag and gravity only; its ErgunWenYu force on one sphere is exactly our Gidaspow force "
        "divided by the voidage (the form for particles that do not feel -V grad p). Ours gives the fluid "
        "-eps grad p and the particles drag plus -V grad p. In a bed where the fluid is in balance the two "
        "give each sphere the same force at the same slip, so the formulation is not expected to move "
        "the mean velocity by more than a few per cent."]
    face = runs.get("ours-face-velocity")
    if face is not None:
        a = [at(face["series"], t, "vz") for t in (0.01, 0.02)]
        b = [at(ours["series"], t, "vz") for t in (0.01, 0.02)]
        c = [at(peer["series"], t, "vz") for t in (0.01, 0.02)]
        if None not in a + b + c:
            parts.append(
                "**The factor of two in the falling phase was the inlet.** DPMFoam's inlet "
                "(interstitialInletVelocity) lets a superficial 1.875 m/s in. Ours used to set the fluid velocity "
                "on the inlet face, which let in eps times that through the bed's lowest cells (about 1.3 m/s at "
                "the start). The variant *ours-face-velocity* holds the inflow at that old value and falls at "
                f"{a[0]:+.4f} and {a[1]:+.4f} m/s at 10 and 20 ms, against {c[0]:+.4f} and {c[1]:+.4f} for "
                f"DPMFoam. Ours as configured, with the superficial inlet, falls at {b[0]:+.4f} and {b[1]:+.4f}: "
                f"{abs(b[1] / c[1] - 1):.0%} from DPMFoam at 20 ms.")
    t_end = ours["series"][-1]["t"]
    cen = runs.get("ours-centroid")
    if cen is not None:
        a, b, c = ([at(r["series"], t, "vz") for t in (0.01, t_end)] for r in (cen, ours, peer))
        seen = peer.get("initial_alphac", {}).get("mean_seen")
        ours_seen = ours.get("initial_eps", {}).get("mean_seen")
        if None not in a + b + c:
            parts.append(
                "**The voidage each drag sees.** DPMFoam bins particle volume into the cell holding each centre; "
                "the tutorial's lattice against its 5 mm cells makes layers of 0.48 to 0.91"
                + (f", and the spheres see {seen:.3f} on average at the start (ours, trilinear: {ours_seen:.3f}). "
                   if seen and ours_seen else ". ")
                + "The variant *ours-centroid* bins the same way (coupling.kernel = centroid). It falls at "
                f"{a[0]:+.4f} m/s at 10 ms and {a[1]:+.4f} at {t_end:g} s, against {b[0]:+.4f} and {b[1]:+.4f} "
                f"(trilinear) and {c[0]:+.4f} and {c[1]:+.4f} (DPMFoam). Binning raises the drag the spheres "
                "see while the bed falls clear of the wall (the dense-bed drag is convex in the voidage), "
                "which takes ours further from DPMFoam, and it leaves the end where the trilinear run is. "
                "So the binned voidage does not explain the difference.")
    for name, label in (("ours-substeps-24", "twice the DEM substeps (24)"),
                        ("ours-no-kick", "the pressure-increment kick off (coupling.pressure_kick = false)")):
        var = runs.get(name)
        if var is not None:
            a, b, c = (at(r["series"], t_end, "vz") for r in (var, ours, peer))
            if None not in (a, b, c):
                side = "closer to" if abs(a - c) < abs(b - c) else "further from"
                parts.append(f"With {label} our mean velocity at {t_end:g} s is {a:+.4f} m/s against {b:+.4f}: "
                             f"{abs(a / b - 1):.1%} {side} DPMFoam's {c:+.4f}.")
    air = result.get("air_column_pa", 0.0)
    shares = {n: weight_shares(r, result["bed_weight_per_area_pa"] - air, air) for n, r in (("ours", ours),
                                                                                          ("peer", peer))}
    contacts = {n: _mean_over(v, 0.02 + 1e-6, 0.05, "contacts") for n, v in shares.items()}
    fluid = {n: _mean_over(v, 0.02 + 1e-6, 0.05, "fluid") for n, v in shares.items()}
    h = {n: at(r["frames"], t_end, "z_mean") for n, r in (("ours", ours), ("peer", peer))}
    v = {n: at(r["series"], t_end, "vz") for n, r in (("ours", ours), ("peer", peer))}
    if None not in list(contacts.values()) + list(fluid.values()) + list(h.values()) + list(v.values()):
        parts.append(
            "**What is not explained.** Until about 20 ms, while the bed falls clear of the wall (the "
            "tutorial's lattice leaves 0.5 mm between layers and 0.25 mm above the wall), the two codes "
            "hand the fluid the same share of the weight within a few hundredths. From then on our bed "
            f"slows its fall sooner: from 20 to 50 ms our contacts carry {contacts['ours']:.2f} of the weight "
            f"and DPMFoam's {contacts['peer']:.2f}, our fluid {fluid['ours']:.2f} and DPMFoam's "
            f"{fluid['peer']:.2f}. At {t_end:g} s our mean velocity is {v['ours']:+.4f} m/s against "
            f"{v['peer']:+.4f}, and our mean centre height {1e3 * (h['ours'] - h['peer']):+.1f} mm from "
            "DPMFoam's. Contact parameters are the tutorial's: friction 0.10 between spheres and 0.09 at "
            "the walls (with 0.52 instead, our mean velocity moved by about 1%). Both shares differ, so the "
            "cause need not be one. Two candidates remain, neither isolated: the contact models (DPMFoam's "
            "spring-slider-dashpot with its own damping and a rebound patch model at the walls, our Hertz "
            "contact with restitution 0.97), which decide how fast the compaction front climbs from the wall "
            "and how dense the bed is behind it; and the two formulations during the compaction, where the "
            "fluid is far from the balance in which they agree.")
    return "\n\n".join(parts)


def plot(result: dict, path: str) -> str:
    """Mean vertical velocity, pressure drop and bed height against time, one line per run (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plot import save_png

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    styles = {"DPMFoam": dict(color="k", lw=2), "ours-configured": dict(color="tab:blue"),
              "ours-face-velocity": dict(color="tab:red"), "ours-centroid": dict(color="tab:green"),
              "ours-substeps-24": dict(color="tab:purple", ls="--"), "ours-no-kick": dict(color="tab:orange", ls="--")}
    for name, run in result["runs"].items():
        st = styles.get(name, {})
        s = run["series"]
        axes[0].plot([0.0] + [r["t"] for r in s], [0.0] + [r["vz"] for r in s], label=name, **st)
        m = [r for r in s if r.get("dp_mean") is not None]
        if m:
            axes[1].plot([r["t"] for r in m], [r["dp_mean"] for r in m], label=name, **st)
        f = run["frames"]
        axes[2].plot([r["t"] for r in f], [r["h90"] for r in f], "o-", label=name, **st)
    t = [r["t"] for r in result["runs"]["ours-configured"]["series"]]
    axes[0].plot([0.0] + t, [0.0] + [-G * x for x in t], ":", color="gray", label="free fall")
    axes[1].axhline(result["bed_weight_per_area_pa"], color="gray", ls=":", label="bed weight / area")
    axes[0].set(xlabel="t (s)", ylabel="mean particle v_z (m/s)")
    axes[1].set(xlabel="t (s)", ylabel="pressure drop, 2 ms means (Pa)")
    axes[2].set(xlabel="t (s)", ylabel="bed height, 90th percentile (m)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(result.get("problem", "Goldschmidt column"), fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return path
