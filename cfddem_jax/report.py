"""The validation report: ``report.md`` with PASS/FAIL tables, PNG figures and ``results.json``."""

from __future__ import annotations

import json
import math
import os
from typing import List

import numpy as np

from .validation import PAPER_N, RICHARDSON_ZAKI_BAND, Row, Section, garside_al_dibouni_n


def _fmt(x) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{x:.4g}"


def _verdict(row: Row) -> str:
    return "reported" if row.passed is None else ("PASS" if row.passed else "**FAIL**")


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
    ax.loglog(re, np.asarray(d["analytic"])[order], "-", color="k", label="analytic (same drag law)")
    ax.loglog(re, np.asarray(d["simulated"])[order], "o", color="C0", label="simulated")
    ax.set(xlabel="Re", ylabel="terminal velocity (m/s)", title="Single sphere (paper Fig. 2)")
    ax.legend()
    err = (np.asarray(d["simulated"]) - np.asarray(d["analytic"])) / np.asarray(d["analytic"])
    ax2.semilogx(d["reynolds"], 100 * err, "o", color="C0")
    ax2.axhspan(-3, 3, color="C2", alpha=0.15, label="tolerance 3%")
    ax2.set(xlabel="Re", ylabel="relative error (%)", title="v_t error")
    ax2.legend()
    return _save(fig, plt, out_dir, "single_sphere.png")


def fig_packed_bed(section: Section, out_dir: str) -> str:
    from .cases import ergun_pressure_gradient, kozeny_carman_pressure_gradient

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
    from .cases import ergun_pressure_gradient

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


FIGURES = {"single-sphere": [fig_single_sphere], "packed-bed": [fig_packed_bed],
           "packed-bed-inlet": [fig_packed_bed_inlet], "hindered-settling": [fig_hindered_settling],
           "cloud": [fig_cloud_speeds, fig_cloud_distribution]}


def _save(fig, plt, out_dir, name, tight=True) -> str:
    if tight:
        fig.tight_layout()
    from .plot import save_png

    save_png(fig, os.path.join(out_dir, name))
    plt.close(fig)
    return name


# ---------------------------------------------------------------------------


def machine() -> str:
    from .bench import machine as facts

    m = facts()
    return f"{m['cpu']}, {m['cores']} cores, jax {m['jax']} on {m['device'].split(':')[0]}"


def write(sections: List[Section], out_dir: str, command: str, wall_s: float, quick: bool) -> str:
    """Write report.md, the figures and results.json into ``out_dir``; returns the report's path."""
    os.makedirs(out_dir, exist_ok=True)
    passed = sum(r.passed is True for s in sections for r in s.rows)
    failed = sum(r.passed is False for s in sections for r in s.rows)
    lines = [
        "# Validation report" + (" (quick, reduced sizes)" if quick else ""),
        "",
        f"Made by `{command}` in {wall_s / 60:.1f} min on {machine()}.",
        "",
        f"**{passed} checks pass, {failed} fail**; rows marked *reported* are comparisons "
        "shown, not judged. Errors are relative unless the tolerance is absolute.",
        "",
        "| case | result | wall time |", "|---|---|---|",
    ]
    lines += [f"| [{s.title}](#{s.key}) | {'PASS' if s.passed else '**FAIL**'} | {s.wall_s:.0f} s |"
              for s in sections]
    for s in sections:
        lines += ["", f'<a id="{s.key}"></a>', "", f"## {s.title}", "", table(s.rows), ""]
        for fig in FIGURES.get(s.key, []):
            name = fig(s, out_dir)
            lines += [f"![{s.key}]({name})", ""]
        lines += [note + "\n" for note in s.notes]
    path = os.path.join(out_dir, "report.md")
    _atomic_text(path, "\n".join(lines).rstrip() + "\n")
    results = {"command": command, "wall_s": wall_s, "quick": quick, "machine": machine(),
               "sections": [{"key": s.key, "title": s.title, "passed": s.passed, "wall_s": s.wall_s,
                             "rows": [{k: _finite(v) for k, v in r.__dict__.items()} for r in s.rows]}
                            for s in sections]}
    _atomic_text(os.path.join(out_dir, "results.json"), json.dumps(results, indent=1, default=_json_default))
    return path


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
