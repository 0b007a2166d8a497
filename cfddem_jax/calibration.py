"""Fit the drag constants to settling data by gradient descent through coupled rollouts.

Each data row (voidage eps, measured settling velocity u, particle and fluid properties) becomes
a small periodic box of settling spheres (:func:`row_config`); the loss runs all of them with
the coupled solver and compares the simulated mean settling velocity with the measured one,

    L = sum_i w_i ((u_sim,i - u_i) / u_i)^2 / sum_i w_i,

and ``jax.value_and_grad`` of it, jitted as one function, goes through every rollout
(``jax.checkpoint`` per output chunk bounds the memory). The constants are optimised as their
logarithms, so all five stay positive (a, b, d, e > 0 as the laws need; c > 0 puts the centre
of chi's dip above Re = 1): the bounds are (0, inf) for each.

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
import math
from dataclasses import dataclass
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from .config import (Config, ContactConfig, CouplingConfig, DomainConfig, DragConfig, FluidConfig, OutputConfig,
                     ParticlesConfig, TimeConfig, validate)

CONSTANTS = ("a", "b", "c", "d", "e")
PROPERTIES = ("radius", "rho_p", "rho_f", "mu")  # m, kg/m^3, kg/m^3, Pa s
GRAVITY = 9.81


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


@dataclass(frozen=True)
class SettlingBox:
    """Size and timing of each row's periodic box.

    ``spheres`` per box (every row: the rows then have one shape and run as one batched program),
    so the cube's side follows from the row's voidage, L = (spheres V / (1 - eps))^(1/3): with 64
    spheres, 4.4 diameters at eps = 0.6 and 6.9 at eps = 0.9; ``cells`` per side (2: cells of 2.2-3.5
    diameters). ``relaxation_times`` sets
    the simulated time in units of u_ref / g' (u_ref the single-sphere terminal velocity with the
    default constants, g' = g (1 - rho_f / rho_p)), split into ``steps`` fluid steps of
    ``substeps`` DEM substeps, saved every ``save_every`` steps; the measurement averages the
    frames of the second half. The contact stiffness is the largest the contact-time limit allows
    at that DEM step (contacts are rare at these voidages; their overlap stays ~0.1 r).
    float64 by default: in float32 the pressure CG on these 8-cell periodic grids can break down
    (a NaN after it has converged to round-off), seen with 24 spheres at eps = 0.9.
    """

    spheres: int = 64
    cells: int = 2
    relaxation_times: float = 8.0
    steps: int = 20
    substeps: int = 10
    save_every: int = 4
    seed: int = 0
    precision: str = "float64"
    cg_tol: float = 1e-12  # tight: finite-difference checks of the gradient need a converged pressure

    @property
    def min_voidage(self) -> float:
        # The spheres start as a random packing (packing.relaxed_random), possible up to 0.6 solid.
        from .config import RELAXED_MAX_SOLID_FRACTION

        return 1.0 - RELAXED_MAX_SOLID_FRACTION


# ---------------------------------------------------------------------------
# data files


def read_csv(path, defaults: Optional[Dict[str, float]] = None, min_voidage: Optional[float] = None
             ) -> Tuple[DataRow, ...]:
    """Rows of a data file. Lines starting with ``#`` are comments; the header names the columns.

    Required: ``voidage``, ``settling_velocity`` (m/s). ``radius``, ``rho_p``, ``rho_f``, ``mu``
    (SI) come from columns or, for all rows, from ``defaults``; ``weight`` is optional (1).
    """
    defaults = dict(defaults or {})
    min_voidage = SettlingBox().min_voidage if min_voidage is None else min_voidage
    try:
        with open(path, newline="", encoding="utf-8") as f:
            lines = [(k + 1, line) for k, line in enumerate(f) if line.strip() and not line.lstrip().startswith("#")]
    except OSError as exc:
        raise DataError(path, None, None, f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise DataError(path, None, None, "not a text file (a CSV file in UTF-8 was expected)") from None
    if any("\0" in line for _, line in lines):
        raise DataError(path, None, None, "not a text file (it holds NUL bytes; a CSV file was expected)")
    if not lines:
        raise DataError(path, None, None, "no header row (and no data)")
    header_line, header = lines[0]
    columns = [c.strip() for c in next(csv.reader([header]))]
    for name in ("voidage", "settling_velocity"):
        if name not in columns:
            raise DataError(path, header_line, name, "required column missing; the header has " + ", ".join(columns))
    for name in PROPERTIES:
        if name not in columns and name not in defaults:
            raise DataError(path, header_line, name, f"missing: give a column {name!r} or --{name.replace('_', '-')} "
                            "on the command line")
    known = {"voidage", "settling_velocity", "weight", *PROPERTIES}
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
        rows.append(DataRow(**{k: values[k] for k in ("voidage", "settling_velocity", *PROPERTIES, "weight")}))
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


def write_csv(path, rows: Sequence[DataRow], comments: Iterable[str] = ()) -> None:
    """Write rows in the format ``read_csv`` reads (all columns), atomically (no file left half-written
    or a temporary one behind)."""
    import io

    from .paths import write_text

    buffer = io.StringIO()
    for c in comments:
        buffer.write(f"# {c}\n")
    w = csv.writer(buffer, lineterminator="\n")
    w.writerow(("voidage", "settling_velocity", *PROPERTIES, "weight"))
    for r in rows:
        w.writerow([repr(float(getattr(r, k))) for k in ("voidage", "settling_velocity", *PROPERTIES, "weight")])
    write_text(path, buffer.getvalue())


# ---------------------------------------------------------------------------
# one row's simulation


def _reference_velocity(row: DataRow) -> float:
    """Single-sphere terminal velocity with the default constants (m/s): sets the time scale only."""
    from .setup import terminal_velocity

    probe = Config(name="probe", fluid=FluidConfig(rho=row.rho_f, mu=row.mu),
                   particles=ParticlesConfig(count=1, radius=row.radius, rho=row.rho_p))
    return terminal_velocity(probe)


def row_config(row: DataRow, drag: DragConfig = DragConfig(), box: SettlingBox = SettlingBox()) -> Config:
    """The validated periodic settling box of one data row (independent of the constants fitted)."""
    from .config import contact_time
    from .drag import sphere_volume

    side = (box.spheres * sphere_volume(row.radius) / (1.0 - row.voidage)) ** (1.0 / 3.0)  # exact voidage
    rho_mix = row.voidage * row.rho_f + (1.0 - row.voidage) * row.rho_p
    g_reduced = GRAVITY * (1.0 - row.rho_f / row.rho_p)
    t_end = box.relaxation_times * _reference_velocity(row) / g_reduced
    dt = t_end / box.steps
    periodic = {f: "periodic" for f in ("x_lo", "x_hi", "y_lo", "y_hi", "z_lo", "z_hi")}
    cfg = Config(
        name="calibration-row",
        domain=DomainConfig(size=(side,) * 3, cells=(box.cells,) * 3, pressure_difference=rho_mix * GRAVITY * side,
                            **periodic),
        fluid=FluidConfig(rho=row.rho_f, mu=row.mu, cg_tol=box.cg_tol, cg_maxiter=200),
        particles=ParticlesConfig(radius=row.radius, rho=row.rho_p, packing="relaxed", solid_fraction=1.0 - row.voidage,
                                  seed=box.seed),
        contact=ContactConfig(model="linear", stiffness=1.0, restitution=0.5, friction=0.3),
        drag=drag,
        coupling=CouplingConfig(substeps=box.substeps),
        time=TimeConfig(dt=dt, t_end=dt * box.steps),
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
                                       ("particles.positions", cfg.particles.positions),
                                       ("particles.radius_range", cfg.particles.radius_range),
                                       ("contact.skin", cfg.contact.skin)) if value]
    if unscaled or len(set(cfg.domain.size)) != 1:
        from .config import ConfigError, get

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
                                      rho=cfg.particles.rho / cfg.fluid.rho),
        contact=dataclasses.replace(cfg.contact, stiffness=cfg.contact.stiffness * tau**2 / M),
        time=dataclasses.replace(cfg.time, dt=1.0, t_end=cfg.time.t_end / tau),
        output=dataclasses.replace(cfg.output, interval=cfg.output.interval / tau),
        gravity=tuple(g * tau**2 / L for g in cfg.gravity))
    return validate(scaled), Units(L=L, tau=tau, M=M)


def settling_speed(lay, radius, frames, start: int, box_volume=1.0):
    """Mean settling speed (positive down, in the units of ``frames``) relative to the
    zero-volume-flux frame, traced; ``lay``: the box's grid, ``radius``: (N,) of the state,
    ``box_volume``: the box's volume (1 for a row in its own units).

    Per frame u = -(v_p - j): v_p the volume-weighted mean particle velocity, j the total
    volume flux per area (fluid: mean of eps u over the z faces; particles: sum V v / V_box);
    averaged over frames ``start`` onwards.
    """
    import jax
    import jax.numpy as jnp

    from .drag import sphere_volume
    from .fluid import face_voidage

    volume = sphere_volume(radius)
    v_p = jnp.sum(volume * frames.velocity[:, :, 2], axis=1) / jnp.sum(volume)
    fluid_flux = jax.vmap(lambda eps, uz: jnp.mean(face_voidage(lay, eps)[2] * uz))(frames.eps, frames.u[2])
    j = fluid_flux + jnp.sum(volume) * v_p / box_volume
    return -jnp.mean((v_p - j)[start:])


# ---------------------------------------------------------------------------
# the loss


def _to_law(values: Dict[str, float], dtype):
    """The Di Felice law (superficial slip, the rows' convention) at constants ``values``."""
    import jax.numpy as jnp

    from .drag import DiFelice

    return DiFelice(*(jnp.asarray(values[k], dtype) for k in CONSTANTS))


@dataclass
class Problem:
    """Rows, their configurations, and the batched simulation of all of them.

    ``configs``: each row's box in SI (validated); ``scaled``: the same in the row's own units
    (:func:`dimensionless`), which share one static part, so ``state`` and ``params`` hold every
    row along a leading axis and one compiled rollout runs them all; ``units``: each row's.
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

    @property
    def dtype(self):
        from .setup import dtype_of

        return dtype_of(self.configs[0])

    @property
    def spheres(self) -> List[int]:
        return [int(self.state.particles.position.shape[1])] * len(self.rows)


def problem(rows: Sequence[DataRow], fit: Sequence[str] = ("a", "b"), init: Optional[Dict[str, float]] = None,
            box: SettlingBox = SettlingBox()) -> Problem:
    """Set up the rows' simulations; ``init`` gives starting (fitted) or held (others) constants."""
    from .config import ConfigError
    from .setup import init as init_state
    from .setup import static_of
    from .step import Step, stack_states

    for name in fit:
        if name not in CONSTANTS:
            raise ConfigError("--fit", name, "must be among " + ", ".join(CONSTANTS))
    values = {k: getattr(DragConfig(), k) for k in CONSTANTS}
    for k, v in (init or {}).items():
        if k not in CONSTANTS:
            raise ConfigError(f"--init {k}", v, "must be among " + ", ".join(CONSTANTS))
        if not v > 0:
            raise ConfigError(f"drag.{k}", v, "must be positive (the constants are fitted as logarithms)")
        values[k] = float(v)
    configs = [row_config(r, DragConfig(**values), box) for r in rows]
    scaled, units = zip(*(dimensionless(c) for c in configs))
    # One static part: the neighbour list of the largest spheres (in box units) and the skin of the smallest.
    statics = [static_of(c) for c in scaled]
    widest = max(statics, key=lambda s: s.box.cutoff)
    static = dataclasses.replace(widest, box=dataclasses.replace(widest.box, skin=min(s.box.skin for s in statics)))
    state, params = stack_states([init_state(c, capacity=24, static=static) for c in scaled])
    return Problem(tuple(rows), tuple(fit), values, box, configs, list(scaled), list(units), Step(static), state,
                   params)


def simulate(prob: Problem, law, callback=None):
    """Simulated settling speeds (m/s) of every row with the drag ``law`` (one batched rollout of all
    rows; traced under jit/grad) and the final (batched) state. ``callback(state)`` after every saved
    chunk, when ``law`` is concrete (progress bars)."""
    import jax
    import jax.numpy as jnp

    from .step import rollout

    n = len(prob.rows)
    batched_law = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,)), law)
    params = dataclasses.replace(prob.params, drag=batched_law)
    cfg = prob.scaled[0]
    final, frames = rollout(prob.step, prob.state, params, n_steps=cfg.n_steps, save_every=cfg.save_every,
                            callback=callback)
    start = cfg.n_steps // cfg.save_every // 2
    speeds = jax.vmap(lambda r, f: settling_speed(prob.step.static.layout, r, f, start))(
        prob.state.particles.radius, frames)
    velocity = jnp.asarray([u.velocity for u in prob.units], speeds.dtype)
    return speeds * velocity, final


