"""The validation report: ``report.md`` with PASS/FAIL tables, PNG figures and ``results.json``."""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from typing import List

import numpy as np

from ..correlations import ergun_pressure_gradient, garside_al_dibouni_n, kozeny_carman_pressure_gradient
from ..plot import save_png
from .bench import machine as facts
from .validation import PAPER_N, PEER, RICHARDSON_ZAKI_BAND, VALIDATION, VERIFICATION, Row, Section


def _fmt(x) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{x:.4g}"


def _verdict(row: Row) -> str:
    if row.passed is None:
        return "reported"
    return "PASS" if row.passed else ("**FAIL** (explained)" if row.explanation else "**FAIL**")


def table(rows: List[Row]) -> str:
    lines = ["| quantity | simulated | reference | error | tolerance | result |", "|---|---|---|---|---|---|"]
    for r in rows:
        ref = _fmt(r.reference) + (f" ({r.reference_name})" if r.reference_name else "")
        relative = r.tolerance.startswith("rel") or r.passed is None
        err = "-" if r.error is None else (_fmt(r.error) if not relative else
                                           f"{r.error:.1e}" if r.error < 1e-3 else f"{r.error:.2%}")
        lines.append(f"| {r.quantity} | {_fmt(r.simulated)} | {ref} | {err} | {r.tolerance} | {_verdict(r)} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# figures (one function per section; each returns the PNG's file name)


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig_single_sphere(section: Section, out_dir: str) -> str:
    plt = _figure()
    d = section.data
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    order = np.argsort(d["reynolds"])
    re = np.asarray(d["reynolds"])[order]
    col = {k: np.asarray(d[k])[order] for k in ("analytic", "simulated", "standard", "schiller_naumann")}
    ax.loglog(re, col["standard"], "-", color="k", label="standard drag curve (Brown & Lawler 2003)")
    ax.loglog(re, col["analytic"], ":", color="C0", label="analytic, Di Felice's C_D")
    ax.loglog(re, col["simulated"], "o", color="C0", label="simulated, Di Felice")
    ax.loglog(re, col["schiller_naumann"], "s", color="C1", mfc="none", label="simulated, Schiller-Naumann")
    ax.set(xlabel="Re", ylabel="terminal velocity (m/s)", title="Single sphere (paper Fig. 2)")
    ax.legend(fontsize=8)
    for key, marker, color, label in (("simulated", "o", "C0", "Di Felice"),
                                      ("schiller_naumann", "s", "C1", "Schiller-Naumann")):
        ax2.semilogx(re, 100 * (col[key] / col["standard"] - 1), marker, color=color, label=label)
    ax2.axhspan(-3, 3, color="C2", alpha=0.15, label="validation tolerance 3%")
    ax2.set(xlabel="Re", ylabel="v_t against the standard curve (%)", title="Against experiments")
    ax2.legend(fontsize=8)
    return _save(fig, plt, out_dir, "single_sphere.png")


def fig_sphere_column(section: Section, out_dir: str) -> str:
    plt = _figure()
    d = section.data
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.plot(d["ratio"], d["speed_ratio"], "o-", color="C0")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set(xlabel="cell size dx / d", ylabel="v_t / v_t(isolated sphere, same law)",
           title="A sphere the fluid answers: closed column")
    return _save(fig, plt, out_dir, "sphere_column.png")


def fig_packed_bed(section: Section, out_dir: str) -> str:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    g = section.data["gidaspow"]
    s0 = g[0]
    u = np.geomspace(min(s["superficial_velocity"] for s in g) / 1.5, max(s["superficial_velocity"] for s in g) * 1.5)
    eps, d = s0["voidage"], 2.5e-3
    ax.loglog(u, ergun_pressure_gradient(u, eps, d, 1000.0, 1e-3), "k-", label=f"Ergun, eps = {eps:.3f}")
    ax.loglog(u, kozeny_carman_pressure_gradient(u, eps, d, 1e-3), "k--", label="Kozeny-Carman (k = 5)")
    for law, marker in (("gidaspow", "o"), ("di_felice", "s")):
        runs = section.data[law]
        ax.loglog([s["superficial_velocity"] for s in runs], [s["pressure_drop"] / s["bed_length"] for s in runs],
                  marker, label=f"simulated, {law}")
    ax.set(xlabel="superficial velocity U (m/s)", ylabel="pressure gradient (Pa/m)", title="Periodic packed bed")
    ax.legend()
    return _save(fig, plt, out_dir, "packed_bed.png")


def fig_packed_bed_inlet(section: Section, out_dir: str) -> str:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    runs = section.data["runs"]
    e = np.linspace(0.33, 0.62, 100)
    length = runs[0]["bed_length"]
    ax.semilogy(e, ergun_pressure_gradient(0.01, e, 2.5e-3, 1000.0, 1e-3) * length, "k-", label="Ergun, U = 0.01 m/s")
    ax.semilogy([s["voidage"] for s in runs], [s["pressure_drop"] for s in runs], "o", label="simulated (Gidaspow)")
    ax.set(xlabel="bed voidage", ylabel="pressure drop across the bed (Pa)", title="Packed bed with inlet")
    ax.legend()
    return _save(fig, plt, out_dir, "packed_bed_inlet.png")


def fig_hindered_settling(section: Section, out_dir: str) -> str:
    plt = _figure()
    d = section.data
    fig, ax = plt.subplots(figsize=(6, 4.5))
    e = np.linspace(min(d["eps"]) * 0.97, 1.0, 100)
    ax.loglog(d["eps"], d["ratio"], "o", color="C0", label=f"simulated, fit n = {d['n']:.2f} (R^2 = {d['r2']:.3f})")
    ax.loglog(e, e ** d["n"], "-", color="C0")
    ax.loglog(d["eps"], d["ratio_force_balance"], "x", color="C1", ms=9,
              label=f"model force balance, n = {d['n_fb']:.2f}")
    ax.loglog(e, e**PAPER_N, ":", color="k", label=f"paper, n = {PAPER_N}")
    ax.loglog(e, e ** garside_al_dibouni_n(d["reynolds"]), "--", color="0.5",
              label=f"Garside & Al-Dibouni, n = {garside_al_dibouni_n(d['reynolds']):.2f}")
    ax.fill_between(e, e ** RICHARDSON_ZAKI_BAND[1], e ** RICHARDSON_ZAKI_BAND[0], color="C2", alpha=0.12,
                    label="Richardson-Zaki band")
    ax.set(xlabel="voidage eps", ylabel="u / u_t0", title=f"Hindered settling, Re = {d['reynolds']:.3g}")
    ax.legend(fontsize=8)
    return _save(fig, plt, out_dir, "hindered_settling.png")


def fig_cloud_speeds(section: Section, out_dir: str) -> str:
    plt = _figure()
    c, u = section.data["coupled"], section.data["uncoupled"]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    x = np.arange(4)
    ax.bar(x - 0.2, [c["class_mean_velocity"][k] for k in "ABCD"], 0.4, label="coupled")
    ax.bar(x + 0.2, [u["class_mean_velocity"][k] for k in "ABCD"], 0.4, label="uncoupled")
    ax.set_xticks(x, ["A: r<10", "B: 10-15", "C: 15-20", "D: >20 mm"])
    ax.set(ylabel="mean settling speed over 1 s (m/s)", title="Cloud: class speeds (paper Fig. 9)")
    ax.legend()
    return _save(fig, plt, out_dir, "cloud_speeds.png")


def fig_cloud_distribution(section: Section, out_dir: str) -> str:
    plt = _figure()
    fig, axes = plt.subplots(1, 2, figsize=(9, 6), sharey=True)
    for ax, key in zip(axes, ("coupled", "uncoupled")):
        s = section.data[key]
        x, r = s["final_position"], s["radius"]
        cls = np.digitize(r, [0.010, 0.015, 0.020])
        sc = ax.scatter(x[:, 0], x[:, 2], s=(r * 400) ** 2, c=cls, cmap="viridis", vmin=0, vmax=3, alpha=0.7)
        ax.set(xlabel="x (m)", title=f"{key}, t = 1 s", aspect="equal")
    axes[0].set_ylabel("z (m)")
    cb = fig.colorbar(sc, ax=axes, ticks=[0, 1, 2, 3])
    cb.ax.set_yticklabels(["A", "B", "C", "D"])
    fig.suptitle("Cloud: particles after 1 s, side view (paper Fig. 10)")
    return _save(fig, plt, out_dir, "cloud_distribution.png", tight=False)


def fig_fluidized_bed(section: Section, out_dir: str) -> str:
    plt = _figure()
    d = section.data
    runs = d["runs"]
    fixed = [s for s in runs if s["velocity_ratio"] < 1.0]
    u = np.array([s["superficial_velocity"] for s in runs])
    fig, ax = plt.subplots(figsize=(6, 4.5))
    weight = runs[0]["bed_weight_pressure"]
    line = np.linspace(0.0, u.max() * 1.05, 100)
    if fixed:
        eps, h = np.mean([s["voidage"] for s in fixed]), np.mean([s["bed_height"] for s in fixed])
        s0 = fixed[0]
        ax.plot(line, ergun_pressure_gradient(line, eps, s0["diameter"], s0["fluid_density"], s0["viscosity"]) * h,
                "k--", label=f"Ergun, fixed bed (eps = {eps:.3f})")
    ax.axhline(weight, color="k", lw=1, label="buoyant weight / area")
    ax.axhspan(0.97 * weight, 1.03 * weight, color="C2", alpha=0.15, label="3%")
    ax.axvline(d["u_mf_wen_yu"], color="C1", ls=":", label="U_mf, Wen & Yu (1966)")
    ax.axvline(d["u_mf"], color="C0", ls=":", label="U_mf, measured")
    ax.plot(u, [s["pressure_drop"] for s in runs], "o", color="C0", label="simulated")
    ax.set(xlabel="superficial velocity U (m/s)", ylabel="pressure drop across the bed (Pa)",
           ylim=(0, 1.3 * weight), title="Fluidized bed")
    ax.legend(fontsize=8)
    return _save(fig, plt, out_dir, "fluidized_bed.png")


def fig_fluidized_bed_side_view(section: Section, out_dir: str) -> str:
    plt = _figure()
    d = section.data
    views = d["views"]
    fig, axes = plt.subplots(1, len(views), figsize=(2.2 * len(views) + 1, 6), sharey=True, squeeze=False)
    for ax, (ratio, x) in zip(axes[0], sorted(views.items())):
        ax.scatter(x[:, 0], x[:, 2], s=4, color="C0", alpha=0.6)
        ax.set(xlim=(0, d["width"]), ylim=(0, d["height"]), xlabel="x (m)", title=f"U = {ratio:g} U_mf",
               aspect="equal")
    axes[0][0].set_ylabel("z (m)")
    fig.suptitle("Fluidized bed, side view at the end of each run")
    return _save(fig, plt, out_dir, "fluidized_bed_side_view.png", tight=False)


FIGURES = {"single-sphere": [fig_single_sphere], "sphere-column": [fig_sphere_column], "packed-bed": [fig_packed_bed],
           "packed-bed-inlet": [fig_packed_bed_inlet], "hindered-settling": [fig_hindered_settling],
           "fluidized-bed": [fig_fluidized_bed, fig_fluidized_bed_side_view],
           "cloud": [fig_cloud_speeds, fig_cloud_distribution]}


def _copied_figure(section: Section, out_dir: str) -> str:
    """The section's finished PNG copied in, named after the section as the drawn ones are."""
    name = section.key.replace("-", "_") + ".png"
    target = os.path.join(out_dir, name)
    if not (os.path.exists(target) and os.path.samefile(section.figure, target)):
        shutil.copyfile(section.figure, target)
    return name


def _save(fig, plt, out_dir, name, tight=True) -> str:
    try:
        if tight:
            fig.tight_layout()
        save_png(fig, os.path.join(out_dir, name))
    finally:
        plt.close(fig)  # also when the write fails: pyplot keeps no figure of a failed report
    return name


# ---------------------------------------------------------------------------


def machine() -> str:
    m = facts()
    return f"{m['cpu']}, {m['cores']} cores, jax {m['jax']} on {m['device'].split(':')[0]}"


PARTS = ((VERIFICATION, "Verification: the solver against the model it implements",
          "The same drag law solved on the host, the model's own force balance: tolerances near what is "
          "achieved, so that a regression shows."),
         (VALIDATION, "Validation: against experiments, correlations and momentum balances",
          "References that no line of the solver computes. A failing row stays a FAIL; where its cause is "
          "known (a closure's published deviation) the explanation follows the table, and only failures "
          "without one fail the report."),
         (PEER, "Against a peer: another code on the same problem",
          "Ours beside a peer's numbers, reported and not judged: a peer is neither the model nor an "
          "experiment, and where the two differ the section below says what is known of why."))


def _part_result(section: Section, kind: str) -> str:
    rows = section.of_kind(kind)
    if not any(r.passed is not None for r in rows):
        return "-"
    if any(r.passed is False and not r.explanation for r in rows):
        return "**FAIL**"
    failed = sum(r.passed is False for r in rows)
    return f"PASS, {failed} explained FAIL" if failed else "PASS"


def write(sections: List[Section], out_dir: str, command: str, wall_s: float, quick: bool) -> str:
    """Write report.md, the figures and results.json into ``out_dir``; returns the report's path.

    All of them are written first into a temporary folder inside ``out_dir`` and moved in only when
    every one is complete (the figures, then results.json, report.md last): a write that fails (a
    full disk) raises OSError and leaves ``out_dir`` as it was, with no partial file."""
    os.makedirs(out_dir, exist_ok=True)
    stage = tempfile.mkdtemp(prefix=".report-", suffix=".partial", dir=out_dir)
    try:
        _write(sections, stage, command, wall_s, quick)
        last = {"results.json": 1, "report.md": 2}
        for name in sorted(os.listdir(stage), key=lambda n: last.get(n, 0)):
            os.replace(os.path.join(stage, name), os.path.join(out_dir, name))
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return os.path.join(out_dir, "report.md")


def _write(sections: List[Section], out_dir: str, command: str, wall_s: float, quick: bool) -> str:
    counts = {kind: (sum(r.passed is True for s in sections for r in s.of_kind(kind)),
                     sum(r.passed is False for s in sections for r in s.of_kind(kind)))
              for kind in (VERIFICATION, VALIDATION)}
    unexplained = sum(len(s.unexplained) for s in sections)
    lines = [
        "# Validation report" + (" (quick, reduced sizes)" if quick else ""),
        "",
        f"Made by `{command}` in {wall_s / 60:.1f} min on {machine()}.",
        "",
        f"**Verification: {counts[VERIFICATION][0]} checks pass, {counts[VERIFICATION][1]} fail. "
        f"Validation: {counts[VALIDATION][0]} pass, {counts[VALIDATION][1]} fail "
        f"({counts[VALIDATION][1] + counts[VERIFICATION][1] - unexplained} of the failures explained).** "
        "Rows marked *reported* are shown, not judged. Errors are relative unless the tolerance is absolute.",
        "",
        "| case | verification | validation | wall time |", "|---|---|---|---|",
    ]
    lines += [f"| [{s.title}](#{s.key}) | {_part_result(s, VERIFICATION)} | {_part_result(s, VALIDATION)} | "
              + (f"{s.wall_s:.0f} s |" if s.of_kind(VERIFICATION) or s.of_kind(VALIDATION) else "read from a file |")
              for s in sections]
    for kind, title, intro in PARTS:
        lines += ["", f"## {title}", "", intro]
        for s in sections:
            rows = s.of_kind(kind)
            if not rows:
                continue
            lines += ["", f"### {s.title}", "", table(rows), ""]
            lines += [f"- FAIL explained, {r.quantity}: {r.explanation}." for r in rows if r.explanation]
    lines += ["", "## The cases"]
    for s in sections:
        lines += ["", f'<a id="{s.key}"></a>', "", f"### {s.title}", ""]
        names = [fig(s, out_dir) for fig in FIGURES.get(s.key, [])]
        for name in names + ([_copied_figure(s, out_dir)] if s.figure else []):
            lines += [f"![{s.key}]({name})", ""]
        lines += [note + "\n" for note in s.notes]
    path = os.path.join(out_dir, "report.md")
    _atomic_text(path, "\n".join(lines).rstrip() + "\n")
    results = {"command": command, "wall_s": wall_s, "quick": quick, "machine": machine(),
               "sections": [{"key": s.key, "title": s.title, "passed": s.passed, "wall_s": s.wall_s,
                             "rows": [{k: _finite(v) for k, v in r.__dict__.items()} for r in s.rows],
                             "runs": [_scalars(run) for run in s.data.get("runs", []) if isinstance(run, dict)]}
                            for s in sections]}
    _atomic_text(os.path.join(out_dir, "results.json"), json.dumps(results, indent=1, default=_json_default))
    return path


def _scalars(summary: dict) -> dict:
    """A run's summary as results.json keeps it: its scalar entries (the figures' arrays are left out)."""
    return {k: _finite(v.item() if isinstance(v, np.generic) else v) for k, v in summary.items()
            if isinstance(v, (bool, int, float, str, np.generic))}


def _finite(x):
    return None if isinstance(x, float) and not math.isfinite(x) else x


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.bool_):
        return bool(x)
    raise TypeError(type(x))


def _atomic_text(path: str, text: str):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)
