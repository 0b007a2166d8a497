"""The Goldschmidt column against DPMFoam on the same problem: the physics, not the speed.

Runs OpenFOAM's DPMFoam tutorial "Goldschmidt" (24,750 spheres d = 2.5 mm, rho 2526, air rho 1.2,
mu 1.2e-5, inlet 1.875 m/s, 15 x 150 x 450 mm on 2 x 30 x 90 cells, dt 2e-5 s, ErgunWenYu drag) and
``cfddem_jax.lab.bench.goldschmidt_config`` (the same spheres at the same centres, Gidaspow drag, the
same grid and step) for ``--time`` simulated seconds and compares, at the same times:

* the mean vertical particle velocity (all spheres are equal, so mass-weighted = plain mean);
  DPMFoam's from the cloud's linear momentum and mass printed in its log every fluid step;
* the column's pressure drop rho (p(z = 0) - p(top)), Pa, the outlet's pressure being fixed in both
  (DPMFoam's p is kinematic and includes rho g z, so does ours); the reference is the buoyant weight
  of the bed per area plus the air column's weight. Two measures: a snapshot at each write time
  (each code's cell-centre pressure averaged over the lowest two layers of cells and extrapolated
  linearly to the inlet face), and the mean over each ``--every`` interval (DPMFoam: the bottom
  patch's area-averaged p every fluid step, a ``surfaceFieldValue`` function object added to the
  case; ours: the extrapolation every tenth step). DPMFoam's snapshots scatter by a few hundred Pa;
* the bed height: the 90th and 99th percentiles and the mean of the sphere centres' heights
  (DPMFoam's from its Lagrangian ``positions`` at write times);
* the voidage each drag sees at the start (DPMFoam: alpha.air, particle volumes summed per cell;
  ours: the trilinear kernel's eps).

Our column runs as configured and, with ``--variants`` (default: each that runs alone), once more per variant
to test a candidate cause of a difference. ``face-velocity`` holds the inflow at eps *
1.875 m/s (eps: the inlet cells' mean voidage), the inlet that sets the fluid velocity on the face
(ours did until the inlet was made superficial; DPMFoam's ``interstitialInletVelocity`` sets the face
velocity to 1.875 / alpha, a superficial 1.875 m/s): after each ``--every`` block it measures the
inflow, the face average of eps u, and rescales ``domain.inlet_velocity`` (a traced constant: no
recompilation). ``centroid`` bins particle volume into the cell holding each centre
(``coupling.kernel = centroid``), the voidage DPMFoam's drag sees. ``substeps-24`` resolves each
contact twice as finely, ``no-kick`` gives the particles the pressure gradient one fluid step old
(``coupling.pressure_kick = false``). ``model-b`` solves DPMFoam's formulation
(``coupling.formulation = B``: the particles feel drag over eps and buoyancy, the fluid the whole
pressure gradient) in place of our model A. ``jacobi`` runs the pressure CG with the Jacobi
preconditioner in place of the multigrid one (the same physics to the CG tolerance; the wall time).
``central`` advects the air's momentum with central differences (``fluid.advection = central``), free
of first-order upwinding's numerical viscosity (about u dx / 2, hundreds of times air's at these cells);
DPMFoam's tutorial uses second-order linear upwinding.
``liggghts`` runs our fluid with LIGGGHTS 3.8 as the DEM
(``cfddem_jax.partitioned``, serial scheme): the same Hertz law in another code. ``perturbed-N`` moves each centre of the tutorial's exactly
regular lattice by up to 1 µm (random, seed N): the spread of those runs is the problem's own
sensitivity, the band a peer's result can be judged against; ``--peer-perturbed N`` runs DPMFoam
on the lattice of perturbed-N too (the same displacements), to see whether the peer is as
sensitive to it. ``no-drag`` takes the drag away (the DEM alone: gravity and contacts),
``x-periodic`` makes the x faces periodic (DPMFoam's are symmetry planes, where a sphere meets no
wall), ``x-symmetry`` (with ``no-drag`` only) moves the x walls out by a radius so that a sphere
meets one only when its centre reaches the face, with nothing beyond it, and ``cells-NXxNYxNZ``
sets another grid (5x25x75 bins the tutorial's lattice evenly); ``--peer-variants`` runs DPMFoam
with ``perturbed-N``, ``no-drag``, ``U-cell``, ``cells-...`` or ``x-walls`` (its x faces made
walls for the spheres, as ours, the air slipping along them as before), joined with +.
``--air-at T`` runs short runs of each code (``--air-variants``) and keeps how the air crosses the
bed at T (the interstitial air speed in dense and loose cells). The committed JSON's air table
came from ``--merge goldschmidt_peer.json --skip-peer --variants '' --air-at 0.01`` with
``--air-variants`` DPMFoam, DPMFoam-cells-5x25x75, DPMFoam-U-cell, ours-configured, ours-central,
ours-centroid, ours-centroid+central and ours-cells-5x25x75 (DPMFoam about 5 minutes each here).

``goldschmidt_report.py`` turns the runs into the report's finished section (rows, tables and what
the variants say) and its figure, written into the same JSON as ``section`` and beside it as a PNG
(``--plot``, default: ``--out`` with .png); ``cfddem validate --peer FILE`` reads that section and
adds it to the validation report without rerunning anything.

Install the peer (Debian 12, OpenFOAM v1912): ``apt-get install -y openfoam openfoam-examples``.
The tutorial is copied from the ``openfoam-examples`` package to a temporary folder (or
``--peer-dir``, which must be empty or new unless ``--force``), its end time and write interval
set, and ``blockMesh`` and ``DPMFoam`` run there. On the 2-core development machine: DPMFoam
(serial) 0.6 s per fluid step (0.1 s simulated: 51 min), ours about 0.05 s (4-5 min per variant,
7 for substeps-24, compilation included); loaded machines take up to twice that.

    python benchmarks/goldschmidt_peer.py [--time 0.1] [--every 100] [--write-interval 0.01]
        [--variants configured,face-velocity,centroid,substeps-24,no-kick,model-b,perturbed-1,...,liggghts]
        [--skip-peer | --peer-json FILE | --peer-from DIR] [--peer-perturbed SEEDS]
        [--peer-velocity-interpolation cell]
        [--peer-variants perturbed-1+no-drag,perturbed-1+cells-5x25x75+x-walls] [--air-at 0.01 [--air-variants LIST]]
        [--peer-dir DIR] [--merge FILE ...] [--out goldschmidt_peer.json] [--plot goldschmidt_peer.png] [--force]
    python benchmarks/goldschmidt_peer.py --from-json goldschmidt_peer.json [--plot goldschmidt_peer.png]
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

# The section's code lives beside this script (goldschmidt_report.py), found however it is loaded.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import goldschmidt_report as comparison  # noqa: E402
from goldschmidt_report import table  # noqa: E402

RHO_F, RHO_P, D, G = 1.2, 2526.0, 0.0025, 9.81
SIZE = (0.015, 0.15, 0.45)
CELLS = (2, 30, 90)
U_IN = 1.875
DT = 2.0e-5


def bed_reference(n):
    """Buoyant weight of the bed per area plus the air column's weight (Pa): what the pressure drop
    carries once the whole bed is suspended."""
    v = math.pi / 6.0 * D**3
    return n * (RHO_P - RHO_F) * v * G / (SIZE[0] * SIZE[1]) + RHO_F * G * SIZE[2]


def heights(z):
    z = np.asarray(z)
    return dict(h90=float(np.percentile(z, 90)), h99=float(np.percentile(z, 99)), z_mean=float(z.mean()))


def air_in_bed(alpha, uz, cells, height=0.25):
    """How the air crosses the bed: the interstitial vertical air speed at the cell centres of the
    layers below ``height`` (m), overall and in the cells denser than 0.6 and looser than 0.8 voidage
    (m/s, with their counts); ``alpha``, ``uz``: (z, y, x) cell arrays. A uniform bed carries one
    speed; a voidage that changes from cell to cell lets the air channel through the loose cells."""
    k = _layers_below(height, cells)
    a, u = np.asarray(alpha)[:k], np.asarray(uz)[:k]
    out = dict(height=height, alpha_min=float(a.min()), alpha_max=float(a.max()), uz_mean=float(u.mean()),
               uz_std=float(u.std()))
    for name, sel in (("dense", a < 0.6), ("loose", a > 0.8)):
        out[f"{name}_cells"] = int(sel.sum())
        out[f"{name}_uz"] = float(u[sel].mean()) if sel.any() else None
    return out


def _foam_vectors(path, name="internalField"):
    """The (n, 3) values of an ASCII OpenFOAM vector field's ``internalField``."""
    text = open(path).read()
    i = text.index(name)
    m = re.search(r"nonuniform\s+List<vector>\s*(\d+)\s*\(", text[i:])
    if m is None:
        m = re.match(rf"{name}\s+uniform\s+\(([^)]*)\);", text[i:i + 200])
        return np.array([m.group(1).split()], float)
    n = int(m.group(1))
    start = i + m.end()
    rows = re.findall(r"\(([^()]*)\)", text[start:text.index("\n)", start)])
    return np.array([r.split() for r in rows[:n]], float)