def loss_function(prob: Problem) -> Callable:
    """``loss(theta) -> (loss, (speeds, diagnostics))`` with theta = log of the fitted constants."""
    import jax.numpy as jnp

    measured = jnp.asarray([r.settling_velocity for r in prob.rows], prob.dtype)
    weight = jnp.asarray([r.weight for r in prob.rows], prob.dtype)

    def loss(theta):
        values = dict(prob.fixed)
        for k, name in enumerate(prob.fit):
            values[name] = jnp.exp(theta[k])
        speeds, final = simulate(prob, _to_law(values, prob.dtype))
        err = (speeds - measured) / measured
        return jnp.sum(weight * err**2) / jnp.sum(weight), (speeds, final.diagnostics)

    return loss


def theta_of(prob: Problem):
    import jax.numpy as jnp

    return jnp.log(jnp.asarray([prob.fixed[k] for k in prob.fit], prob.dtype))


def check_runs(prob: Problem, diagnostics, final=None) -> None:
    """Raise SimulationError if any row's rollout failed a runtime check; the message names the data
    row and gives times in s (``final``, the batched final state, lets it say where a NaN arose)."""
    import jax.numpy as jnp

    from .step import SimulationError, check

    cfg = prob.scaled[0]
    n = len(prob.rows)
    state = final if final is not None else prob.state
    state = dataclasses.replace(state, diagnostics=diagnostics, time=jnp.full((n,), float(cfg.time.t_end)),
                                steps=jnp.full((n,), cfg.n_steps))
    try:
        check(state)
    except SimulationError as err:
        raise row_error(prob, err) from None


