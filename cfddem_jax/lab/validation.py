"""The validation cases as sweeps, each row checked against a reference, in two kinds.

*Verification* rows compare the solver with the model it implements (the same drag law solved
on the host, the model's own force balance): their tolerances sit near what is achieved, so a
regression shows. *Validation* rows compare it with numbers no line of the solver produces:
experiments and their correlations (the standard drag curve, Ergun, Wen & Yu, Richardson & Zaki,
Garside & Al-Dibouni) and momentum balances (no closure in the reference). A validation row that
fails is shown as FAIL; where the cause is known (a closure's published deviation, not the
solver) it carries the explanation, and only failures without one fail ``cfddem validate``.

``run_all(quick)`` runs every sweep and returns :class:`Section` objects (rows with simulated
value, reference, error, tolerance, PASS/FAIL, plus what the figures need); :mod:`cfddem_jax.report`
turns them into ``report.md`` and PNG figures (``cfddem validate``). ``quick`` uses the reduced
sizes the test suite runs; the full sizes are the paper's.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, List, Optional

import numpy as np

from .. import cases
from ..cases.fluidized_bed import SIZES
from ..config import Config, with_updates
from ..correlations import (brown_lawler_cd, dallavalle_cd, ergun_pressure_gradient, garside_al_dibouni_n,
                            terminal_velocity)
from ..drag import sphere_volume
from ..fluid import face_voidage
from ..simulation import (drag_along_slip, drag_coefficient, layout, settling_velocity,
                          terminal_velocity as model_terminal_velocity)
from .fluidized_bed import measured_minimum_fluidization_velocity
from .runs import run_case

# Reduced size: a 0.5 x 0.5 x 1 m box on 10 cm cells (1.7 d; the full case has 20 cm cells, 3.3 d).
# Its voidages (0.65-0.93) are dilute enough for the self-induced slip of small cells to stay
# inside the tolerance; the full sweep goes to eps = 0.6, where it did not (docs/design.md).
HINDERED_QUICK = {"domain.size": (0.5, 0.5, 1.0), "domain.cells": (5, 5, 10), "time.t_end": 0.51,
                  "output.interval": 0.03}
RICHARDSON_ZAKI_BAND = (2.33, 4.65)  # n from Re >> 500 (2.39) to Stokes (4.65), Richardson & Zaki (1954)
PAPER_N = 3.2  # the reference paper's fitted exponent at Re ~ 50 (a simulation: shown, not judged)
VERIFICATION, VALIDATION = "verification", "validation"
PEER = "peer"  # another code on the same problem: reported beside ours, never judged


@dataclass
class Row:
    """One checked quantity. ``passed`` is None for rows that are reported, not judged (verification
    only). ``kind``: verification, validation or peer (another code's number, never judged).
    ``explanation``: the known cause of a failure."""

    quantity: str
    simulated: float
    reference: float
    tolerance: str
    passed: Optional[bool]
    error: Optional[float] = None  # relative unless the tolerance says otherwise
    reference_name: str = ""
    kind: str = VERIFICATION
    explanation: str = ""

    def explain(self, text: str) -> "Row":
        """Attach the known cause, shown with the row when it fails."""
        if self.passed is False:
            self.explanation = text
        return self


def rel_row(quantity, simulated, reference, tol, reference_name="", kind=VERIFICATION):
    err = abs(simulated - reference) / abs(reference)
    return Row(quantity, simulated, reference, f"rel <= {tol:g}", bool(err <= tol), err, reference_name, kind)


def abs_row(quantity, simulated, reference, tol, reference_name="", kind=VERIFICATION):
    err = abs(simulated - reference)
    return Row(quantity, simulated, reference, f"abs <= {tol:g}", bool(err <= tol), err, reference_name, kind)


def range_row(quantity, simulated, lo, hi, reference_name="", kind=VERIFICATION):
    return Row(quantity, simulated, float("nan"), f"in [{lo:g}, {hi:g}]", bool(lo <= simulated <= hi), None,
               reference_name, kind)


def bound_row(quantity, simulated, bound, above: bool, reference_name="", kind=VERIFICATION):
    ok = simulated > bound if above else simulated <= bound
    return Row(quantity, simulated, bound, "> reference" if above else "<= reference", bool(ok), None,
               reference_name, kind)


def info_row(quantity, simulated, reference, reference_name="", kind=VERIFICATION):
    """A row shown, not judged: verification or peer (validation rows are always judged)."""
    err = abs(simulated - reference) / abs(reference) if reference else None
    return Row(quantity, simulated, reference, "reported", None, err, reference_name, kind)


@dataclass
class Section:
    key: str
    title: str
    rows: List[Row]
    data: dict = field(default_factory=dict)  # what the figures and the text need
    notes: List[str] = field(default_factory=list)
    wall_s: float = 0.0
    figure: str = ""  # a finished PNG the report copies in (a section read from a file, not drawn here)

    def of_kind(self, kind: str) -> List[Row]:
        return [r for r in self.rows if r.kind == kind]

    @property
    def unexplained(self) -> List[Row]:
        """Failed rows without a known cause: these fail the report."""
        return [r for r in self.rows if r.passed is False and not r.explanation]

    @property
    def passed(self) -> bool:
        return not self.unexplained





def _progress(log: Optional[Callable], text: str):
    if log is not None:
        log(text)


# ---------------------------------------------------------------------------
# 1. single sphere


def mu_for_reynolds(cfg: Config, re: float) -> float:
    """Viscosity (Pa s) at which the configured law's terminal Reynolds number is ``re``.

    From v_t^2 = 4 g D (rho_p - rho_f) / (3 rho_f C_D(Re)) with Re = rho_f v_t D / mu fixed,
    C_D(Re) is known, hence v_t, hence mu = rho_f v_t D / Re.
    """
    r, rho = cfg.particles.radius, cfg.fluid.rho
    g = math.sqrt(sum(x * x for x in cfg.gravity))
    d = 2.0 * r
    # drag_coefficient works from a speed at the case's mu: pick the speed that gives Re there.
    cd_ = drag_coefficient(cfg, re * cfg.fluid.mu / (rho * d))
    v = math.sqrt(4.0 * g * d * (cfg.particles.rho - rho) / (3.0 * rho * cd_))
    return rho * v * d / re


def _dallavalle_excess(re: float) -> float:
    """C_D = (0.63 + 4.8/sqrt(Re))^2 (Dallavalle, Di Felice's single-sphere drag) over the standard curve."""
    return dallavalle_cd(re) / brown_lawler_cd(re) - 1.0


def single_sphere(quick: bool, log=None) -> Section:
    targets = (0.1, 10.0, 1000.0) if quick else (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
    base = cases.get("single-sphere")
    r, rho_p, rho_f = base.particles.radius, base.particles.rho, base.fluid.rho
    g = math.sqrt(sum(x * x for x in base.gravity))
    verification, validation = [], []
    data = {"reynolds": [], "simulated": [], "analytic": [], "standard": [], "schiller_naumann": []}
    for k, re in enumerate(targets):
        mu = mu_for_reynolds(base, re)
        # Long enough for ~10 relaxation times v_t / g' at the high-Re end, short of the floor.
        cfg = with_updates(base, {"fluid.mu": mu, "time.t_end": 0.3 if re < 100 else 0.6})
        t0 = time.time()
        _, _, s = run_case(cfg)
        _, _, sn = run_case(with_updates(cfg, {"drag.law": "schiller_naumann"}))
        _progress(log, f"single-sphere Re={re:g} ({k + 1}/{len(targets)}): {time.time() - t0:.1f} s")
        analytic = model_terminal_velocity(cfg)
        standard = terminal_velocity(brown_lawler_cd, 2.0 * r, rho_p, rho_f, mu, g)
        for key, value in (("reynolds", s["reynolds"]), ("simulated", s["terminal_velocity"]), ("analytic", analytic),
                           ("standard", standard), ("schiller_naumann", sn["terminal_velocity"])):
            data[key].append(value)
        row = rel_row(f"v_t at Re = {s['reynolds']:.3g} (mu = {mu:.3g} Pa s)", s["terminal_velocity"], analytic, 5e-4,
                      "analytic, same drag law")
        if s["reached_floor"] or sn["reached_floor"]:
            row.passed, row.tolerance = False, row.tolerance + " (reached the floor)"
        verification.append(row)
        re_std = rho_f * standard * 2.0 * r / mu
        validation.append(rel_row(f"v_t, Schiller-Naumann drag, Re = {re_std:.3g}", sn["terminal_velocity"], standard,
                                  0.03, "standard drag curve, Brown & Lawler (2003)", VALIDATION))
        validation.append(rel_row(f"v_t, Di Felice drag (default), Re = {re_std:.3g}", s["terminal_velocity"],
                                  standard, 0.03, "standard drag curve, Brown & Lawler (2003)", VALIDATION).explain(
            f"Dallavalle's C_D, which Di Felice's law uses, is {100 * _dallavalle_excess(re_std):.0f}% above the "
            "standard curve at this Re: the closure's known deviation, not the solver's (the Schiller-Naumann row "
            "at the same Re is the solver with a drag on the curve)"))
    notes = [
        "One glass sphere (r = 1 mm, rho_p = 2500) released from rest in still water-density fluid; the "
        "viscosity is chosen for each target Re so that the analytic terminal velocity of the Di Felice "
        "single-sphere drag, C_D = (0.63 + 4.8/sqrt(Re))^2, has that Re. Verification: the analytic "
        "v_t^2 = 4 g D (rho_p - rho_f) / (3 rho_f C_D(Re)) of the same law (the paper's Fig. 2). Validation: the "
        "standard drag curve of experiments (Brown & Lawler 2003), reached with Schiller-Naumann drag (within 3% "
        "of the curve in v_t up to Re = 1000); Dallavalle's C_D, Di Felice's single-sphere limit, is 5-30% above "
        "the curve for Re >= 1, which the Di Felice rows show.",
        "The box is unresolved (dx = 40 r): the sphere's reaction force is spread over the cross-section "
        "and the fluid stays nearly at rest, so this checks the drag law, the integrator and the coupling "
        "bookkeeping; the fluid's response to one sphere is the next section's.",
    ]
    return Section("single-sphere", "Single sphere: terminal velocity over 0.1 <= Re <= 1000", verification + validation,
                   data, notes)


# ---------------------------------------------------------------------------
# 1b. a sphere the fluid answers

COLUMN_CELLS = (4, 4)  # cells across the column (periodic sides)


def column_config(ratio: float, cross=COLUMN_CELLS) -> Config:
    """The single sphere in a closed column on cells of ``ratio`` diameters: periodic sides, walls at
    the bottom and top, float64 and a tight CG (the balances below are checked to 1e-3 and 1e-6)."""
    base = cases.get("single-sphere")
    dx = ratio * 2.0 * base.particles.radius
    nz = max(12, int(round(0.12 / dx)))
    side = (cross[0] * dx, cross[1] * dx, nz * dx)
    faces = {f"domain.{f}": "periodic" for f in ("x_lo", "x_hi", "y_lo", "y_hi")}
    # Off the cell centres, 2.5 cells below the lid: the kernel never reaches the end cells.
    start = (0.5 * side[0] + 0.3 * dx, 0.5 * side[1] + 0.2 * dx, side[2] - 2.5 * dx)
    return with_updates(base, dict(faces, **{
        "domain.size": side, "domain.cells": (cross[0], cross[1], nz), "particles.positions": (start,),
        "time.t_end": 0.4, "time.dt": 2e-3, "coupling.substeps": 20, "output.interval": 2e-3,
        "fluid.cg_tol": 1e-10, "precision": "float64"}))


def column_balances(cfg: Config, final, frames, t_from: float) -> dict:
    """Momentum and volume balances of the column over the frames after ``t_from`` (s).

    ``pressure_excess``: the mean of p(bottom cells) - p(top cells) - rho_f g (H - dz) over the
    submerged weight per area (rho_p - rho_f) V g / A, minus 1; ``net_flux``: the largest total
    volume flux through a horizontal face (fluid sum eps_f u_z dA, minus the rate of change of the
    solid volume below it) over V_p v; ``speed``: the mean settling speed (m/s).
    """
    lay = layout(cfg)
    t = np.asarray(frames.time)
    use = t > t_from
    dx, dy, dz = cfg.domain.spacing
    g = abs(cfg.gravity[2])
    volume = float(sphere_volume(cfg.particles.radius))
    area = cfg.domain.size[0] * cfg.domain.size[1]
    p = np.asarray(frames.p).mean(axis=(1, 2))
    drop = p[:, 0] - p[:, -1] - cfg.fluid.rho * g * (cfg.domain.size[2] - dz)
    weight = (cfg.particles.rho - cfg.fluid.rho) * volume * g / area
    speed = float(-np.asarray(frames.velocity)[use, 0, 2].mean())
    eps = np.asarray(frames.eps)
    solid_below = np.cumsum((1.0 - eps).sum(axis=(1, 2)) * dx * dy * dz, axis=1)  # below the top of cell k
    flux = np.stack([(np.asarray(face_voidage(lay, frames.eps[k])[2]) * np.asarray(frames.u[2][k])).sum(axis=(0, 1))
                     for k in range(len(t))]) * dx * dy
    dt = np.diff(t)[:, None]
    net = flux[1:, 1:-1] - (solid_below[1:, :-1] - solid_below[:-1, :-1]) / dt
    return {"pressure_excess": float(drop[use].mean() / weight - 1.0),
            "net_flux": float(np.abs(net[use[1:]]).max() / (volume * speed)), "speed": speed}


def sphere_column(quick: bool, log=None) -> Section:
    ratios = (3.0, 4.0) if quick else (2.0, 3.0, 4.0, 6.0)
    verification, validation, data = [], [], {"ratio": [], "speed_ratio": []}
    for k, ratio in enumerate(ratios):
        cfg = column_config(ratio)
        t0 = time.time()
        final, frames, s = run_case(cfg)
        # After ten relaxation times v_t / g' (0.16 s at Re ~ 10).
        b = column_balances(cfg, final, frames, t_from=0.2)
        _progress(log, f"sphere-column dx/d={ratio:g} ({k + 1}/{len(ratios)}): {time.time() - t0:.1f} s")
        v_law = model_terminal_velocity(cfg)
        data["ratio"].append(ratio)
        data["speed_ratio"].append(b["speed"] / v_law)
        label = f"dx/d = {ratio:g}"
        validation.append(abs_row(f"{label}: dp - rho_f g H over the submerged weight per area, - 1",
                                  b["pressure_excess"], 0.0, 1e-3, "momentum balance", VALIDATION))
        validation.append(abs_row(f"{label}: largest net volume flux through a plane / (V_p v)", b["net_flux"], 0.0,
                                  1e-6, "volume balance", VALIDATION))
        verification.append(info_row(f"{label}: v_t (m/s) against the isolated sphere's", b["speed"], v_law,
                                     "analytic, same drag law"))
    notes = [
        f"The single sphere (r = 1 mm, Re ~ 10) in a closed column of {COLUMN_CELLS[0]} x {COLUMN_CELLS[1]} cells "
        "(periodic sides, walls at bottom and top), on cells of dx/d diameters: here the fluid answers. It is "
        "displaced upward around the sphere, so every horizontal plane carries zero net volume (fluid plus "
        "solid: the fluid's eps_f u_z summed over the face against the change of the solid volume below it), "
        "and at terminal speed the column's weight is carried by the pressure: p(bottom) - p(top) - rho_f g H "
        "is the sphere's submerged weight over the cross-section. Both are balances with no closure in them, "
        "measured between the centres of the end cells, after ten relaxation times.",
        "The verification rows report the terminal velocity over the isolated sphere's: with cells of a few "
        "diameters the sphere's own reaction force, deposited in its cells, drags the fluid there down with "
        "it, so it settles faster than alone; the excess shrinks as dx/d grows (the unresolved method's "
        "self-induced slip; a correction of the interpolated velocity would remove it).",
    ]
    return Section("sphere-column", "A sphere the fluid answers: a closed column on cells of 2-6 diameters",
                   verification + validation, data, notes)


# ---------------------------------------------------------------------------
# 2 and 3. packed beds


def _ergun_drop_for_reynolds(cfg: Config, re: float, voidage: float, length: float) -> float:
    d, rho, mu = 2.0 * cfg.particles.radius, cfg.fluid.rho, cfg.fluid.mu
    u = re * mu / (rho * d)
    return ergun_pressure_gradient(u, voidage, d, rho, mu) * length


def model_bed_drop(cfg: Config, superficial: float, voidage: float, length: float) -> float:
    """Pressure drop (Pa) a uniform fixed bed has in model A with the configured drag law.

    The fluid's momentum balance in a fixed bed is eps dp/dz = n F, n = (1 - eps) / V_p spheres
    per volume, F the drag at interstitial slip U / eps: dp = L (1 - eps) F / (eps V_p).
    """
    f = drag_along_slip(cfg, superficial / voidage, voidage)
    return length * (1.0 - voidage) * f / (voidage * sphere_volume(cfg.particles.radius))


def packed_bed(quick: bool, log=None) -> Section:
    targets = (1.0, 20.0) if quick else (1.0, 5.0, 20.0, 50.0, 100.0)
    rows, data = [], {"gidaspow": [], "di_felice": []}
    base = cases.get("packed-bed")
    length = base.domain.size[2]
    runs = [("gidaspow", re) for re in targets] + [("di_felice", re) for re in ((1.0,) if quick else (1.0, 20.0))]
    for k, (law, re) in enumerate(runs):
        dp = _ergun_drop_for_reynolds(base, re, 0.524, length)
        cfg = cases.get("packed-bed", {"pressure_difference": dp})
        if law != "gidaspow":
            cfg = with_updates(cfg, {"drag.law": law})
        t0 = time.time()
        final, _, s = run_case(cfg)
        _progress(log, f"packed-bed {law} Re~{re:g} ({k + 1}/{len(runs)}): {time.time() - t0:.1f} s")
        s["model_pressure_drop"] = model_bed_drop(cfg, s["superficial_velocity"], s["voidage"], s["bed_length"])
        data[law].append(s)
        label = f"dp, {law}, Re = {s['reynolds']:.3g}, eps = {s['voidage']:.3f}"
        if law == "gidaspow":
            # Below eps = 0.8 Gidaspow is Ergun: the solver against its own closure.
            rows.append(rel_row(label, s["pressure_drop"], s["ergun_pressure_drop"], 0.01,
                                "Ergun (1952) = Gidaspow below eps 0.8"))
        else:
            rows.append(rel_row(label + " vs the model's own bed balance", s["pressure_drop"],
                                s["model_pressure_drop"], 0.01, "(1-eps) F_DiFelice / (eps V_p)"))
            rows.append(rel_row(label, s["pressure_drop"], s["ergun_pressure_drop"], 0.10,
                                "Ergun (1952), experiments", VALIDATION).explain(
                "Di Felice's voidage function is fitted to expanded suspensions (eps > 0.6), not packed beds: "
                "its drag at eps = 0.52 falls short of Ergun's (see the note)"))
    s0 = data["gidaspow"][0]
    df = data["di_felice"][0]
    notes = [
        f"A {base.domain.size[0]:.3g} x {base.domain.size[1]:.3g} x {length:.3g} m bed of "
        f"{s0['particles_in_bed']} spheres, d = 2.5 mm, random packing (FIRE relaxation of uniform random "
        f"centres, O'Hern et al. 2003) at solid fraction {s0['solid_fraction']:.4f} (asked: 0.476), held fixed; "
        "periodic on all faces, the pressure difference imposed over the length; water (mu = 1e-3 Pa s). "
        "The imposed difference is chosen for each target Re from Ergun; the measured superficial "
        "velocity then gives the reference Ergun drop at the measured voidage.",
        "Di Felice versus Ergun: Di Felice (1994) is a correction of single-sphere drag, "
        "F = F_single(U) eps^-chi with chi ~ 3.7, fitted to fluidized and sedimenting suspensions; "
        "in a fixed bed at eps = 0.52 it gives a drag per sphere that falls short of Ergun's, whose "
        "viscous term grows as (1 - eps)^2 / eps^3. In model A a uniform fixed bed balances "
        "eps dp/dz = n F, so at low Re the ratio of the two pressure drops is "
        "17.3 eps^(2 - chi) / (150 (1 - eps)) x C_D Re / 23.04 (17.3 = 6 x 23.04 / 8 from C_D -> 23.04/Re): "
        f"measured {df['ratio_to_ergun']:.3f} at Re = {df['reynolds']:.3g}, i.e. Di Felice's drag is "
        f"{100 * (1 - df['ratio_to_ergun']):.0f}% below Ergun's in this bed. It is not expected to match: "
        "its voidage function describes expanded suspensions, not a packed bed's contact network and "
        "tortuous pores. The rows 'vs the model's own bed balance' show that the solver delivers what the "
        "Di Felice law predicts for a uniform bed, so the difference is the closure's, not the solver's.",
    ]
    return Section("packed-bed", "Packed bed (periodic): pressure drop against Ergun", rows, data, notes)


def packed_bed_inlet(quick: bool, log=None) -> Section:
    sweep = ((0.35, "bcc"), (0.45, "relaxed")) if quick else \
        ((0.35, "bcc"), (0.4, "relaxed"), (0.45, "relaxed"), (0.5, "relaxed"), (0.55, "relaxed"), (0.6, "relaxed"))
    rows, data = [], {"runs": []}
    for k, (voidage, packing) in enumerate(sweep):
        cfg = cases.get("packed-bed-inlet", {"voidage": voidage, "packing": packing})
        t0 = time.time()
        _, _, s = run_case(cfg)
        _progress(log, f"packed-bed-inlet eps={voidage:g} ({k + 1}/{len(sweep)}): {time.time() - t0:.1f} s")
        data["runs"].append(s)
        label = f"dp across the bed, eps = {s['voidage']:.3f} ({packing}), Re = {s['reynolds']:.3g}"
        rows.append(rel_row(label + ", Ergun layer by layer", s["pressure_drop"], s["ergun_layered_pressure_drop"],
                            0.01, "Ergun (1952) = Gidaspow below eps 0.8, each cell layer at its voidage"))
        rows.append(info_row(label + ", Ergun at the mean voidage", s["pressure_drop"], s["ergun_pressure_drop"],
                             "Ergun (1952)"))
    notes = [
        "The same bed, 0.1 m long, between 0.05 m entry and exit lengths of clear fluid: velocity inlet "
        "U = 0.01 m/s at the bottom, pressure outlet at the top, periodic sides, centroid kernel, "
        "Gidaspow drag. The pressure drop is taken between the clear-fluid cells next to the bed.",
        "Voidage 0.35 is denser than any random packing of equal spheres (random close packing is "
        "about 0.64 solid), so that row uses a BCC lattice; the others are random packings.",
        "The bed's ends: a face between a clear cell and a bed cell gets the particles' force per unit fluid "
        "volume averaged to the face, times the face's voidage (fluid.drag_to_faces), and the particles feel "
        "the same sub-cell pressure gradient; with the plain average of the cell forces the drop was "
        "(1 - eps)/((1 + eps) n) low for n cells across the bed, 2.3-4.4%. A lattice bed now meets Ergun within "
        "0.2% at eps 0.35-0.6 and Re 0.1-50. A random packing's end layers are denser than its middle, so "
        "the verification takes Ergun layer by layer; against Ergun at the mean voidage it is within about "
        "1.3% (reported).",
    ]
    return Section("packed-bed-inlet", "Packed bed with inlet and outlet: voidage sweep against Ergun", rows, data,
                   notes)


# ---------------------------------------------------------------------------
# 4. hindered settling


def fit_exponent(eps, ratio):
    """n and R^2 of log(u/u_t0) = n log(eps) (least squares through the origin)."""
    x, y = np.log(np.asarray(eps)), np.log(np.asarray(ratio))
    n = float(np.sum(x * y) / np.sum(x * x))
    ss_res = float(np.sum((y - n * x) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    return n, (1.0 - ss_res / ss_tot) if ss_tot > 0 else float("nan")


def hindered_settling(quick: bool, log=None) -> Section:
    base = cases.get("hindered-settling")
    counts = (774, 332, 155) if quick else (7000, 5000, 3000, 1500, 700)
    runs = []
    for k, count in enumerate(counts):
        cfg = with_updates(base, dict(HINDERED_QUICK if quick else {}, **{"particles.count": count}))
        t0 = time.time()
        _, _, s = run_case(cfg)
        _progress(log, f"hindered-settling N={count} ({k + 1}/{len(counts)}): {time.time() - t0:.1f} s")
        s["count"] = count
        runs.append(s)
    # One sphere of the suspension's material, alone in the single-sphere case's box scaled to its
    # radius (cells of 40 r, where the fluid stays at rest): the simulated u_t0, against the host's.
    r = base.particles.radius
    scale = r / cases.get("single-sphere").particles.radius
    alone = with_updates(cases.get("single-sphere"), {
        "particles.radius": r, "particles.rho": base.particles.rho, "fluid.rho": base.fluid.rho,
        "fluid.mu": base.fluid.mu, "domain.size": (0.08 * scale, 0.08 * scale, 0.32 * scale),
        "particles.positions": ((0.04 * scale, 0.04 * scale, 0.30 * scale),), "time.t_end": 3.0})
    t0 = time.time()
    _, _, single = run_case(alone)
    _progress(log, f"hindered-settling one sphere alone: {time.time() - t0:.1f} s")
    ok = [s for s in runs if s["measurement_frames"] >= 3]
    u0 = runs[0]["terminal_velocity_single"]
    eps = [s["voidage"] for s in ok]
    ratio = [s["settling_velocity"] / u0 for s in ok]
    ratio_fb = [settling_velocity(cfg, e) / u0 for e in eps]
    n_sim, r2 = fit_exponent(eps, ratio)
    n_fb, _ = fit_exponent(eps, ratio_fb)
    re = runs[0]["reynolds"]
    n_ga = garside_al_dibouni_n(re)
    rows = [
        rel_row(f"u_t0 (one sphere alone, simulated), Re = {re:.3g}", single["terminal_velocity"],
                _analytic_single(cfg), 5e-4, "analytic, Di Felice C_D (independent solve)"),
        abs_row(f"n from {len(ok)} runs (R^2 = {r2:.4f})", n_sim, n_fb, 0.1, "force balance of the model"),
        range_row("n inside Richardson-Zaki's band", n_sim, *RICHARDSON_ZAKI_BAND, "Richardson & Zaki (1954)",
                  VALIDATION),
        abs_row("n against Garside & Al-Dibouni at this Re", n_sim, n_ga, 0.15, "Garside & Al-Dibouni (1977)",
                VALIDATION).explain(
            f"the default Di Felice constants put the model's own n at {n_fb:.2f} (the verification row), "
            "below the experiments' correlation: a closure's deviation, which cfddem-calibrate corrects "
            "(fitted to Richardson & Zaki's data the model's n here is 3.10, docs/calibration.md)"),
    ]
    if len(ok) < len(runs):
        rows.append(Row("runs with a measurable steady phase", len(ok), len(runs), "all", False))
    data = {"runs": runs, "eps": eps, "ratio": ratio, "ratio_force_balance": ratio_fb, "n": n_sim, "n_fb": n_fb,
            "r2": r2, "u0": u0, "reynolds": re}
    size = cfg.domain.size
    notes = [
        f"Spheres r = 3 cm, rho_p = 2500, in a closed {size[0]:g} x {size[1]:g} x {size[2]:g} m box of fluid "
        f"with mu = 1 Pa s, rho_f = 1000: u_t0 = {u0:.4f} m/s, Re = {re:.3g}. The particle count sets the "
        "voidage; each run's settling velocity is the mean particle speed in the uniform zone between the "
        "forming bed and the top front, once the acceleration is over, and its voidage the fluid's eps "
        "averaged over the same zone (cases.hindered_settling_measurement). The u_t0 row is one sphere of "
        "the same material simulated alone (the single-sphere case's box scaled to r, cells of 40 r) against "
        "the host's solve of the same drag law.",
        "The model's prediction of n. In a closed vessel the volume flux is zero, so the fluid rises at "
        "(1 - eps) u / eps while the particles fall at u: the slip is u / eps. The mixture's weight is "
        "carried by the pressure gradient, dp/dz = -(eps rho_f + (1 - eps) rho_p) g, so a particle feels "
        "buoyancy V dp/dz and drag F; in model A the force balance per particle is "
        "F(slip = u / eps, eps) = eps V g (rho_p - rho_f). Solving it for u at each measured eps "
        "(exchange.settling_velocity, bisection with the run's own drag law and slip convention) and "
        f"fitting the same log-log line gives n_model = {n_fb:.3f}; the simulated n must be within 0.15 of it.",
        f"Finding: the default closure gives n = {n_sim:.2f}, against Garside & Al-Dibouni's "
        f"{n_ga:.2f} at this Re (and the reference paper's simulated {PAPER_N}, shown in the figure). "
        "The solver reproduces its closure (the verification row); matching the experiments is a matter of "
        "the Di Felice constants, which `cfddem-calibrate` fits to settling data.",
    ]
    return Section("hindered-settling", "Hindered settling: Richardson-Zaki exponent", rows, data, notes)


def _analytic_single(cfg: Config) -> float:
    """Terminal velocity with C_D = (drag.d + drag.e / sqrt(Re))^2 on the host (independent of exchange)."""
    r, rho, mu = cfg.particles.radius, cfg.fluid.rho, cfg.fluid.mu
    g = math.sqrt(sum(x * x for x in cfg.gravity))
    return terminal_velocity(lambda re: (cfg.drag.d + cfg.drag.e / math.sqrt(re)) ** 2, 2.0 * r, cfg.particles.rho,
                             rho, mu, g)


# ---------------------------------------------------------------------------
# 5. cloud

# 800 spheres in a 0.35 m cube: the paper's number density in a smaller cloud, large enough for
# the collective drag-down the section checks to show within the quick run (docs/design.md,
# "Validation", has the smaller clouds that were too weak).
CLOUD_QUICK = {"particles.count": 800, "particles.region": ((0.325, 0.325, 1.6), (0.675, 0.675, 1.95))}


def cloud(quick: bool, log=None) -> Section:
    base = cases.get("cloud")
    if quick:
        base = with_updates(base, CLOUD_QUICK)
    out = {}
    for k, two_way in enumerate((True, False)):
        cfg = with_updates(base, {"coupling.two_way": two_way})
        t0 = time.time()
        final, frames, s = run_case(cfg)
        _progress(log, f"cloud two_way={two_way} ({k + 1}/2): {time.time() - t0:.1f} s")
        k_end = int(np.argmin(np.abs(np.asarray(frames.time) - 1.0)))
        s["final_position"] = np.asarray(frames.position)[k_end]
        s["radius"] = np.asarray(final.particles.radius)
        out["coupled" if two_way else "uncoupled"] = s
    c, u = out["coupled"], out["uncoupled"]
    rows = [
        bound_row("class spread (max - min) / mean, coupled vs half the uncoupled", c["class_spread"],
                  0.5 * u["class_spread"], above=False, reference_name="0.5 x uncoupled run"),
        bound_row("class A (r < 10 mm) mean speed, coupled vs uncoupled (m/s)", c["class_mean_velocity"]["A"],
                  u["class_mean_velocity"]["A"], above=True, reference_name="uncoupled run"),
    ]
    for cls in "ABCD":
        rows.append(info_row(f"class {cls} mean speed (m/s), coupled vs uncoupled; n = {c['class_count'][cls]}",
                             c["class_mean_velocity"][cls], u["class_mean_velocity"][cls], "uncoupled run"))
    n = len(c["radius"])
    notes = [
        f"{n} glass spheres, r uniform in {base.particles.radius_range[0] * 1e3:g}-"
        f"{base.particles.radius_range[1] * 1e3:g} mm, rho_p = 2500, packed by random sequential addition "
        "into a cube at the top centre of a closed box of water (mu = 1e-3), released from rest. "
        "Class speeds are the mean settling speeds over the first second of r < 10, 10-15, 15-20 and "
        "> 20 mm (the paper's Fig. 9); the uncoupled run (coupling.two_way = false) feels the same drag "
        "law in still fluid.",
        "Coupled, the cloud drags its fluid down with it: the small spheres, which alone would settle "
        "slowest, are carried by the cloud's downflow, and the class speeds bunch together.",
    ]
    return Section("cloud", "Cloud of polydisperse spheres: coupled versus uncoupled", rows, out, notes)


# ---------------------------------------------------------------------------
# 6. fluidized bed

# Inlet velocity over Wen & Yu's U_mf; the full sweep also runs the case's default, 2.0.
FLUIDIZED_RATIOS_QUICK = (0.3, 0.6, 1.5, 3.0)
FLUIDIZED_RATIOS = (0.2, 0.3, 0.45, 0.6, 0.8, 1.2, 1.5, 2.0, 2.5, 3.0)  # both on the case's default (quick) column
PLATEAU_FROM = 1.5  # U / U_mf(Wen-Yu) from which the bed is taken as fluidized
SIDE_VIEWS = (0.6, 2.0, 3.0)  # the runs drawn side by side (in both sweeps)
# Simulated time (s) of the quick sweep's fixed beds (U < U_mf): the poured bed comes to rest on the
# distributor within 0.1 s and its drop is steady from then on, so 0.6 s averages 0.3 s of a resting
# bed; the floating beds keep the case's 2 s (their voidage waves need it).
FIXED_BED_QUICK_T_END = 0.6


def fluidized_bed(quick: bool, log=None) -> Section:
    ratios = FLUIDIZED_RATIOS_QUICK if quick else FLUIDIZED_RATIOS
    runs, views = [], {}
    for k, ratio in enumerate(ratios):
        cfg = cases.get("fluidized-bed", {"velocity_ratio": float(ratio)})
        if quick and ratio < 1.0:
            cfg = with_updates(cfg, {"time.t_end": FIXED_BED_QUICK_T_END})
        t0 = time.time()
        final, _, s = run_case(cfg)
        _progress(log, f"fluidized-bed U/U_mf={ratio:g} ({k + 1}/{len(ratios)}): {time.time() - t0:.1f} s")
        runs.append(s)
        if ratio in SIDE_VIEWS:
            views[ratio] = np.asarray(final.particles.position, float)
    u_mf_wy = runs[0]["wen_yu_minimum_fluidization_velocity"]
    verification, validation = [], []
    for ratio, s in zip(ratios, runs):
        label = f"U = {ratio:g} U_mf, eps = {s['voidage']:.3f}"
        if ratio < 1.0:
            # Fixed bed: Gidaspow is Ergun below eps = 0.8, so this is the solver against its closure.
            verification.append(rel_row(f"dp, {label}", s["pressure_drop"], s["ergun_pressure_drop"], 0.05,
                                        "Ergun (1952) = Gidaspow, at the measured voidage"))
        if ratio >= PLATEAU_FROM:
            verification.append(abs_row(f"voidage at U = {ratio:g} U_mf", s["voidage"], s["force_balance_voidage"],
                                        0.02, "the drag law's uniform bed at this U"))
            validation.append(rel_row(f"dp, {label}", s["pressure_drop"], s["bed_weight_pressure"], 0.03,
                                      "buoyant weight / area (momentum balance)", VALIDATION))
            validation.append(abs_row(f"voidage at U = {ratio:g} U_mf", s["voidage"], s["richardson_zaki_voidage"],
                                      0.05, "Richardson & Zaki (1954), n of Garside & Al-Dibouni (1977)",
                                      VALIDATION).explain(
                f"the model expands to its own drag law's uniform bed ({s['force_balance_voidage']:.3f}, the "
                "verification row): Gidaspow's Wen-Yu branch, eps^-2.65 beyond eps = 0.8 and Ergun below, is not "
                "Richardson-Zaki's eps^n with n = " f"{s['richardson_zaki_n']:.2f}; a closure's deviation"))
    u_mf = measured_minimum_fluidization_velocity(runs)
    validation.append(rel_row("U_mf where the fixed-bed branch meets the plateau (m/s)", u_mf, u_mf_wy, 0.20,
                              "Wen & Yu (1966)", VALIDATION))
    s0 = runs[0]
    notes = [
        f"{SIZES['quick'][1]} glass spheres (d = {1e3 * s0['diameter']:g} mm, rho_p = "
        f"{s0['particle_density']:g}) in water (mu = {s0['viscosity']:g} Pa s), a column with periodic sides, a "
        "velocity inlet at the bottom (its face is the DEM wall the bed rests on) and a pressure outlet above a "
        "freeboard, gravity, Gidaspow drag (cases/fluidized_bed.py). The inlet velocity is swept from "
        f"{ratios[0]:g} to {ratios[-1]:g} times Wen & Yu's U_mf = {1e3 * u_mf_wy:.2f} mm/s; each quantity is the "
        "mean over the second half of a run.",
        "Verification: below U_mf the bed is fixed and its drop follows Ergun at the measured voidage (Gidaspow is "
        "Ergun below eps = 0.8), and above it the bed expands to the voidage at which the drag law holds a uniform "
        "bed. Validation: above U_mf the fluid carries the whole bed, so the drop is its buoyant weight over the "
        "cross-section, N (rho_p - rho_f) V g / A, whatever the drag law: a momentum balance with no closure in it. "
        "U_mf is where Ergun's line at the fixed bed's voidage meets that plateau, against Wen & Yu's correlation "
        "of experiments; the expanded bed's voidage against Richardson & Zaki's U / u_t = eps^n, u_t from "
        "Schiller-Naumann.",
    ] + ([f"Quick sweep: the fixed beds run {FIXED_BED_QUICK_T_END:g} s (at rest on the distributor from 0.1 s), "
          f"the floating ones {SIZES['quick'][2]:g} s."] if quick else [])
    data = {"runs": runs, "ratios": list(ratios), "u_mf": u_mf, "u_mf_wen_yu": u_mf_wy, "views": views,
            "width": cfg.domain.size[0], "height": cfg.domain.size[2]}
    return Section("fluidized-bed", "Fluidized bed: pressure drop against the inlet velocity",
                   verification + validation, data, notes)


SECTIONS = {"single-sphere": single_sphere, "sphere-column": sphere_column, "packed-bed": packed_bed,
            "packed-bed-inlet": packed_bed_inlet, "hindered-settling": hindered_settling,
            "fluidized-bed": fluidized_bed, "cloud": cloud}


def run_all(quick: bool = False, only=None, log=None) -> List[Section]:
    """Every validation section (or those in ``only``), in the order of ``SECTIONS``."""
    if log is None:
        def log(text):
            print(f"validate: {text}", file=sys.stderr, flush=True)
    out = []
    for key, fn in SECTIONS.items():
        if only and key not in only:
            continue
        t0 = time.time()
        section = fn(quick, log)
        section.wall_s = time.time() - t0
        out.append(section)
    return out