def inlet_drop(p_cells, p_top):
    """rho-weighted pressure drop from the inlet face to the top: p (z, y, x)-layer means of the two
    lowest layers of cells extrapolated to z = 0, minus the top's pressure (Pa, p already in Pa)."""
    p0, p1 = float(np.mean(p_cells[0])), float(np.mean(p_cells[1]))
    return 1.5 * p0 - 0.5 * p1 - p_top


# ---------------------------------------------------------------------------
# DPMFoam


def _dpkg_path(package, suffix):
    try:
        out = subprocess.run(["dpkg", "-L", package], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    hits = [line for line in out.splitlines() if line.endswith(suffix)]
    return hits[0] if hits else None


def _foam_list(path, name="internalField"):
    """The values of an ASCII OpenFOAM field's ``internalField`` (a uniform value gives one number)."""
    text = open(path).read()
    i = text.index(name)
    head = text[i:i + 200]
    m = re.match(rf"{name}\s+uniform\s+([^;]+);", head)
    if m:
        return np.array([float(m.group(1))])
    m = re.search(r"nonuniform\s+List<scalar>\s*(\d+)\s*\(", text[i:])
    n = int(m.group(1))
    start = i + m.end()
    return np.array(text[start:text.index(")", start)].split()[:n], float)


def _positions(path):
    """Cartesian centres from a cloud's ``positions`` file (the (x y z) celli format)."""
    text = open(path).read()
    rows = re.findall(r"^\(([^()]+)\)\s+-?\d+", text, re.M)
    return np.array([r.split() for r in rows], float)


def perturbed_positions(pos, seed):
    """``pos`` with each centre moved by up to ``PERTURBATION`` in each direction (uniform, seed ``seed``):
    the same displacements for DPMFoam's cloud and ours."""
    return pos + np.random.default_rng(int(seed)).uniform(-PERTURBATION, PERTURBATION, pos.shape)


def run_dpmfoam(t_end, write_interval, every, keep_dir=None, perturbed=None, velocity_interpolation=None,
                drag=True, cells=CELLS, x_walls=False):
    tutorial = _dpkg_path("openfoam-examples", "lagrangian/DPMFoam/Goldschmidt")
    bashrc = _dpkg_path("openfoam", "openfoam/etc/bashrc")
    if tutorial is None or bashrc is None:
        raise SystemExit("DPMFoam not installed: apt-get install -y openfoam openfoam-examples")
    work = keep_dir or tempfile.mkdtemp(prefix="goldschmidt-dpmfoam-")
    if os.path.exists(work) and os.listdir(work):
        shutil.rmtree(work)  # main() refused a non-empty --peer-dir without --force
    shutil.copytree(tutorial, work, dirs_exist_ok=True)
    gz = os.path.join(work, "constant", "kinematicCloudPositions.gz")
    if os.path.exists(gz):
        subprocess.run(["gunzip", "-f", gz], check=True)
    if perturbed is not None:
        cloud = os.path.join(work, "constant", "kinematicCloudPositions")
        lines = open(cloud).readlines()
        first, last = lines.index("(\n"), len(lines) - 1 - lines[::-1].index(")\n")
        pos = perturbed_positions(_positions_initial(cloud), perturbed)
        open(cloud, "w").writelines(lines[:first + 1] + [f"({x:.9f} {y:.9f} {z:.9f})\n" for x, y, z in pos]
                                    + lines[last:])
    if velocity_interpolation is not None:
        # How the air velocity reaches the parcels (the tutorial's cellPoint, or cell: the value of
        # the cell holding the centre).
        props = os.path.join(work, "constant", "kinematicCloudProperties")
        text = open(props).read()
        text, n = re.subn(r"(^\s*U\.air\s+)\w+;", rf"\g<1>{velocity_interpolation};", text, flags=re.M)
        if n != 1:
            raise RuntimeError(f"{props}: no single U.air interpolation entry to set")
        open(props, "w").write(text)
    if tuple(cells) != CELLS:
        mesh = os.path.join(work, "system", "blockMeshDict")
        text, n = re.subn(r"^(\s*hex\s*\([0-9 ]+\)\s*)\(\s*2\s+30\s+90\s*\)",
                          rf"\g<1>({cells[0]} {cells[1]} {cells[2]})", open(mesh).read(), flags=re.M)
        if n != 1:
            raise RuntimeError(f"{mesh}: no single (2 30 90) block to set")
        open(mesh, "w").write(text)
    if not drag:
        # Gravity and contacts only: the DEM's collapse onto the wall, with no fluid force on the parcels.
        props = os.path.join(work, "constant", "kinematicCloudProperties")
        text, n = re.subn(r"\n\s*ErgunWenYuDrag\s*\{[^}]*\}", "", open(props).read())
        if n != 1:
            raise RuntimeError(f"{props}: no single ErgunWenYuDrag entry to remove")
        open(props, "w").write(text)
    if x_walls:
        # The x faces as walls for the spheres, as ours: they meet them in the wall contact model, at
        # their surface, not their centre. The air still slips along them: with no-slip faces the
        # tutorial's cellPoint interpolation would hand the parcels an air velocity pulled to zero at
        # the faces, one cell away on this grid (ours takes the cell's value there).
        for rel, kind in (("system/blockMeshDict", "type wall;"), ("0/U.air", "type slip;"),
                          ("0/p", "type fixedFluxPressure; phi phi.air; value $internalField;")):
            path = os.path.join(work, rel)
            text, n = re.subn(r"(frontAndBack\s*\{\s*)type\s+symmetry;", rf"\g<1>{kind}", open(path).read())
            if n != 1:
                raise RuntimeError(f"{path}: no single frontAndBack symmetry entry to make a wall")
            open(path, "w").write(text)
    ctrl = os.path.join(work, "system", "controlDict")
    text = open(ctrl).read()
    for key, value in (("endTime", f"{t_end:g}"), ("writeInterval", f"{write_interval:g}"), ("writeFormat", "ascii"),
                       ("writePrecision", "8")):
        text = re.sub(rf"^{key}\s+[^;]*;", f"{key}         {value};", text, flags=re.M)
    # The inlet patch's area-averaged (kinematic) pressure every fluid step: snapshots of p are noisy
    # (a sphere crossing a cell face changes that cell's alpha by 0.04 in one step; ddt(alpha) enters
    # the pressure equation), so the pressure drop is averaged over each sampling interval.
    text = re.sub(r"\n\s*// \*+ //\s*$", "\n", text.rstrip()) + """

functions
{
    inletPressure
    {
        type            surfaceFieldValue;
        libs            ("libfieldFunctionObjects.so");
        regionType      patch;
        name            bottom;
        operation       areaAverage;
        fields          (p);
        writeFields     false;
        writeControl    timeStep;
        writeInterval   1;
        log             false;
    }
}
"""
    open(ctrl, "w").write(text)
    env_cmd = f"set +u; source {bashrc} >/dev/null 2>&1; set -u; "
    subprocess.run(["bash", "-c", env_cmd + "blockMesh > log.blockMesh 2>&1"], cwd=work, check=True)
    t0 = time.perf_counter()
    proc = subprocess.run(["bash", "-c", env_cmd + "DPMFoam > log.DPMFoam 2>&1"], cwd=work)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"DPMFoam failed ({proc.returncode}); see {work}/log.DPMFoam")
    result = collect_dpmfoam(work, every, wall, cells)
    if keep_dir is None:
        shutil.rmtree(work, ignore_errors=True)
    return result