def row_error(prob: Problem, err: Exception) -> Exception:
    """A batched run's SimulationError ("member k: ... t = T ...", box units) in the data row's terms:
    the row's number and voidage, times in s."""
    import re

    from .step import SimulationError

    text = str(err)
    match = re.match(r"member (\d+): (.*)", text, flags=re.S)
    if not match:
        return SimulationError(text)
    m = int(match.group(1))
    tau = prob.units[m].tau
    body = re.sub(r"(t = |now )([-+0-9.eE]+)( s)", lambda g: f"{g.group(1)}{float(g.group(2)) * tau:.4g}{g.group(3)}",
                  match.group(2))
    return SimulationError(f"data row {m + 1} (voidage {prob.rows[m].voidage:g}): {body}")


# ---------------------------------------------------------------------------
# fitting


@dataclass
class FitResult:
    params: Dict[str, float]
    loss: float
    history: List[float]
    iterations: int
    converged: bool
    speeds: List[float]
    initial_speeds: List[float] = dataclasses.field(default_factory=list)  # at the starting constants
    method: str = "lbfgs"
    evaluations: int = 0  # loss + gradient evaluations (each runs every row's rollout)
    reason: str = ""

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


METHODS = ("lbfgs", "adam")


def fit(prob: Problem, iterations: int = 200, method: str = "lbfgs", lr: float = 0.05, rtol: float = 1e-4,
        atol: float = 1e-10, patience: int = 5, max_step: float = 0.25, callback: Optional[Callable] = None
        ) -> FitResult:
    """Minimise the loss over the log-constants; at most ``iterations`` optimizer steps.

    ``method="lbfgs"`` (default): ``optax.scale_by_lbfgs`` directions with a backtracking
    (Armijo) line search, each step capped at ``max_step`` in every log-constant (a factor
    e^0.25 = 1.28). ``method="adam"``: ``optax.adam`` with an exponentially decaying learning
    rate from ``lr``. Why L-BFGS by default: settling data at one particle size determine
    chi = a - b E(Re) over a narrow band of E, so a and b lie along a long valley; adam crawls
    along it (from a, b = 3.7, 0.65 towards 3.3, 0.5 it was still 19% off in b after 200
    iterations), a quasi-Newton step follows it.

    Stops when the loss is below ``atol``, when its relative change stays below ``rtol`` for
    ``patience`` iterations (``converged``), or when the line search finds no decrease (converged
    if the loss had already stopped changing, i.e. its last change was below ``rtol``).
    ``callback(iteration, loss, values)`` reports progress.
    """
    import jax

    if iterations < 1:
        raise ValueError(f"iterations = {iterations}: must be >= 1")
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: must be one of {', '.join(METHODS)}")
    value_and_grad = jax.jit(jax.value_and_grad(loss_function(prob), has_aux=True))
    counter = [0]

    def evaluate(theta, strict=False):
        """(loss, gradient, speeds); None where a run failed its checks or gave a NaN, unless ``strict``."""
        from .step import SimulationError

        counter[0] += 1
        (loss, (speeds, diag)), grad = value_and_grad(theta)
        try:
            check_runs(prob, diag)
            loss = float(loss)
            if not math.isfinite(loss) or not bool(np.all(np.isfinite(np.asarray(grad)))):
                raise SimulationError("NaN detected in the calibration loss or gradient at constants "
                                      + ", ".join(f"{k}={v:.6g}" for k, v in _values(prob, theta).items()))
        except SimulationError:
            if strict:
                raise
            return None
        return loss, grad, speeds

    step = (_lbfgs_stepper(evaluate, max_step) if method == "lbfgs"
            else _adam_stepper(evaluate, lr, iterations))
    theta = theta_of(prob)
    current = evaluate(theta, strict=True)
    initial_speeds = [float(s) for s in np.asarray(current[2])]
    history, quiet, converged, reason = [], 0, False, "iteration limit"
    best = (theta, current)
    it = 0
    for it in range(1, iterations + 1):
        loss = current[0]
        history.append(loss)
        if loss < best[1][0]:
            best = (theta, current)
        if callback is not None:
            callback(it, loss, _values(prob, theta))
        if loss < atol:
            converged, reason = True, f"loss below {atol:g}"
            break
        if len(history) > 1 and abs(history[-2] - loss) <= rtol * max(history[-2], 1e-300):
            quiet += 1
            if quiet >= patience:
                converged, reason = True, f"relative loss change below {rtol:g} for {patience} iterations"
                break
        else:
            quiet = 0
        if it == iterations:
            break
        moved = step(theta, current)
        if moved is None:
            # Where the loss had already stopped changing this is the minimum to round-off.
            converged = quiet > 0
            reason = "line search found no decrease" + (" (loss already steady)" if converged else "")
            break
        theta, current = moved
    theta, current = best
    return FitResult(params=_values(prob, theta), loss=current[0], history=history, iterations=it,
                     converged=converged, speeds=[float(s) for s in np.asarray(current[2])],
                     initial_speeds=initial_speeds, method=method,
                     evaluations=counter[0], reason=reason)


