"""Fit the drag constants to settling data by gradient descent through coupled rollouts.

Each data row (voidage eps, measured settling velocity u, particle and fluid properties) becomes
a small periodic box of settling spheres (:func:`row_config`); the loss runs all of them with
the coupled solver and compares the simulated mean settling velocity with the measured one,

    L = sum_i w_i ((u_sim,i - u_i) / u_i)^2 / sum_i w_i,

and ``jax.value_and_grad`` of it, jitted as one function, goes through every rollout
(``jax.checkpoint`` per output chunk bounds the memory). The fit (:func:`fit`) hands the rows'
boxes to :func:`cfddem_jax.fitting.fit` as a model (:func:`settling_model`): the constants in
their own units, within the configuration's ranges (``config.PHYSICAL``: a, d, e > 0, b in
[0, 100], c in [-10, 10] for Di Felice). The law is Di Felice's by default; ``law=`` names any other
law of :data:`cfddem_jax.drag.LAWS` with constants (:func:`law_constants`), fitted the same way.

The box: periodic on all faces, so a uniform suspension settles forever without a bed or a top
front. Gravity along a periodic axis is balanced by a mean pressure gradient carrying the
mixture's weight, ``domain.pressure_difference = rho_mix g L`` (the fluid then feels
eps (rho_mix - rho_f) g upward, the particles V (rho_mix - rho_p) g: the net force on the box
is zero, as in a closed vessel). The settling velocity is measured relative to the mixture's
zero-volume-flux frame, u = -(v_p - j) with j the total volume flux per area, which is what a
closed vessel measures; it is averaged over the second half of the run.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import re
from dataclasses import dataclass
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from . import drag, fitting
from ._pytree import slice_members, tile_members
from .config import (RELAXED_MAX_SOLID_FRACTION, Config, ConfigError, ContactConfig, CouplingConfig, DomainConfig,
                     DragConfig, FluidConfig, OutputConfig, ParticlesConfig, TimeConfig, check_physical, contact_time,
                     get, physical_range, validate)
from .correlations import GRAVITY
from .drag import sphere_volume
from .exchange import drag_along_slip, settling_velocity
from .fitting import (METHODS, Evaluation, FitResult, Observations,  # noqa: F401  (the calibration's public names)
                      repeated)
from .fluid import face_voidage
from .packing import periodic_cube
from .paths import write_text
from .simulation import dtype_of, init as init_state, static_of, terminal_velocity
from .step import SimulationError, Step, check, rollout, stack_states

CONSTANTS = ("a", "b", "c", "d", "e")  # the default law's (Di Felice); any law's: law_constants
DEFAULT_LAW = "di_felice"
PROPERTIES = ("radius", "rho_p", "rho_f", "mu")  # m, kg/m^3, kg/m^3, Pa s
FLUID_STEP_MARGIN = 0.5
# The box's numerical error, relative: the largest of the convergence study (0.09 %, docs/calibration.md),
# rounded up. Part of every row's uncertainty, so exact data fit by a near-exact box keep a finite chi^2.
BOX_ERROR = 1e-3


class DataError(ValueError):
    """A malformed data file: names the file, the line and the column."""

    def __init__(self, path, line, column, message):
        where = f"{path}, line {line}" if line else str(path)
        super().__init__(f"{where}, column {column!r}: {message}" if column else f"{where}: {message}")


@dataclass(frozen=True)
class DataRow:
    """One measurement: voidage (-), settling velocity (m/s, positive down), properties in SI."""

    voidage: float
    settling_velocity: float
    radius: float
    rho_p: float
    rho_f: float
    mu: float
    weight: float = 1.0
    settling_velocity_err: Optional[float] = None  # m/s, the measurement's standard uncertainty


@dataclass(frozen=True)
class SettlingBox:
    """Size, timing and replicas of each row's periodic box.

    ``spheres`` per box (every row: the rows then have one shape and run as one batched program),
    so the cube's side follows from the row's voidage, L = (spheres V / (1 - eps))^(1/3): with 64
    spheres, 4.4 diameters at eps = 0.6 and 6.9 at eps = 0.9; ``cells`` per side (2: cells of 2.2-3.5
    diameters). ``relaxation_times`` sets the simulated time in units of u_ref / g' (u_ref the
    single-sphere terminal velocity with the default constants, g' = g (1 - rho_f / rho_p)), in at
    least ``steps`` fluid steps of ``substeps`` DEM substeps (more where the row's momentum
    exchange needs a shorter fluid step: :func:`fluid_step_limit`), saved every ``save_every``
    steps; the measurement is the time series of the second half. ``replicas`` boxes per row, from
    packings of seeds ``seed`` to ``seed + replicas - 1``, give the measurement its error bar
    (:func:`row_statistics`). The defaults come from the convergence study in docs/calibration.md.
    The contact stiffness is the largest the contact-time limit allows at that DEM step (contacts
    are rare at these voidages; their overlap stays ~0.1 r). float64 by default: in float32 the
    pressure CG on these 8-cell periodic grids can break down (a NaN after it has converged to
    round-off), seen with 24 spheres at eps = 0.9.
    """

    spheres: int = 64
    cells: int = 2
    relaxation_times: float = 8.0
    steps: int = 20
    substeps: int = 12  # run C (Re 0.08) needs 11 under the explicit drag bound at eps = 0.3
    save_every: int = 1
    replicas: int = 2
    tiled: bool = True
    seed: int = 0
    precision: str = "float64"
    cg_tol: float = 1e-12  # tight: finite-difference checks of the gradient need a converged pressure

    def __post_init__(self):
        for name, low in (("spheres", 2), ("cells", 2), ("steps", 2), ("substeps", 1), ("save_every", 1),
                          ("replicas", 1)):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= low):
                raise ConfigError(f"box.{name}", value, f"must be an integer >= {low}")
        if self.tiled and self.spheres % self.cells**3:
            raise ConfigError("box.spheres", self.spheres, f"must be a multiple of cells^3 = {self.cells**3} (one "
                              "packing repeated in every cell)")
        if not (self.relaxation_times > 0 and math.isfinite(self.relaxation_times)):
            raise ConfigError("box.relaxation_times", self.relaxation_times, "must be a positive number")

    @property
    def min_voidage(self) -> float:
        # The spheres start as a random packing (packing.relaxed_random), possible up to 0.6 solid.
        return 1.0 - RELAXED_MAX_SOLID_FRACTION


# ---------------------------------------------------------------------------
# data files


def data_lines(path, error=DataError):
    """``[(line number, text), ...]`` of a CSV file's lines that are neither blank nor ``#`` comments;
    an ``error(path, None, None, message)`` if it cannot be read or is not text. A byte-order mark
    (a spreadsheet's "CSV UTF-8") is not part of the first column's name."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            lines = [(k + 1, line) for k, line in enumerate(f) if line.strip() and not line.lstrip().startswith("#")]
    except OSError as exc:
        raise error(path, None, None, f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise error(path, None, None, "not a text file (a CSV file in UTF-8 was expected)") from None
    if any("\0" in line for _, line in lines):
        raise error(path, None, None, "not a text file (it holds NUL bytes; a CSV file was expected)")
    return lines


def read_csv(path, defaults: Optional[Dict[str, float]] = None, min_voidage: Optional[float] = None
             ) -> Tuple[DataRow, ...]:
    """Rows of a data file. Lines starting with ``#`` are comments; the header names the columns.

    Required: ``voidage``, ``settling_velocity`` (m/s). ``radius``, ``rho_p``, ``rho_f``, ``mu``
    (SI) come from columns or, for all rows, from ``defaults``; ``weight`` is optional (1), and
    so is ``settling_velocity_err`` (m/s, the standard uncertainty of the measured speed, > 0).
    """
    defaults = dict(defaults or {})
    min_voidage = SettlingBox().min_voidage if min_voidage is None else min_voidage
    lines = data_lines(path)
    if not lines:
        raise DataError(path, None, None, "no header row (and no data)")
    header_line, header = lines[0]
    columns = [c.strip() for c in next(csv.reader([header]))]
    if repeated(columns):
        raise DataError(path, header_line, repeated(columns)[0], "named twice in the header")
    for name in ("voidage", "settling_velocity"):
        if name not in columns:
            raise DataError(path, header_line, name, "required column missing; the header has " + ", ".join(columns))
    for name in PROPERTIES:
        if name not in columns and name not in defaults:
            raise DataError(path, header_line, name, f"missing: give a column {name!r} or --{name.replace('_', '-')} "
                            "on the command line")
    known = {"voidage", "settling_velocity", "weight", "settling_velocity_err", *PROPERTIES}
    unknown = [c for c in columns if c not in known]
    if unknown:
        raise DataError(path, header_line, unknown[0], "unknown column; known: " + ", ".join(sorted(known)))
    rows = []
    for number, line in lines[1:]:
        cells = [c.strip() for c in next(csv.reader([line]))]
        if len(cells) != len(columns):
            raise DataError(path, number, None, f"{len(cells)} fields, the header has {len(columns)}")
        values = dict(defaults)
        for name, text in zip(columns, cells):
            try:
                values[name] = float(text)
            except ValueError:
                raise DataError(path, number, name, f"{text!r} is not a number") from None
        values.setdefault("weight", 1.0)
        _check_row(path, number, values, min_voidage)
        rows.append(DataRow(**{k: values[k] for k in ("voidage", "settling_velocity", *PROPERTIES, "weight")},
                            settling_velocity_err=values.get("settling_velocity_err")))
    if not rows:
        raise DataError(path, None, None, "no data rows after the header")
    total = sum(r.weight for r in rows)
    if not (total > 0.0 and math.isfinite(total)):
        raise DataError(path, None, "weight", f"the weights add up to {total:g}: they must have a positive, finite sum")
    return tuple(rows)


def _check_row(path, line, v, min_voidage):
    def bad(column, allowed):
        raise DataError(path, line, column, f"{v[column]:g} {allowed}")

    if not (min_voidage <= v["voidage"] < 1.0):
        bad("voidage", f"must be in [{min_voidage:.3g}, 1) (below, the calibration box cannot hold the spheres)")
    for name in ("settling_velocity", "radius", "rho_p", "rho_f", "mu"):
        if not (v[name] > 0.0 and math.isfinite(v[name])):
            bad(name, "must be positive")
    if not v["rho_p"] > v["rho_f"]:
        bad("rho_p", f"must exceed rho_f = {v['rho_f']:g} (the spheres must settle)")
    if not (v["weight"] >= 0.0 and math.isfinite(v["weight"])):
        bad("weight", "must be >= 0")
    if "settling_velocity_err" in v and not (v["settling_velocity_err"] > 0.0
                                             and math.isfinite(v["settling_velocity_err"])):
        bad("settling_velocity_err", "must be a positive uncertainty in m/s (leave the column out where none is known)")


def write_csv(path, rows: Sequence[DataRow], comments: Iterable[str] = ()) -> None:
    """Write rows in the format ``read_csv`` reads (all columns), atomically (no file left half-written
    or a temporary one behind)."""
    buffer = io.StringIO()
    for c in comments:
        buffer.write(f"# {c}\n")
    w = csv.writer(buffer, lineterminator="\n")
    columns = ("voidage", "settling_velocity", *PROPERTIES, "weight")
    if any(r.settling_velocity_err is not None for r in rows):
        if not all(r.settling_velocity_err is not None for r in rows):
            raise ValueError("settling_velocity_err: given for some rows only; give it for all or none")
        columns += ("settling_velocity_err",)
    w.writerow(columns)
    for r in rows:
        w.writerow([repr(float(getattr(r, k))) for k in columns])
    write_text(path, buffer.getvalue())


# ---------------------------------------------------------------------------
# one row's simulation


def _reference_velocity(row: DataRow) -> float:
    """Single-sphere terminal velocity with the default constants (m/s): sets the time scale only."""
    probe = Config(name="probe", fluid=FluidConfig(rho=row.rho_f, mu=row.mu),
                   particles=ParticlesConfig(count=1, radius=row.radius, rho=row.rho_p))
    return terminal_velocity(probe)


def fluid_step_limit(row: DataRow, drag: DragConfig = DragConfig()) -> float:
    """The longest fluid step (s) at which the row's momentum exchange stays stable.

    The drag reaction reaches the fluid once per fluid step, averaged over it: a disturbance delta
    of the slip then comes back as delta (1 - phi (1 - exp(-dt / tau))), with phi = rho_p (1 - eps) /
    (rho_f eps) the particles' mass over the fluid's and tau = m / (dF/dslip) the particles'
    relaxation time at the uniform-suspension balance. Heavy suspensions (phi > 2) grow the
    disturbance once dt is long enough; the limit keeps the factor in [-0, 1): dt <= tau ln(phi / (phi - 1)).
    """
    law = make_law(drag.law, {k: getattr(drag, k) for k in law_constants(drag.law, allow_none=True)})
    eps = row.voidage
    slip = settling_velocity(law, row.radius, row.rho_p, row.rho_f, row.mu, GRAVITY, eps) / eps
    h = 1e-4
    slope = (drag_along_slip(law, slip * (1 + h), eps, row.radius, row.rho_f, row.mu)
             - drag_along_slip(law, slip * (1 - h), eps, row.radius, row.rho_f, row.mu)) / (2 * h * slip)
    tau = row.rho_p * sphere_volume(row.radius) / slope
    phi = row.rho_p * (1.0 - eps) / (row.rho_f * eps)
    return math.inf if phi <= 1.0 else FLUID_STEP_MARGIN * tau * math.log(phi / (phi - 1.0))


def row_time(row: DataRow, box: SettlingBox = SettlingBox()) -> float:
    """The simulated time of a row's box (s): ``box.relaxation_times`` u_ref / g'."""
    return box.relaxation_times * _reference_velocity(row) / (GRAVITY * (1.0 - row.rho_f / row.rho_p))


def row_steps(row: DataRow, box: SettlingBox = SettlingBox(), drag: DragConfig = DragConfig()) -> int:
    """Fluid steps the row needs: ``box.steps``, or more where :func:`fluid_step_limit` (of the law
    and constants of ``drag``) asks for them (a multiple of ``box.save_every``)."""
    need = max(box.steps, math.ceil(row_time(row, box) / fluid_step_limit(row, drag)))
    return -(-need // box.save_every) * box.save_every


def row_config(row: DataRow, drag: DragConfig = DragConfig(), box: SettlingBox = SettlingBox(),
               steps: Optional[int] = None, seed: Optional[int] = None) -> Config:
    """The validated periodic settling box of one data row (independent of the constants fitted):
    ``steps`` fluid steps (default :func:`row_steps`), the packing of ``seed`` (default ``box.seed``)."""
    steps = row_steps(row, box) if steps is None else steps
    seed = box.seed if seed is None else seed
    side = (box.spheres * sphere_volume(row.radius) / (1.0 - row.voidage)) ** (1.0 / 3.0)  # exact voidage
    diameter = 2.0 * row.radius
    if box.tiled:
        # One random packing per cell, the same in every cell: the voidage field starts uniform.
        tile = side / box.cells
        one = periodic_cube(box.spheres // box.cells**3, tile / diameter, seed) * diameter
        shifts = np.stack(np.meshgrid(*[np.arange(box.cells)] * 3, indexing="ij"), -1).reshape(-1, 1, 3) * tile
        centres = (one[None] + shifts).reshape(-1, 3)
    else:
        centres = periodic_cube(box.spheres, side / diameter, seed) * diameter
    rho_mix = row.voidage * row.rho_f + (1.0 - row.voidage) * row.rho_p
    dt = row_time(row, box) / steps
    periodic = {f: "periodic" for f in ("x_lo", "x_hi", "y_lo", "y_hi", "z_lo", "z_hi")}
    cfg = Config(
        name="calibration-row",
        domain=DomainConfig(size=(side,) * 3, cells=(box.cells,) * 3, pressure_difference=rho_mix * GRAVITY * side,
                            **periodic),
        fluid=FluidConfig(rho=row.rho_f, mu=row.mu, cg_tol=box.cg_tol, cg_maxiter=200),
        particles=ParticlesConfig(radius=row.radius, rho=row.rho_p, seed=seed,
                                  positions=tuple(tuple(float(v) for v in c) for c in centres)),
        contact=ContactConfig(model="linear", stiffness=1.0, restitution=0.5, friction=0.3),
        drag=drag,
        coupling=CouplingConfig(substeps=box.substeps),
        time=TimeConfig(dt=dt, t_end=dt * steps),
        output=OutputConfig(interval=dt * box.save_every),
        gravity=(0.0, 0.0, -GRAVITY), precision=box.precision,
    )
    # Stiffest contacts the contact-time limit allows: t_c scales as k^-1/2.
    limit = cfg.contact.dt_factor * dt / box.substeps
    k = (contact_time(cfg) / limit) ** 2 * 0.99
    return validate(dataclasses.replace(cfg, contact=dataclasses.replace(cfg.contact, stiffness=k)))


@dataclass(frozen=True)
class Units:
    """A row's units: length ``L`` (m, the box side), time ``tau`` (s, the fluid step) and mass ``M``
    (kg, rho_f L^3). In them every row's box is the unit cube stepped with dt = 1: one static part
    for all rows, the rows' physics in the traced constants (and the radius, in the state)."""

    L: float
    tau: float
    M: float

    @property
    def velocity(self) -> float:
        return self.L / self.tau


def dimensionless(cfg: Config):
    """``cfg`` (a row's validated box) in its own units: ``(config, Units)``.

    The box is the unit cube, dt = 1, rho_f = 1; the radius, the densities' ratio, mu, gravity, the
    imposed pressure difference and the contact stiffness become dimensionless numbers. The
    dynamics are the same (every term of the equations scales consistently), so speeds measured
    in it times ``Units.velocity`` are the row's in m/s (tests/test_calibration.py checks a row
    both ways).
    """
    unscaled = [key for key, value in (("contact.model", cfg.contact.model != "linear"),
                                       ("domain.inlet_velocity", cfg.domain.inlet_velocity),
                                       ("domain.outlet_pressure", cfg.domain.outlet_pressure),
                                       ("particles.region", cfg.particles.region),
                                       ("particles.velocities", cfg.particles.velocities),
                                       ("particles.radii", cfg.particles.radii),
                                       ("particles.radius_range", cfg.particles.radius_range),
                                       ("contact.skin", cfg.contact.skin)) if value]
    if unscaled or len(set(cfg.domain.size)) != 1:
        key = unscaled[0] if unscaled else "domain.size"
        raise ConfigError(key, get(cfg, key), "not scaled by calibration.dimensionless, which takes the "
                          "calibration's periodic cube of equal spheres with linear contacts")
    L, tau = cfg.domain.size[0], cfg.time.dt
    M = cfg.fluid.rho * L**3
    pressure = M / (L * tau**2)
    scaled = dataclasses.replace(
        cfg,
        domain=dataclasses.replace(cfg.domain, size=(1.0, 1.0, 1.0),
                                   pressure_difference=cfg.domain.pressure_difference / pressure),
        fluid=dataclasses.replace(cfg.fluid, rho=1.0, mu=cfg.fluid.mu * L * tau / M),
        particles=dataclasses.replace(cfg.particles, radius=cfg.particles.radius / L,
                                      rho=cfg.particles.rho / cfg.fluid.rho,
                                      positions=None if cfg.particles.positions is None else
                                      tuple(tuple(v / L for v in x) for x in cfg.particles.positions)),
        contact=dataclasses.replace(cfg.contact, stiffness=cfg.contact.stiffness * tau**2 / M),
        time=dataclasses.replace(cfg.time, dt=1.0, t_end=cfg.time.t_end / tau),
        output=dataclasses.replace(cfg.output, interval=cfg.output.interval / tau),
        gravity=tuple(g * tau**2 / L for g in cfg.gravity))
    return validate(scaled), Units(L=L, tau=tau, M=M)


def speed_series(lay, radius, frames, box_volume=1.0):
    """Settling speed (positive down, in the units of ``frames``) of every frame relative to the
    zero-volume-flux frame, traced; ``lay``: the box's grid, ``radius``: (N,) of the state,
    ``box_volume``: the box's volume (1 for a row in its own units).

    Per frame u = -(v_p - j): v_p the volume-weighted mean particle velocity, j the total
    volume flux per area (fluid: mean of eps u over the z faces; particles: sum V v / V_box).
    """
    volume = sphere_volume(radius)
    v_p = jnp.sum(volume * frames.velocity[:, :, 2], axis=1) / jnp.sum(volume)
    fluid_flux = jax.vmap(lambda eps, uz: jnp.mean(face_voidage(lay, eps)[2] * uz))(frames.eps, frames.u[2])
    j = fluid_flux + jnp.sum(volume) * v_p / box_volume
    return -(v_p - j)


def settling_speed(lay, radius, frames, start: int, box_volume=1.0):
    """The mean of :func:`speed_series` over frames ``start`` onwards (traced)."""
    return speed_series(lay, radius, frames, box_volume)[start:].mean()


# ---------------------------------------------------------------------------
# the measurement's error bar (host side)


def series_error(x) -> float:
    """Standard error of the mean of a time series ``x`` (1-D), its autocorrelation accounted for:
    s^2 tau / n with tau = 1 + 2 sum_k rho_k, the sum of the autocorrelations rho_k over Geyer's
    initial positive sequence (pairs rho_2m-1 + rho_2m summed while positive)."""
    x = np.asarray(x, float)
    n = x.size
    d = x - x.mean()
    c0 = float(d @ d) / n
    if n < 2 or c0 == 0.0:
        return 0.0
    rho = np.array([float(d[:-k] @ d[k:]) / n / c0 for k in range(1, n)])
    tau = 1.0
    for m in range(0, len(rho) - 1, 2):
        pair = rho[m] + rho[m + 1]
        if pair <= 0.0:
            break
        tau += 2.0 * pair
    return math.sqrt(c0 * min(tau, n) / n)


def row_statistics(series) -> Tuple[np.ndarray, np.ndarray]:
    """``series``: (rows, replicas, frames) of measured speeds; returns each row's mean speed and
    its standard error, the larger of two estimates: from the replicas' time series (each
    :func:`series_error`, combined as independent) and from the scatter of the replicas' means
    (std / sqrt(replicas), which also holds the packings' differences)."""
    series = np.asarray(series, float)
    rows, replicas, _ = series.shape
    means = series.mean(axis=2)
    within = np.sqrt(np.sum([[series_error(x) ** 2 for x in row] for row in series], axis=1)) / replicas
    between = means.std(axis=1, ddof=1) / math.sqrt(replicas) if replicas > 1 else np.zeros(rows)
    return means.mean(axis=1), np.maximum(within, between)


# ---------------------------------------------------------------------------
# the rows' batched simulation


def law_constants(law: str = DEFAULT_LAW, allow_none: bool = False) -> Tuple[str, ...]:
    """The constants of drag law ``law`` (``drag.*`` keys without the prefix); a ConfigError naming
    ``--law`` for an unknown law, or for one without constants unless ``allow_none``."""
    if law not in drag.LAWS:
        raise ConfigError("--law", law, "must be one of " + ", ".join(drag.LAWS))
    names = drag.constants(law)
    if not names and not allow_none:
        raise ConfigError("--law", law, "has no constants to fit; laws with constants: "
                          + ", ".join(k for k in drag.LAWS if drag.constants(k)))
    return names


def check_constants(law: str, fit: Sequence[str] = (), init: Optional[Dict[str, float]] = None) -> Tuple[str, ...]:
    """The constants of ``law`` after checking that ``fit`` and ``init`` name only them, each once
    (a ConfigError naming ``--fit`` or ``--init NAME`` and the allowed constants), and that every
    ``init`` value is within its ``drag.*`` range."""
    names = law_constants(law)
    allowed = f"must be among {', '.join(names)} (the constants of drag law {law})"
    for name in fit:
        if name not in names:
            raise ConfigError("--fit", name, allowed)
    twice = repeated(fit)
    if twice:
        raise ConfigError("--fit", ",".join(fit), f"names {', '.join(twice)} twice; name each constant once")
    for k, v in (init or {}).items():
        if k not in names:
            raise ConfigError(f"--init {k}", v, allowed)
        check_physical(f"drag.{k}", v)
    return names


def make_law(law: str, values: Dict[str, float], dtype=None):
    """The drag law ``law`` at constants ``values`` (arrays of ``dtype`` if given; Di Felice with
    superficial slip, the rows' convention)."""
    return drag.LAWS[law](**{k: values[k] if dtype is None else jnp.asarray(values[k], dtype)
                             for k in drag.constants(law)})


def _to_law(values: Dict[str, float], dtype, law: str = DEFAULT_LAW):
    """The drag law ``law`` (default Di Felice, superficial slip) at constants ``values``."""
    return make_law(law, values, dtype)


@dataclass
class Problem:
    """Rows, their configurations, and the batched simulation of all of them.

    ``configs``: each row's box in SI (validated, the packing of ``box.seed``); ``scaled``: the
    same in the row's own units (:func:`dimensionless`), which share one static part, so
    ``state`` and ``params`` hold every member, row i's replica k at ``i * replicas + k``, along a
    leading axis and one compiled rollout runs them all; ``units``: each row's.
    """

    rows: Tuple[DataRow, ...]
    fit: Tuple[str, ...]
    fixed: Dict[str, float]
    box: SettlingBox
    configs: List[Config]
    scaled: List[Config]
    units: List[Units]
    step: object
    state: object
    params: object
    law: str = DEFAULT_LAW  # the drag law whose constants ``fit`` and ``fixed`` name

    @property
    def dtype(self):
        return dtype_of(self.configs[0])

    @property
    def replicas(self) -> int:
        return self.box.replicas

    @property
    def members(self) -> int:
        return len(self.rows) * self.replicas

    @property
    def spheres(self) -> List[int]:
        return [int(self.state.particles.position.shape[1])] * len(self.rows)

    @property
    def window(self) -> int:
        """Index of the first saved frame of the measurement (the second half of the run)."""
        cfg = self.scaled[0]
        return cfg.n_steps // cfg.save_every // 2


def problem(rows: Sequence[DataRow], fit: Sequence[str] = ("a", "b"), init: Optional[Dict[str, float]] = None,
            box: SettlingBox = SettlingBox(), law: str = DEFAULT_LAW) -> Problem:
    """Set up the rows' simulations with drag law ``law``; ``init`` gives starting (fitted) or held
    (others) constants of that law, the rest keep their defaults (``DragConfig``'s)."""
    names = check_constants(law, fit, init)
    values = {k: getattr(DragConfig(), k) for k in names}
    values.update({k: float(v) for k, v in (init or {}).items()})
    # One step count (the rows share one static part), from the law at its defaults: the box never
    # depends on the constants being fitted.
    steps = max(row_steps(r, box, DragConfig(law=law)) for r in rows)
    drag = DragConfig(law=law, **values)
    configs = [row_config(r, drag, box, steps) for r in rows]
    scaled, units = zip(*(dimensionless(c) for c in configs))
    # One static part: the neighbour list of the largest spheres (in box units) and the skin of the smallest.
    statics = [static_of(c) for c in scaled]
    widest = max(statics, key=lambda s: s.box.cutoff)
    static = dataclasses.replace(widest, box=dataclasses.replace(widest.box, skin=min(s.box.skin for s in statics)))
    members = []
    for r, cfg in zip(rows, scaled):
        for k in range(box.replicas):
            member = cfg if k == 0 else dimensionless(row_config(r, drag, box, steps, seed=box.seed + k))[0]
            members.append(init_state(member, capacity=24, static=static))
    state, params = stack_states(members)
    return Problem(tuple(rows), tuple(fit), values, box, configs, list(scaled), list(units), Step(static), state,
                   params, law)


def series(prob: Problem, law, starts: int = 1, callback=None):
    """Every member's speed series over the measurement window, (starts * members, frames) in m/s,
    and the final (batched) state, with the drag ``law`` (its leaves scalars, or one value per
    member: (starts * members,)). ``starts`` copies of the rows run side by side (a multi-start
    fit). Traced under jit/grad; ``callback(state)`` after every saved chunk when ``law`` is concrete."""
    n = starts * prob.members
    batched_law = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,)), law)
    state = tile_members(prob.state, starts)
    params = dataclasses.replace(tile_members(prob.params, starts), drag=batched_law)
    cfg = prob.scaled[0]
    final, frames = rollout(prob.step, state, params, n_steps=cfg.n_steps, save_every=cfg.save_every,
                            callback=callback)
    speeds = jax.vmap(lambda r, f: speed_series(prob.step.static.layout, r, f))(state.particles.radius, frames)
    velocity = jnp.repeat(jnp.asarray([u.velocity for u in prob.units], speeds.dtype), prob.replicas)
    return speeds[:, prob.window:] * jnp.tile(velocity, starts)[:, None], final


def simulate(prob: Problem, law, callback=None):
    """Each row's simulated settling speed (m/s: the mean over its replicas and the window) with
    the drag ``law`` (traced under jit/grad), and the final (batched) state."""
    s, final = series(prob, law, callback=callback)
    return s.mean(axis=1).reshape(len(prob.rows), prob.replicas).mean(axis=1), final


def _member_law(prob: Problem, x):
    """The law with one set of constants per member: ``x`` (members, fitted) the fitted constants."""
    n = x.shape[0]
    values = {k: jnp.full((n,), v, prob.dtype) for k, v in prob.fixed.items()}
    for j, name in enumerate(prob.fit):
        values[name] = x[:, j]
    return make_law(prob.law, values)


def jacobian_function(prob: Problem, starts: int = 1) -> Callable:
    """Jitted ``f(x) -> (series, jacobian, diagnostics)`` for ``x`` (starts, fitted): the fitted
    constants of each start (in their own units). ``series``: (starts, rows, replicas, frames) in
    m/s; ``jacobian``: (starts, rows, fitted), d(row's mean speed) / d(constant).

    One reverse pass gives the whole Jacobian: member m's speed depends on its own copy of the
    constants only, so the pullback of a cotangent of ones, taken with respect to per-member
    constants, is row by row each member's gradient. Built once per problem and ``starts``: a
    second call (another fit of the same problem) reuses the traced program.
    """
    built = prob.__dict__.setdefault("_jacobians", {})
    if starts in built:
        return built[starts]
    n_rows, replicas = len(prob.rows), prob.replicas

    def member_means(x_members):
        s, final = series(prob, _member_law(prob, x_members), starts)
        return s.mean(axis=1), (s, final.diagnostics)

    def f(x):
        x_members = jnp.repeat(x, n_rows * replicas, axis=0)
        means, pullback, (s, diagnostics) = jax.vjp(member_means, x_members, has_aux=True)
        (jac,) = pullback(jnp.ones_like(means))
        jac = jac.reshape(starts, n_rows, replicas, -1).mean(axis=2)
        return s.reshape(starts, n_rows, replicas, -1), jac, diagnostics

    built[starts] = jax.jit(f)
    return built[starts]


def value_function(prob: Problem, starts: int = 1) -> Callable:
    """Jitted ``f(x) -> (series, diagnostics)`` for ``x`` (starts, fitted): the forward half of
    :func:`jacobian_function`, no derivatives (for derivative-free optimizers driving the same
    batched boxes). Built once per problem and ``starts``."""
    built = prob.__dict__.setdefault("_values", {})
    if starts in built:
        return built[starts]
    n_rows, replicas = len(prob.rows), prob.replicas

    def f(x):
        s, final = series(prob, _member_law(prob, jnp.repeat(x, n_rows * replicas, axis=0)), starts)
        return s.reshape(starts, n_rows, replicas, -1), final.diagnostics

    built[starts] = jax.jit(f)
    return built[starts]


def loss_function(prob: Problem, sigma=None) -> Callable:
    """``loss(x) -> (loss, (speeds, diagnostics))`` with x the fitted constants (their own units):
    sum_i w_i ((u_sim,i - u_i) / sigma_i)^2 / sum_i w_i, ``sigma`` (m/s) per row (default: the
    measured speeds, a relative error)."""
    measured = jnp.asarray([r.settling_velocity for r in prob.rows], prob.dtype)
    sigma = measured if sigma is None else jnp.asarray(sigma, prob.dtype)
    weight = jnp.asarray([r.weight for r in prob.rows], prob.dtype)

    def loss(x):
        values = dict(prob.fixed)
        for k, name in enumerate(prob.fit):
            values[name] = x[k]
        speeds, final = simulate(prob, _to_law(values, prob.dtype, prob.law))
        err = (speeds - measured) / sigma
        return jnp.sum(weight * err**2) / jnp.sum(weight), (speeds, final.diagnostics)

    return loss


def initial_constants(prob: Problem):
    """The fitted constants' starting values (their own units), as an array of the problem's dtype."""
    return jnp.asarray([prob.fixed[k] for k in prob.fit], prob.dtype)


def check_runs(prob: Problem, diagnostics, final=None) -> None:
    """Raise SimulationError if any member's rollout failed a runtime check; the message names the
    data row and gives times in s (``final``, the batched final state, lets it say where a NaN
    arose). ``diagnostics``: the members' (one start's)."""
    cfg = prob.scaled[0]
    n = prob.members
    state = final if final is not None else prob.state
    state = dataclasses.replace(state, diagnostics=diagnostics, time=jnp.full((n,), float(cfg.time.t_end)),
                                steps=jnp.full((n,), cfg.n_steps))
    try:
        check(state)
    except SimulationError as err:
        raise row_error(prob, err) from None


def row_error(prob: Problem, err: Exception) -> Exception:
    """A batched run's SimulationError ("member k: ... t = T ...", box units) in the data row's terms:
    the row's number, voidage and replica, times in s."""
    text = str(err)
    match = re.match(r"member (\d+): (.*)", text, flags=re.S)
    if not match:
        return SimulationError(text)
    row, replica = divmod(int(match.group(1)) % prob.members, prob.replicas)
    tau = prob.units[row].tau
    body = re.sub(r"(t = |now )([-+0-9.eE]+)( s)", lambda g: f"{g.group(1)}{float(g.group(2)) * tau:.4g}{g.group(3)}",
                  match.group(2))
    which = f", replica {replica + 1} of {prob.replicas}" if prob.replicas > 1 else ""
    return SimulationError(f"data row {row + 1} (voidage {prob.rows[row].voidage:g}{which}): {body}")


# ---------------------------------------------------------------------------
# fitting


def bounds(keys: Sequence[str]):
    """``(lower, upper, lower_open, upper_open)`` arrays of the configuration's ranges of the dotted
    ``keys`` (``config.PHYSICAL``, the table ``validate`` checks)."""
    ranges = [physical_range(k) for k in keys]
    return (np.array([r.lo for r in ranges], float), np.array([r.hi for r in ranges], float),
            np.array([r.lo_open for r in ranges]), np.array([r.hi_open for r in ranges]))


def settling_model(prob: Problem, starts: int) -> Callable:
    """The rows' boxes as a :func:`cfddem_jax.fitting.fit` model: ``model(x)`` for ``x`` (starts,
    fitted) gives each row's mean speed (m/s), its standard error (:func:`row_statistics`), the
    Jacobian and, per start, the SimulationError of a run that failed its checks."""
    f = jacobian_function(prob, starts)

    def model(x):
        s, jac, diag = f(np.asarray(x, prob.dtype))
        s, jac = np.asarray(s, float), np.asarray(jac, float)
        failures = []
        for k in range(x.shape[0]):
            one = slice_members(diag, k * prob.members, (k + 1) * prob.members)
            try:
                check_runs(prob, one)
                failures.append(None)
            except SimulationError as err:
                failures.append(err)
        stats = [row_statistics(s[k]) for k in range(x.shape[0])]
        return Evaluation(np.array([m for m, _ in stats]), np.array([e for _, e in stats]), jac, failures)

    return model


def observations(rows: Sequence[DataRow]):
    """The rows' measured speeds (m/s), their uncertainties and weights, for :func:`cfddem_jax.fitting.fit`."""
    return Observations.of([r.settling_velocity for r in rows], [r.settling_velocity_err or 0.0 for r in rows],
                           [r.weight for r in rows])


def fit(prob: Problem, starts: int = 3, method: str = "lm", **options):
    """Fit the constants ``prob.fit`` to the rows through their boxes, within the configuration's
    ranges (``drag.*`` of ``config.PHYSICAL``), the box's relative error ``BOX_ERROR`` in every
    row's uncertainty: :func:`cfddem_jax.fitting.fit` (options there)."""
    if not prob.fit:
        raise ValueError("nothing to fit: the problem's fit names no constant")
    starts = starts if method == "lm" else 1
    lower, upper, lower_open, upper_open = bounds([f"drag.{k}" for k in prob.fit])
    return fitting.fit(settling_model(prob, starts), observations(prob.rows), prob.fit,
                       np.asarray(initial_constants(prob), float), lower, upper, lower_open, upper_open,
                       model_error=BOX_ERROR, fixed=prob.fixed, starts=starts, method=method, **options)


def balance_model(rows: Sequence[DataRow], fit: Sequence[str], fixed: Optional[Dict[str, float]] = None,
                  law: str = DEFAULT_LAW) -> Callable:
    """The rows' uniform-suspension force balance as a :func:`cfddem_jax.fitting.fit` model of the
    constants ``fit`` of drag law ``law`` (others at ``fixed``, else their defaults): no box, exact
    (zero standard error). Each row's speed u solves F(u / eps; x) = eps V g (rho_p - rho_f), as
    :func:`cfddem_jax.exchange.settling_velocity` does, here by bisection in log u for all rows and
    starts at once (float64, jitted); the Jacobian by implicit differentiation,
    du/dx = -eps (dF/dx) / (dF/dslip). A fast stand-in for the boxes, which reproduce it within
    0.1 % (docs/calibration.md): for checking the optimizer, and for a first look at the constants
    data ask for."""
    dtype = dtype_of(Config(precision="float64"))
    names = law_constants(law)
    base = {k: float(getattr(DragConfig(), k)) for k in names}
    base.update({k: float(v) for k, v in (fixed or {}).items()})
    fit = tuple(fit)
    eps, radius, rho_f, mu = (jnp.asarray([getattr(r, k) for r in rows], dtype)
                              for k in ("voidage", "radius", "rho_f", "mu"))
    weight = eps * sphere_volume(radius) * GRAVITY * jnp.asarray([r.rho_p - r.rho_f for r in rows], dtype)

    def force(x, slip):
        """Drag along the slip (N) of every row at per-row slips (m/s), constants ``x`` (fitted,)."""
        values = {**{k: jnp.asarray(v, dtype) for k, v in base.items()}, **dict(zip(fit, x))}
        lw = make_law(law, values)
        v = jnp.zeros((len(rows), 3), dtype).at[:, 2].set(slip)
        return lw(v, eps, radius, rho_f, mu)[:, 2]

    def speeds(x):
        # F grows with the slip: bisect log u between 1e-12 and 1e3 m/s, 200 halvings (to round-off).
        def halve(_, bracket):
            lo, hi = bracket
            mid = 0.5 * (lo + hi)
            low = force(x, jnp.exp(mid) / eps) < weight
            return jnp.where(low, mid, lo), jnp.where(low, hi, mid)

        lo, hi = jax.lax.fori_loop(0, 200, halve, (jnp.full(len(rows), math.log(1e-12), dtype),
                                                   jnp.full(len(rows), math.log(1e3), dtype)))
        return jnp.exp(0.5 * (lo + hi))

    def one(x):
        u = speeds(x)
        slip = u / eps
        d_slip = jax.jvp(lambda s: force(x, s), (slip,), (jnp.ones_like(slip),))[1]
        d_x = jax.jacfwd(lambda y: force(y, slip))(x)
        return u, -eps[:, None] * d_x / d_slip[:, None]

    batched = jax.jit(jax.vmap(one))

    def model(x):
        u, jac = (np.asarray(v, float) for v in batched(jnp.asarray(x, dtype)))
        # A speed at either end of the bracket found no balance inside it.
        inside = np.isfinite(u) & (u > 1.01e-12) & (u < 0.99e3)
        failures = [None if np.all(inside[k]) else
                    FloatingPointError("no settling speed between 1e-12 and 1000 m/s balances the weight at "
                                       + ", ".join(f"{n}={v:.6g}" for n, v in zip(fit, x[k])))
                    for k in range(u.shape[0])]
        return Evaluation(u, np.zeros_like(u), jac, failures)

    return model


def balance_rows(rows: Sequence[DataRow], values: Dict[str, float], law: str = DEFAULT_LAW
                 ) -> Tuple[DataRow, ...]:
    """The rows with ``settling_velocity`` replaced by the uniform-suspension force balance of drag
    law ``law`` (default Di Felice) at constants ``values`` (:func:`cfddem_jax.exchange.settling_velocity`):
    data no box produced, for recovery checks free of the box's own numerical error."""
    law = make_law(law, values)
    return tuple(dataclasses.replace(r, settling_velocity=settling_velocity(law, r.radius, r.rho_p, r.rho_f, r.mu,
                                                                            GRAVITY, r.voidage),
                                     settling_velocity_err=None) for r in rows)


def synthesize(rows: Sequence[DataRow], values: Dict[str, float], box: SettlingBox = SettlingBox(),
               callback: Optional[Callable] = None, law: str = DEFAULT_LAW) -> Tuple[DataRow, ...]:
    """The rows with ``settling_velocity`` replaced by the simulator's with drag law ``law`` at
    constants ``values``, and ``settling_velocity_err`` by its standard error (:func:`row_statistics`);
    ``callback(state)`` after each saved chunk."""
    prob = problem(rows, fit=(), init=values, box=box, law=law)
    try:
        s, final = series(prob, _to_law(prob.fixed, prob.dtype, prob.law), callback=callback)
    except SimulationError as err:
        raise row_error(prob, err) from None
    check_runs(prob, final.diagnostics, final)
    means, se = row_statistics(np.asarray(s).reshape(len(rows), prob.replicas, -1))
    return tuple(dataclasses.replace(r, settling_velocity=float(u), settling_velocity_err=float(e) or None)
                 for r, u, e in zip(rows, means, se))