def _layers_below(height, cells):
    """Cell layers whose tops lie at or below ``height`` (m) on a grid of ``cells``."""
    return int(round(height / (SIZE[2] / cells[2])))


def collect_dpmfoam(work, every, wall=None, cells=CELLS):
    """The series and frames of a finished DPMFoam run in ``work`` (its log and write times)."""
    log = open(os.path.join(work, "log.DPMFoam")).read()
    series = []
    for k, block in enumerate(re.split(r"\nTime = ", log)[1:], 1):
        m = re.search(r"Current mass in system\s*=\s*([0-9.eE+-]+)", block)
        p = re.search(r"Linear momentum\s*=\s*\(([^)]*)\)", block)
        if k % every == 0 and m and p:
            series.append(dict(t=float(block.split("\n", 1)[0]), vz=float(p.group(1).split()[2]) / float(m.group(1))))
    steps = len(re.findall(r"^Time = ", log, re.M))
    inlet_p = []  # (t, kinematic p averaged over the bottom patch) every fluid step
    for path in glob.glob(os.path.join(work, "postProcessing", "inletPressure", "*", "surfaceFieldValue*.dat")):
        for line in open(path):
            if line.strip() and not line.startswith("#"):
                t, v = line.split()[:2]
                inlet_p.append((float(t), float(v)))
    inlet_p.sort()
    # The pressure drop (Pa) averaged over each sampling interval of the velocity series.
    if inlet_p:
        ts, ps = np.array(inlet_p).T
        prev = 0.0
        for r in series:
            sel = (ts > prev + 1e-12) & (ts <= r["t"] + 1e-12)
            if sel.any():
                r["dp_mean"] = float(RHO_F * ps[sel].mean())
            prev = r["t"]
    pos0 = _positions_initial(os.path.join(work, "constant", "kinematicCloudPositions"))
    frames = [dict(t=0.0, dp=None, **heights(pos0[:, 2]))]
    for d in sorted((x for x in os.listdir(work) if re.fullmatch(r"[0-9.eE+-]+", x) and float(x) > 0), key=float):
        t = float(d)
        p = _foam_list(os.path.join(work, d, "p")).reshape(tuple(cells)[::-1])  # (z, y, x): x fastest
        alpha = _foam_list(os.path.join(work, d, "alpha.air"))
        pos = _positions(os.path.join(work, d, "lagrangian", "kinematicCloud", "positions"))
        uz = _foam_vectors(os.path.join(work, d, "U.air"))[:, 2]
        shape = tuple(cells)[::-1]
        air = air_in_bed(alpha.reshape(shape), uz.reshape(shape) if uz.size > 1 else np.full(shape, uz[0]), cells)
        frames.append(dict(t=t, dp=RHO_F * inlet_drop(p, 0.0), alpha_min=float(alpha.min()), air=air,
                           alpha_bed_mean=float(alpha.reshape(shape)[:_layers_below(0.2, cells)].mean()),
                           **heights(pos[:, 2])))
    if wall is None:  # an earlier run: its own clock (ClockTime, s) from the log
        clocks = re.findall(r"ClockTime = ([0-9.]+) s", log)
        wall = float(clocks[-1]) if clocks else float("nan")
    # Its DEM step: the collision subcycles per fluid step, sized from the fastest sphere each step.
    cycles = [int(x) for x in re.findall(r"^\s*(\d+) move-collide subCycles", log, re.M)]
    subcycles = dict(min=min(cycles), max=max(cycles), mean=float(np.mean(cycles))) if cycles else None
    return dict(code="DPMFoam (OpenFOAM v1912)", wall_s=wall, fluid_steps=steps, simulated_s=steps * DT,
                fluid_dt=DT, wall_per_fluid_step_s=wall / max(steps, 1), particles=int(len(pos0)),
                collision_subcycles=subcycles, initial_alphac=_initial_alphac(pos0, cells), cells=list(cells),
                series=series, frames=frames)