def _adam_stepper(evaluate, lr, iterations):
    import optax

    opt = optax.adam(optax.exponential_decay(lr, transition_steps=max(1, iterations // 4), decay_rate=0.5))
    state = []

    def step(theta, current):
        if not state:
            state.append(opt.init(theta))
        updates, state[0] = opt.update(current[1], state[0], theta)
        theta = optax.apply_updates(theta, updates)
        return theta, evaluate(theta, strict=True)  # adam cannot step back: a failed run ends the fit

    return step


def _lbfgs_stepper(evaluate, max_step, c1=1e-4, backtracks=10, min_step=1e-8):
    import jax.numpy as jnp
    import optax

    lbfgs = optax.scale_by_lbfgs()
    state = []

    def step(theta, current):
        loss, grad, _ = current
        if not state:
            state.append(lbfgs.init(theta))
        direction, new_state = lbfgs.update(grad, state[0], theta)
        down = -direction
        if not float(jnp.vdot(grad, down)) < 0.0:
            # The curvature pairs stopped describing a convex model: restart from steepest descent.
            new_state = lbfgs.update(grad, lbfgs.init(theta), theta)[1]
            down = -grad
        state[0] = new_state
        size = float(jnp.max(jnp.abs(down)))
        if size > max_step:
            down, size = down * (max_step / size), max_step
        slope = float(jnp.vdot(grad, down))
        t = 1.0
        for _ in range(backtracks):
            if t * size < min_step:
                break
            trial = theta + t * down
            result = evaluate(trial)
            if result is not None and result[0] <= loss + c1 * t * slope:
                return trial, result
            t *= 0.5
        return None

    return step


def _values(prob: Problem, theta) -> Dict[str, float]:
    out = {k: float(v) for k, v in prob.fixed.items()}
    for k, name in enumerate(prob.fit):
        out[name] = float(np.exp(np.asarray(theta)[k]))
    return out


def synthesize(rows: Sequence[DataRow], values: Dict[str, float], box: SettlingBox = SettlingBox(),
               callback: Optional[Callable] = None) -> Tuple[DataRow, ...]:
    """The rows with ``settling_velocity`` replaced by the simulator's, at constants ``values``;
    ``callback(state)`` after each of the ``box.steps // box.save_every`` saved chunks."""
    from .step import SimulationError

    prob = problem(rows, fit=(), init=values, box=box)
    try:
        speeds, final = simulate(prob, _to_law(prob.fixed, prob.dtype), callback=callback)
    except SimulationError as err:
        raise row_error(prob, err) from None
    check_runs(prob, final.diagnostics, final)
    return tuple(dataclasses.replace(r, settling_velocity=float(s)) for r, s in zip(rows, np.asarray(speeds)))