def _positions_initial(path):
    text = open(path).read()
    return np.array(re.findall(r"^\(\s*([-0-9.eE+]+)\s+([-0-9.eE+]+)\s+([-0-9.eE+]+)\s*\)", text, re.M), float)


def _initial_alphac(pos, cells=CELLS):
    """DPMFoam's alpha.air at t = 0: 1 - particle volume summed over the cell holding each centre
    (KinematicCloud::theta), as seen by each particle (ErgunWenYu takes the cell value)."""
    lo = np.array([-SIZE[0] / 2, -SIZE[1] / 2, 0.0])
    h = np.array(SIZE) / np.array(cells)
    idx = np.clip(np.floor((pos - lo) / h).astype(int), 0, np.array(cells) - 1)
    count = np.zeros(tuple(cells))
    np.add.at(count, tuple(idx.T), 1)
    alpha = 1.0 - count * (math.pi / 6 * D**3) / np.prod(h)
    seen = alpha[tuple(idx.T)]
    values, counts = np.unique(np.round(seen, 3), return_counts=True)
    return dict(mean_seen=float(seen.mean()), min=float(seen.min()), max=float(seen.max()),
                particles_per_value={f"{v:.3f}": int(c) for v, c in zip(values, counts)})


# ---------------------------------------------------------------------------
# cfddem-jax


SETUP = ("24,750 glass spheres (d = 2.5 mm, rho 2526 kg/m^3) on the tutorial's lattice (3 mm apart, 0.25 mm "
         "above the wall), in air (rho 1.2 kg/m^3, mu 1.2e-5 Pa s), in a 15 x 150 x 450 mm column on 2 x 30 x 90 "
         "cells with walls at the sides, a velocity inlet of 1.875 m/s (superficial) at the bottom and a "
         "pressure outlet on top; fluid step 2e-5 s. DPMFoam: ErgunWenYu drag, pairSpringSliderDashpot "
         "contacts (E 1e8 Pa, nu 0.35, damping alpha 0.02, friction 0.10; walls E 1e8, nu 0.23, friction 0.09, "
         "each collision resolved in 12 steps) and a rebound patch model (e 0.97); its air starts at rest (the "
         "first step sets it moving) and its x faces are symmetry planes (the air slips along them, a sphere "
         "rebounds only when its centre crosses one). Ours: Gidaspow drag, Hertz contacts (E 1e8 Pa, nu 0.35, "
         "restitution 0.97, friction 0.10; walls 0.09), 12 DEM substeps per fluid step, the air starting as "
         "plug flow at the inlet's speed, walls on all four sides.")
PERTURBATION = 1.0e-6  # m: each centre moved by up to this in each direction (0.04% of d), seed N
VARIANTS = ("configured", "face-velocity", "centroid", "substeps-24", "no-kick", "model-b",
            "perturbed-1", "perturbed-2", "perturbed-3", "liggghts", "jacobi", "no-drag", "x-periodic",
            "x-symmetry", "central")
# Run by default: every variant that runs alone (x-symmetry only runs with no-drag).
DEFAULT_VARIANTS = tuple(v for v in VARIANTS if v != "x-symmetry")
UPDATES = {"centroid": {"coupling.kernel": "centroid"}, "central": {"fluid.advection": "central"},
           "no-kick": {"coupling.pressure_kick": False},
           "model-b": {"coupling.formulation": "B"}, "jacobi": {"fluid.preconditioner": "jacobi"},
           # Di Felice's law with both C_D constants 1e-9: a drag 1e-18 of the real one, the rest of the
           # coupled step (substeps, walls, lists, the fluid) unchanged: the DEM's own collapse.
           "no-drag": {"drag.law": "di_felice", "drag.d": 1e-9, "drag.e": 1e-9},
           # DPMFoam's x faces are symmetry planes: no wall contact, a sphere rebounds only when its centre
           # crosses one. Periodic x faces in ours likewise leave the spheres free to spread along x.
           "x-periodic": {"domain.x_lo": "periodic", "domain.x_hi": "periodic"}}
# and x-symmetry: the x walls moved out by a radius (_centre_walls_in_x); substeps-N:
# coupling.substeps = N (_substeps); cells-NXxNYxNZ: domain.cells (_cells); repeat-N: nothing
# changed, the same run again under another name (how far two runs of one setup differ)


def _peer_options(variant):
    """``run_dpmfoam``'s keywords for a DPMFoam variant (``perturbed-1+no-drag``), None if unknown."""
    options = {}
    for part in variant.split("+"):
        m = re.fullmatch(r"perturbed-([0-9]+)", part)
        if m:
            options["perturbed"] = int(m.group(1))
        elif part == "no-drag":
            options["drag"] = False
        elif part == "U-cell":
            options["velocity_interpolation"] = "cell"
        elif part == "x-walls":
            options["x_walls"] = True
        elif _cells(part):
            options["cells"] = _cells(part)
        else:
            return None
    return options


def _cells(part):
    """The grid (nx, ny, nz) of a variant part ``cells-NXxNYxNZ``, else None."""
    m = re.fullmatch(r"cells-([1-9][0-9]*)x([1-9][0-9]*)x([1-9][0-9]*)", part)
    return tuple(int(x) for x in m.groups()) if m else None


def _known_variant(variant):
    """Whether each part of one of our variants (``perturbed-1+substeps-24``) is known."""
    return all(x in VARIANTS or _substeps(x) or _cells(x) or re.fullmatch(r"repeat-[1-9][0-9]*", x)
               for x in variant.split("+"))


def _centre_walls_in_x(cfg):
    """The column with its x walls moved out by a sphere's radius and the spheres with them: a sphere
    then meets an x wall only when its centre reaches the old face, as at DPMFoam's symmetry planes,
    and nothing lies beyond it (unlike periodic faces). The air column widens by the same 2.5 mm,
    which changes the voidage: the variant is for runs without drag only."""
    import cfddem_jax as cd

    r = float(cfg.particles.radius)
    pos = np.asarray(cfg.particles.positions) + np.array([r, 0.0, 0.0])
    size = (float(cfg.domain.size[0]) + 2.0 * r, *cfg.domain.size[1:])
    return cd.with_updates(cfg, {"domain.size": size, "particles.positions": tuple(map(tuple, pos))})


def _substeps(part):
    """N of a variant part ``substeps-N`` (DEM substeps per fluid step), else None."""
    m = re.fullmatch(r"substeps-([1-9][0-9]*)", part)
    return int(m.group(1)) if m else None


def run_ours(t_end, every, write_every, variant):
    import jax

    import cfddem_jax as cd
    from cfddem_jax import exchange
    from cfddem_jax.lab import bench

    parts = variant.split("+")  # "perturbed-1+substeps-24": both changes in one run
    perturbed = next((x for x in parts if x.startswith("perturbed-")), None)
    if perturbed is not None:
        # The tutorial's lattice is exactly regular; how it collapses onto the wall may hang on
        # symmetry. The same lattice with each centre moved by < 1 µm measures that sensitivity.
        pos = perturbed_positions(bench.goldschmidt_positions(), perturbed.split("-")[1])
        with tempfile.TemporaryDirectory() as tmp:
            csv = os.path.join(tmp, "positions.csv")
            np.savetxt(csv, pos, delimiter=",", header="x,y,z", comments="")
            cfg = bench.goldschmidt_config(positions_path=csv, t_end=t_end)
    else:
        cfg = bench.goldschmidt_config(t_end=t_end)
    if "x-symmetry" in parts:
        cfg = _centre_walls_in_x(cfg)
    for part in parts:
        if part in UPDATES:
            cfg = cd.with_updates(cfg, UPDATES[part])
        elif _substeps(part):
            cfg = cd.with_updates(cfg, {"coupling.substeps": _substeps(part)})
        elif _cells(part):
            cfg = cd.with_updates(cfg, {"domain.cells": _cells(part)})
    cells = tuple(cfg.domain.cells)
    state, params = cd.init(cfg)
    step = cd.make_step(cfg)
    coupled = None
    if "liggghts" in parts:
        # Our fluid with LIGGGHTS as the DEM (partitioned, serial): the same Hertz law, another code.
        from cfddem_jax import partitioned as pt

        coupled = pt.Coupled(cfg, pt.InProcess(pt.dem_factory("liggghts"), timeout=600.0))
    eps0 = np.asarray(state.fluid.eps)  # (x, y, z)
    n = int(state.position.shape[0])
    nominal = float(cfg.domain.inlet_velocity)
    n_steps = int(round(t_end / cfg.time.dt))
    pos0 = np.asarray(state.position)
    dz = cfg.domain.spacing[2]
    layer0 = np.floor(pos0[:, 2] / dz)  # the layer of cells holding each centre at the start
    # The voidage each drag sees at the start, by the run's own kernel.
    dom = cfg.domain
    seen0 = np.asarray(exchange.interpolate(
        exchange.stencil(state.position, dom.cells, dom.spacing, dom.periodic, cfg.coupling.kernel), state.fluid.eps))
    series, frames, inlet = [], [dict(t=0.0, dp=None, **heights(pos0[:, 2]))], []

    def inflow(s):
        """The superficial velocity through the inlet face, eps u averaged over it (m/s)."""
        return float(np.mean(np.asarray(s.fluid.eps)[:, :, 0] * np.asarray(s.fluid.u[2])[:, :, 0]))

    held = nominal
    compile_s, t_start, done = None, time.perf_counter(), 0
    while done < n_steps:
        k = min(every, n_steps - done)
        if variant == "face-velocity":
            # Feedback on the measured inflow: U_in <- U_in * target / inflow, target = eps_inlet * nominal.
            target = nominal * float(np.mean(np.asarray(state.fluid.eps)[:, :, 0]))
            u_in = float(params.domain.inlet_velocity) * target / held
            params = cd.with_params(params, {"domain.inlet_velocity": u_in})
        t0 = time.perf_counter()
        sub = k // 10 if k % 10 == 0 else k
        if coupled is not None:
            state, saved = coupled.rollout(k, sub)
        else:
            state, saved = cd.rollout(step, state, params, n_steps=k, save_every=sub)
        jax.block_until_ready(state.position)
        p_saved = np.asarray(saved.p)  # (frames, x, y, z)
        drops = [inlet_drop(np.moveaxis(q, 2, 0), float(params.domain.outlet_pressure)) for q in p_saved]
        if compile_s is None:
            compile_s = time.perf_counter() - t0  # the first block, compilation included
        done += k
        v = np.asarray(state.velocity)
        eps = np.asarray(state.fluid.eps)
        t = done * cfg.time.dt
        held = inflow(state)
        z = np.asarray(state.position)[:, 2]
        series.append(dict(t=t, vz=float(v[:, 2].mean()), dp_mean=float(np.mean(drops)),
                           # a sphere's drag sees its cell's voidage (centroid kernel) or its cells' (trilinear):
                           # where the bed's cells change together, the whole bed's drag steps
                           crossed=float(np.mean(np.floor(z / dz) != layer0)), eps_min=float(eps.min())))
        inlet.append(dict(t=t, superficial=held, inlet_velocity=float(params.domain.inlet_velocity)))
        if done % write_every == 0 or done == n_steps:
            p = np.moveaxis(np.asarray(state.fluid.p), 2, 0)  # (z, y, x)
            uz = np.asarray(state.fluid.u[2])  # (x, y, z + 1) faces: the cell centre is their mean
            air = air_in_bed(eps.transpose(2, 1, 0), (0.5 * (uz[:, :, 1:] + uz[:, :, :-1])).transpose(2, 1, 0), cells)
            frames.append(dict(t=t, dp=inlet_drop(p, float(params.domain.outlet_pressure)), air=air,
                               # the lowest 40 layers (0.2 m), as DPMFoam's alpha_bed_mean
                               eps_min=float(eps.min()),
                               eps_bed_mean=float(eps[:, :, :_layers_below(0.2, cells)].mean()),
                               **heights(z)))
        print(f"  ours ({variant}) t = {t:.4f} s  vz = {series[-1]['vz']:+.5f}  "
              f"inlet superficial = {held:.3f} m/s", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t_start
    if coupled is not None:
        coupled.close()
    cd.check(state, cfg)
    return dict(code=f"cfddem-jax ({variant})", wall_s=wall, first_block_s=compile_s, fluid_steps=n_steps,
                substeps=cfg.coupling.substeps, kernel=cfg.coupling.kernel, simulated_s=t_end, particles=n,
                initial_eps=dict(mean_seen=float(seen0.mean()), min_seen=float(seen0.min()),
                                 max_seen=float(seen0.max()),
                                 # the lowest 59 layers: the bed's height at the start (0.2955 m)
                                 bed_cells_mean=float(eps0[:, :, :_layers_below(0.2955, cells)].mean()),
                                 inlet_cells=float(eps0[:, :, 0].mean())),
                series=series, inlet=inlet, frames=frames)


# ---------------------------------------------------------------------------


def report(result):
    runs = result["runs"]
    t_end = result["time"]
    times = sorted({0.002, 0.01, 0.02, *[round(0.01 * k, 6) for k in range(3, 11)]} & {
        round(r["t"], 6) for r in runs["ours-configured"]["series"]})
    free = dict(series=[dict(t=t, vz=-G * t) for t in times], frames=[])
    frames_t = [f["t"] for f in runs["ours-configured"]["frames"]]
    print("mean vertical particle velocity (m/s)\n" + table(dict(runs, **{"free fall": free}), times, "vz", "{:+.4f}"))
    print(f"\npressure drop inlet-outlet (Pa), mean over the preceding sampling interval (DPMFoam: inlet patch "
          f"every step; ours: every tenth step); suspended bed + air column = {result['bed_weight_per_area_pa']:.0f} Pa\n"
          + table(runs, times, "dp_mean", "{:.0f}"))
    print("\npressure drop inlet-outlet (Pa), snapshot at write times\n" + table(runs, frames_t, "dp", "{:.0f}"))
    print("\nbed height, 90th percentile of centres (m)\n" + table(runs, frames_t, "h90", "{:.4f}"))
    print("\nmean centre height (m)\n" + table(runs, frames_t, "z_mean", "{:.4f}"))
    print(f"\nsimulated {t_end:g} s; wall s: " + ", ".join(
        f"{k} {v['wall_s']:.0f} ({v['fluid_steps']} fluid steps)" for k, v in runs.items()))


def _refuse_existing(paths, force):
    for path in paths:
        if path and os.path.exists(path) and not force:
            raise SystemExit(f"goldschmidt_peer: {path} exists; use --force to replace it")


def _read_json(path, option):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise SystemExit(f"goldschmidt_peer: {option} {path}: cannot read it ({e})") from None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--time", type=float, default=0.1, help="simulated seconds (default 0.1)")
    ap.add_argument("--every", type=int, default=100, help="fluid steps between velocity samples (100 = 2 ms)")
    ap.add_argument("--write-interval", type=float, default=0.01,
                    help="simulated seconds between pressure-drop / bed-height samples (DPMFoam write times)")
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                    help="our runs (default: each that runs alone), any of: configured (as goldschmidt_config; "
                         "always run), face-velocity (inflow "
                         "held at 1.875 m/s times the inlet cells' voidage), centroid (voidage and drag binned "
                         "into the cell holding each centre, as DPMFoam bins them), "
                         "substeps-N (N DEM substeps, 24: twice as many), no-kick (coupling.pressure_kick = false), "
                         "model-b (coupling.formulation = B), jacobi (fluid.preconditioner = jacobi), central "
                         "(fluid.advection = central), "
                         "perturbed-N (each centre moved by up to 1 µm, random seed N), liggghts (LIGGGHTS as "
                         "the DEM), no-drag (gravity and contacts only), x-periodic (periodic x faces, as DPMFoam's "
                         "symmetry planes leave the spheres free along x), x-symmetry (x walls moved out by a radius: "
                         "a sphere meets one at its centre; only with no-drag, as the air column widens), "
                         "cells-NXxNYxNZ (another grid), repeat-N (nothing changed, N only a label: the same run "
                         "again, to measure how far two runs of one setup differ; the report reads "
                         "perturbed-1+cells-5x25x75+repeat-1); join parts with + (perturbed-1+substeps-24)")
    ap.add_argument("--merge", metavar="FILE", action="append", default=[],
                    help="start from the runs of an earlier --out file (its DPMFoam run too, unless a peer option is "
                         "given) and run only --variants; repeat it to join several files (a later file's run of "
                         "the same name wins)")
    ap.add_argument("--skip-peer", action="store_true", help="run no DPMFoam (keep a merged file's)")
    ap.add_argument("--peer-json", help="reuse the DPMFoam part of an earlier --out file")
    ap.add_argument("--peer-dir", help="run DPMFoam in DIR and keep it (default: a temporary folder, removed)")
    ap.add_argument("--peer-from", help="read a finished DPMFoam run kept with --peer-dir instead of running it")
    ap.add_argument("--peer-velocity-interpolation", choices=("cell", "cellPoint"),
                    help="also run DPMFoam with this interpolation of the air velocity to the parcels "
                         "(the tutorial's is cellPoint): run DPMFoam-U-SCHEME")
    ap.add_argument("--peer-perturbed", default="", metavar="SEEDS",
                    help="also run DPMFoam on the lattice of perturbed-N for each N of SEEDS (1,2: two runs)")
    ap.add_argument("--peer-variants", default="", metavar="LIST",
                    help="also run DPMFoam once per entry, each any of perturbed-N, no-drag (gravity and "
                         "contacts only), U-cell, cells-NXxNYxNZ (another grid), x-walls (the spheres meet walls "
                         "on the x faces, as ours, in place of symmetry planes), joined with + "
                         "(perturbed-1+no-drag): run DPMFoam-ENTRY")
    ap.add_argument("--air-at", type=float, metavar="T",
                    help="also run each of --air-variants for T simulated seconds and keep how the air crosses "
                         "the bed at T (the JSON's air; needs no long runs: 0.01 s takes DPMFoam about 5 min)")
    ap.add_argument("--air-variants", default="DPMFoam,ours-configured,ours-centroid", metavar="LIST",
                    help="runs for --air-at: DPMFoam, DPMFoam-V (V as in --peer-variants), ours-V (V as in "
                         "--variants)")
    ap.add_argument("--out", default="goldschmidt_peer.json", help="the JSON written (default goldschmidt_peer.json)")
    ap.add_argument("--plot", help="the PNG of the three comparisons, the section's figure (default: --out with "
                    ".png; with --from-json, none unless given)")
    ap.add_argument("--from-json", help="print the tables (and --plot) of an earlier --out file, run nothing")
    ap.add_argument("--force", action="store_true", help="replace existing --out / --plot files")
    a = ap.parse_args(argv)
    if a.from_json:
        _refuse_existing([a.plot], a.force)
        result = _read_json(a.from_json, "--from-json")
        report(result)
        if a.plot:
            comparison.plot(result, a.plot)
        return
    a.plot = a.plot or os.path.splitext(a.out)[0] + ".png"
    _refuse_existing([a.out, a.plot], a.force)
    if a.peer_dir and os.path.isdir(a.peer_dir) and os.listdir(a.peer_dir) and not a.force:
        raise SystemExit(f"goldschmidt_peer: --peer-dir {a.peer_dir} is not empty; its contents would be "
                         "replaced: use --force, or name an empty or new folder")
    merged, air = {}, {}
    for path in a.merge:
        earlier = _read_json(path, "--merge")
        if not isinstance(earlier, dict) or not isinstance(earlier.get("runs"), dict):
            raise SystemExit(f"goldschmidt_peer: --merge {path}: no runs in it")
        if abs(float(earlier.get("time", -1.0)) - a.time) > 1e-12:
            raise SystemExit(f"goldschmidt_peer: --merge {path} ran {earlier.get('time')} s, not --time {a.time}")
        merged.update(earlier["runs"])
        if isinstance(earlier.get("air"), dict):
            air.update(earlier["air"])
    variants = [v for v in a.variants.split(",") if v]
    if "ours-configured" not in merged and "configured" not in variants:
        variants = ["configured"] + variants
    unknown = [v for v in variants if not _known_variant(v)]
    if unknown:
        raise SystemExit(f"goldschmidt_peer: --variants {','.join(unknown)}: unknown; known: {', '.join(VARIANTS)}")
    coupled_wide = [v for v in variants + [x[5:] for x in a.air_variants.split(",") if x.startswith("ours-")]
                    if "x-symmetry" in v.split("+") and "no-drag" not in v.split("+")]
    if coupled_wide:
        raise SystemExit(f"goldschmidt_peer: variant {','.join(coupled_wide)}: x-symmetry widens the air "
                         "column, so it runs only with no-drag (x-symmetry+no-drag)")
    try:
        peer_seeds = [int(x) for x in a.peer_perturbed.split(",") if x]
    except ValueError:
        raise SystemExit(f"goldschmidt_peer: --peer-perturbed {a.peer_perturbed}: seeds are integers, "
                         "comma-separated") from None
    peer_variants = [f"perturbed-{seed}" for seed in peer_seeds] + [v for v in a.peer_variants.split(",") if v]
    bad = [v for v in peer_variants if _peer_options(v) is None]
    if bad:
        raise SystemExit(f"goldschmidt_peer: --peer-variants {','.join(bad)}: unknown; each is perturbed-N, "
                         "no-drag, U-cell, cells-NXxNYxNZ or x-walls, joined with +")
    air_runs = [v for v in a.air_variants.split(",") if v] if a.air_at else []
    bad = [v for v in air_runs if not (v == "DPMFoam" or (v.startswith("DPMFoam-") and _peer_options(v[8:]))
                                       or (v.startswith("ours-") and _known_variant(v[5:])))]
    if bad:
        raise SystemExit(f"goldschmidt_peer: --air-variants {','.join(bad)}: unknown; each is DPMFoam, DPMFoam-V "
                         "or ours-V")
    if a.air_at is not None and not 0 < a.air_at <= a.time:
        raise SystemExit(f"goldschmidt_peer: --air-at {a.air_at}: must be in (0, --time = {a.time}]")
    write_every = max(1, int(round(a.write_interval / DT)))
    if write_every % a.every:
        raise SystemExit("goldschmidt_peer: --write-interval must be a multiple of --every fluid steps")
    runs = {k: v for k, v in merged.items() if k == "DPMFoam"}
    runs.update((k, v) for k, v in merged.items() if k != "DPMFoam")
    if a.peer_json:
        try:
            runs["DPMFoam"] = _read_json(a.peer_json, "--peer-json")["runs"]["DPMFoam"]
        except (KeyError, TypeError):
            raise SystemExit(f"goldschmidt_peer: --peer-json {a.peer_json}: no runs.DPMFoam in it") from None
    elif a.peer_from:
        runs["DPMFoam"] = collect_dpmfoam(a.peer_from, a.every)
    elif not a.skip_peer and "DPMFoam" not in runs:
        print(f"DPMFoam, {a.time} s ...", file=sys.stderr, flush=True)
        runs["DPMFoam"] = run_dpmfoam(a.time, a.write_interval, a.every, a.peer_dir)
    if a.peer_velocity_interpolation:
        scheme = a.peer_velocity_interpolation
        print(f"DPMFoam, U.air interpolated {scheme}, {a.time} s ...", file=sys.stderr, flush=True)
        run = run_dpmfoam(a.time, a.write_interval, a.every, velocity_interpolation=scheme)
        runs[f"DPMFoam-U-{scheme}"] = dict(run, code=f"{run['code']}, U.air {scheme}")
    for variant in peer_variants:
        print(f"DPMFoam, {variant}, {a.time} s ...", file=sys.stderr, flush=True)
        run = run_dpmfoam(a.time, a.write_interval, a.every, **_peer_options(variant))
        runs[f"DPMFoam-{variant}"] = dict(run, code=f"{run['code']}, {variant}")
    for variant in variants:
        print(f"cfddem-jax ({variant}), {a.time} s ...", file=sys.stderr, flush=True)
        runs[f"ours-{variant}"] = run_ours(a.time, a.every, write_every, variant)
    for name in air_runs:
        print(f"{name}, {a.air_at} s, for the air in the bed ...", file=sys.stderr, flush=True)
        if name.startswith("DPMFoam"):
            run = run_dpmfoam(a.air_at, a.air_at, a.every, **_peer_options(name[8:]) if name != "DPMFoam" else {})
        else:
            run = run_ours(a.air_at, a.every, max(1, int(round(a.air_at / DT))), name[5:])
        air[name] = dict(run["frames"][-1]["air"], t=run["frames"][-1]["t"])
    n = runs["ours-configured"]["particles"]
    result = dict(problem="Goldschmidt column, 24,750 spheres d = 2.5 mm in air, inlet 1.875 m/s", time=a.time,
                  setup=SETUP,
                  bed_weight_per_area_pa=bed_reference(n), air_column_pa=RHO_F * G * SIZE[2], runs=runs)
    if air:
        result["air"] = air  # run name -> how the air crosses the bed at its t
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:  # the runs first: an hour of DPMFoam outlives a section that fails
        json.dump(result, f, indent=1)
    os.replace(tmp, a.out)
    try:
        comparison.write(result, a.out, a.plot)
    except comparison.ComparisonError as e:
        raise SystemExit(f"goldschmidt_peer: {a.out} holds the runs but no section: {e}") from None
    report(result)
    print(f"wrote {a.out} and {a.plot}")


if __name__ == "__main__":
    main()
