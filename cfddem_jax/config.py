"""Configuration: frozen dataclasses, validated once at the edge.

Everything that changes array shapes or control flow (grid, boundary types,
particle count, substeps, contact model, drag law) becomes the hashable
``Static`` part that :func:`cfddem_jax.make_step` compiles; every physical
constant (``PHYSICAL`` below lists them with their ranges) becomes the traced
``Params`` pytree made by :func:`cfddem_jax.init` (see :mod:`cfddem_jax.simulation`).

All quantities are SI: metres, seconds, kilograms, pascals.

Dotted keys (``fluid.mu``, ``drag.a`` ...) address the fields below; the
command line's ``--set KEY=VALUE`` goes through :func:`with_updates`, and
:func:`validate` raises :class:`ConfigError` whose message starts with the key.
"""

from __future__ import annotations

import ast
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

import jax.numpy as jnp
import numpy as np

from . import dem, drag, exchange, fluid
from .correlations import GRAVITY
from .drag import sphere_volume

FACE_KINDS = ("periodic", "wall", "inlet", "outlet")
FACE_NAMES = ("x_lo", "x_hi", "y_lo", "y_hi", "z_lo", "z_hi")
DRAG_COUPLINGS = ("explicit", "semi_implicit")
DRAG_LAWS = ("di_felice", "stokes", "schiller_naumann", "gidaspow", "beetstra", "koch_hill", "rong")
SLIP_CONVENTIONS = ("superficial", "interstitial")
CONTACT_MODELS = ("linear", "hertz")
KERNELS = ("trilinear", "centroid")
SCHEMES = ("monolithic", "serial", "parallel")
FORMULATIONS = ("A", "B")
ADVECTION_SCHEMES = ("upwind", "central")
PRECONDITIONERS = ("auto", "multigrid", "jacobi")
PRECISIONS = ("float32", "float64")
BCC_MAX_SOLID_FRACTION = 0.68  # sqrt(3) pi / 8 = 0.6802 when neighbours touch
RELAXED_MAX_SOLID_FRACTION = 0.6  # below random close packing (~0.64), where relaxation reaches zero overlap


class ConfigError(ValueError):
    """A configuration value outside its allowed range; the message names the key."""

    def __init__(self, key: str, value: Any, allowed: str):
        self.key = key
        self.value = value
        self.allowed = allowed
        super().__init__(f"{key} = {value!r}: {allowed}")


@dataclass(frozen=True)
class DomainConfig:
    """Box [0, size] on a uniform grid; one boundary kind per face.

    A face is ``periodic`` (both faces of the axis), ``wall`` (no-slip, also a
    DEM plane wall), ``inlet`` (fluid enters normal to the face at
    ``inlet_velocity``, m/s; a DEM wall) or ``outlet`` (pressure
    ``outlet_pressure`` in Pa, zero-gradient velocity; a DEM wall).
    ``pressure_difference`` (Pa) imposes a mean pressure drop over the box's length along a
    periodic z axis, driving flow towards +z (a body force dp/L on fluid and particles).
    """

    size: Tuple[float, float, float] = (0.4, 0.4, 0.8)
    cells: Tuple[int, int, int] = (8, 8, 16)
    x_lo: str = "wall"
    x_hi: str = "wall"
    y_lo: str = "wall"
    y_hi: str = "wall"
    z_lo: str = "wall"
    z_hi: str = "wall"
    inlet_velocity: float = 0.0
    outlet_pressure: float = 0.0
    pressure_difference: float = 0.0

    def face(self, axis: int, side: int) -> str:
        return getattr(self, FACE_NAMES[2 * axis + side])

    @property
    def periodic(self) -> Tuple[bool, bool, bool]:
        return tuple(self.face(a, 0) == "periodic" for a in range(3))

    @property
    def spacing(self) -> Tuple[float, float, float]:
        return tuple(s / n for s, n in zip(self.size, self.cells))

    @property
    def cell_volume(self) -> float:
        dx, dy, dz = self.spacing
        return dx * dy * dz


@dataclass(frozen=True)
class FluidConfig:
    """Newtonian fluid: density rho (kg/m^3), dynamic viscosity mu (Pa s). The pressure CG's
    preconditioner: ``auto`` is the multigrid V-cycle on grids of 4,096 cells or more and Jacobi
    below (docs/performance.md, "The pressure preconditioner")."""

    rho: float = 1000.0
    mu: float = 1.0e-3
    advection: str = "upwind"
    cfl_max: float = 0.5
    cg_tol: float = 1.0e-6
    cg_maxiter: int = 400
    preconditioner: str = "auto"


@dataclass(frozen=True)
class ParticlesConfig:
    """Spheres: either ``count`` put on random sites of a jittered cubic lattice (spacing
    2.02 r_max) in ``region``, without overlap,
    or explicit ``positions`` (and optionally ``velocities``/``radii``).

    ``radius`` (m) gives equal spheres; ``radius_range`` (m, m) a uniform
    distribution of radii instead. ``rho`` is the solid density (kg/m^3).
    ``packing = "rsa"`` places them by random sequential addition, largest first (denser
    than the lattice sites, up to a solid fraction of about 0.35 for wide size ranges).
    ``packing = "bcc"`` instead fills ``region`` with a body-centred cubic lattice of equal
    spheres at ``solid_fraction`` (at most 0.68; ``count`` is then ignored), its first site at
    the region's lower corner. ``packing = "relaxed"`` fills ``region`` at ``solid_fraction``
    (at most 0.6) with a random packing of equal spheres: uniform random centres whose overlaps
    are then relaxed away (see :mod:`cfddem_jax.packing`). ``fixed`` holds every particle in
    place (a fixed bed): no DEM motion, the fluid still feels their drag.
    """

    count: int = 200
    radius: float = 0.006
    radius_range: Optional[Tuple[float, float]] = None
    rho: float = 2500.0
    region: Optional[Tuple[Tuple[float, float, float], Tuple[float, float, float]]] = None
    positions: Optional[Tuple[Tuple[float, float, float], ...]] = None
    velocities: Optional[Tuple[Tuple[float, float, float], ...]] = None
    radii: Optional[Tuple[float, ...]] = None
    seed: int = 0
    packing: str = "random"
    solid_fraction: float = 0.5
    fixed: bool = False


@dataclass(frozen=True)
class ContactConfig:
    """Soft-sphere contacts.

    ``linear``: normal spring ``stiffness`` k_n (N/m), tangential spring
    ``tangential_ratio`` * k_n. ``hertz``: Hertz–Mindlin from
    ``youngs_modulus`` E (Pa) and ``poisson`` nu. Both: viscous damping from the
    coefficient of ``restitution`` e, Coulomb ``friction`` coefficient. The DEM
    step must satisfy dt_dem <= t_c / ``dt_factor`` (t_c the contact time; for
    Hertz evaluated at ``impact_velocity`` m/s). ``skin`` (m) is added to the
    neighbour-list cutoff 2 r_max; the list is rebuilt when a particle has
    moved skin/2.
    """

    model: str = "linear"
    stiffness: float = 1.0e4
    tangential_ratio: float = 2.0 / 7.0
    youngs_modulus: float = 5.0e6
    poisson: float = 0.45
    restitution: float = 0.5
    friction: float = 0.5
    wall_friction: float = 0.5
    dt_factor: float = 20.0
    impact_velocity: float = 1.0
    skin: Optional[float] = None


@dataclass(frozen=True)
class DragConfig:
    """Drag law and its constants (see :mod:`cfddem_jax.exchange`).

    Di Felice: chi = a - b exp(-(c - log10 Re)^2 / 2), C_D = (d + e / sqrt(Re))^2.
    ``slip``: ``superficial`` (Di Felice 1994: U = eps (u - v) in force and Re,
    the default) or ``interstitial`` (the reference paper: U = u - v).

    Each law reads its own constants only, named after it; phi = 1 - eps,
    Re = eps rho |u - v| d / mu, published values as defaults (formulas and
    references in :mod:`cfddem_jax.drag`). Beetstra et al. (2007):
    F / (3 pi mu d eps |u - v|) = beetstra_a phi / eps^2
    + eps^2 (1 + beetstra_b sqrt(phi)) + beetstra_c Re / (24 eps^2) (...).
    Koch & Hill (2001): F0 = koch_hill_a phi / eps^3 for phi >= 0.4,
    F3 = koch_hill_b + koch_hill_c phi + koch_hill_d / eps^5.
    Rong et al. (2013), Di Felice's form with superficial slip:
    chi = rong_a (1 + eps) - (rong_b - rong_c eps) eps^2 exp(-(rong_d - log10 Re)^2 / 2),
    C_D = (rong_e + rong_f / sqrt(Re))^2.
    """

    law: str = "di_felice"
    slip: str = "superficial"
    a: float = 3.7
    b: float = 0.65
    c: float = 1.5
    d: float = 0.63
    e: float = 4.8
    beetstra_a: float = 10.0
    beetstra_b: float = 1.5
    beetstra_c: float = 0.413
    koch_hill_a: float = 10.0
    koch_hill_b: float = 0.0673
    koch_hill_c: float = 0.212
    koch_hill_d: float = 0.0232
    rong_a: float = 2.65
    rong_b: float = 5.3
    rong_c: float = 3.5
    rong_d: float = 1.5
    rong_e: float = 0.63
    rong_f: float = 4.8


@dataclass(frozen=True)
class CouplingConfig:
    """Fluid–particle coupling.

    ``two_way``: particles act on the fluid (voidage and reaction force);
    with ``False`` the fluid stays at rest (eps = 1) and particles feel drag
    and buoyancy from it. ``substeps``: DEM steps per fluid step (the
    coupling interval). ``kernel``: ``trilinear`` (cloud-in-cell, smooth in
    position, default) or ``centroid``. ``eps_floor``: lower clamp of the
    voidage; how often it fired is counted in the state diagnostics, and
    ``on_eps_floor`` says whether reaching it is a warning or an error.
    ``fluid_forces = False`` gives a particles-only (pure DEM) run: no drag,
    no pressure force, and the fluid is not advanced. ``drag``: ``explicit``
    (second order; the DEM step must stay below the drag's relaxation time
    m / (dF/dv) at the voidage floor) or ``semi_implicit`` (the drag's
    friction coefficient treated implicitly in the particle velocity update:
    stable at any DEM step, first order in the drag; for dense beds of fine
    particles). ``pressure_kick``: after the fluid step each particle gets the
    pressure increment's force -V grad(p^{k+1} - p^k) dt at once, which makes
    the momentum exchange exact to round-off; a bed of liquid-borne spheres
    resting on contacts (a wall, an inlet) can set the pressure and the bottom
    layer oscillating under it, so such cases turn it off (the particles then
    feel grad p^k, one fluid step old).
    ``formulation``: ``A`` (default; the particles feel drag and the pressure
    gradient -V grad p, the fluid -eps grad p) or ``B`` (the particles feel the
    law's drag over eps and buoyancy -rho_f V g, the fluid the whole -grad p,
    as DPMFoam has it; no pressure kick). In a steady uniform bed both give a
    sphere the same force; they differ while the bed accelerates.
    ``scheme``: ``monolithic`` (one jitted step) or a partitioned run, the fluid
    and a separate DEM exchanging data once per fluid step
    (:mod:`cfddem_jax.partitioned`): ``serial`` (the fluid step, then the DEM's
    substeps on that step's fields) or ``parallel`` (both advance at once, the DEM
    on the fields at the interval's start, the fluid on the particles of the
    interval before).
    """

    two_way: bool = True
    fluid_forces: bool = True
    substeps: int = 50
    kernel: str = "trilinear"
    eps_floor: float = 0.3
    on_eps_floor: str = "warn"
    drag: str = "explicit"
    pressure_kick: bool = True
    scheme: str = "monolithic"
    formulation: str = "A"


@dataclass(frozen=True)
class TimeConfig:
    """Fluid time step ``dt`` (s) and end time ``t_end`` (s)."""

    dt: float = 2.0e-3
    t_end: float = 1.0


@dataclass(frozen=True)
class OutputConfig:
    """HDF5 output ``path`` and the interval between frames ``interval`` (s)."""

    path: str = "cfddem-out.h5"
    interval: float = 0.05


@dataclass(frozen=True)
class Config:
    name: str = "custom"
    domain: DomainConfig = field(default_factory=DomainConfig)
    fluid: FluidConfig = field(default_factory=FluidConfig)
    particles: ParticlesConfig = field(default_factory=ParticlesConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    drag: DragConfig = field(default_factory=DragConfig)
    coupling: CouplingConfig = field(default_factory=CouplingConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    gravity: Tuple[float, float, float] = (0.0, 0.0, -GRAVITY)
    precision: str = "float32"

    # -- derived, host-side -------------------------------------------------
    @property
    def dt_dem(self) -> float:
        return self.time.dt / self.coupling.substeps

    @property
    def n_steps(self) -> int:
        return max(1, int(round(self.time.t_end / self.time.dt)))

    @property
    def save_every(self) -> int:
        return max(1, int(round(self.output.interval / self.time.dt)))


# ---------------------------------------------------------------------------
# dotted-key access


def _sections(cfg: Config):
    return {f.name for f in dataclasses.fields(cfg) if dataclasses.is_dataclass(getattr(cfg, f.name))}


def get(cfg: Config, key: str):
    """The value of dotted ``key`` (``"fluid.mu"``, ``"gravity"``) in ``cfg``."""
    section, _, name = key.partition(".")
    return getattr(getattr(cfg, section), name) if name else getattr(cfg, section)


def keys(cfg: Config | None = None):
    """All dotted keys, e.g. ``['name', 'domain.size', ..., 'fluid.mu', ...]``."""
    cfg = cfg or Config()
    out = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out += [f"{f.name}.{g.name}" for g in dataclasses.fields(v)]
        else:
            out.append(f.name)
    return out


def parse_value(key: str, text: str, current: Any):
    """Turn command-line text into the type of the current value."""
    if isinstance(current, bool):
        low = text.strip().lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ConfigError(key, text, "must be true or false")
    if isinstance(current, str):
        return text
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        if isinstance(current, (int, float)):
            raise ConfigError(key, text, "must be a number") from None
        raise ConfigError(key, text, "must be a Python literal (number, tuple or None)") from None
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(current, int) and not isinstance(current, bool) and isinstance(value, float):
        if not value.is_integer():
            raise ConfigError(key, text, "must be an integer")
        value = int(value)
    if isinstance(current, (int, float)) and not isinstance(value, (int, float)):
        raise ConfigError(key, text, "must be a number")
    if isinstance(value, list):
        value = tuple(value)
    return value


def with_updates(cfg: Config, updates) -> Config:
    """Apply ``{"fluid.mu": "0.1", ...}`` (strings are parsed) and validate.

    Values that are not strings are used as they are.
    """
    items = list(updates.items() if isinstance(updates, dict) else updates)
    sections = {}
    top = {}
    for key, raw in items:
        parts = key.split(".")
        if len(parts) == 1 and parts[0] in {f.name for f in dataclasses.fields(cfg)} and parts[0] not in _sections(cfg):
            current = getattr(cfg, parts[0])
            top[parts[0]] = parse_value(key, raw, current) if isinstance(raw, str) else raw
            continue
        if len(parts) != 2 or parts[0] not in _sections(cfg):
            raise ConfigError(key, raw, "unknown key; known keys: " + ", ".join(keys(cfg)))
        sec, name = parts
        sub = sections.get(sec, getattr(cfg, sec))
        if name not in {f.name for f in dataclasses.fields(sub)}:
            raise ConfigError(key, raw, "unknown key; known keys in this section: "
                              + ", ".join(k for k in keys(cfg) if k.startswith(sec + ".")))
        current = getattr(sub, name)
        value = parse_value(key, raw, current) if isinstance(raw, str) else raw
        if sec == "particles" and name == "count" and cfg.particles.positions is not None \
                and "particles.positions" not in dict(items):
            raise ConfigError(key, raw, "this configuration places its particles explicitly "
                              "(particles.positions); set those instead")
        if sec == "particles" and name == "radius" and cfg.particles.radius_range is not None:
            # An explicit radius means equal spheres.
            sub = dataclasses.replace(sub, radius_range=None)
        sections[sec] = dataclasses.replace(sub, **{name: value})
    new = dataclasses.replace(cfg, **top, **sections)
    validate(new)
    return new


# ---------------------------------------------------------------------------
# validation


def _positive(key, value, unit=""):
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
        raise ConfigError(key, value, f"must be a finite number > 0{(' ' + unit) if unit else ''}")


def _in_range(key, value, lo, hi, lo_open=False, hi_open=False):
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    if not ok:
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        raise ConfigError(key, value, f"must be in {lb}{lo}, {hi}{rb}")


def _choice(key, value, allowed):
    if value not in allowed:
        raise ConfigError(key, value, "must be one of " + ", ".join(allowed))


def _triple(key, value, kind=float):
    if not (isinstance(value, tuple) and len(value) == 3):
        raise ConfigError(key, value, "must be a tuple of 3 numbers")
    for v in value:
        if kind is int and (not isinstance(v, int) or isinstance(v, bool)):
            raise ConfigError(key, value, "must be 3 integers")


def _gravity(key, value):
    _triple(key, value)
    for g in value:
        _in_range(key, g, -1e3, 1e3)


@dataclass(frozen=True)
class Range:
    """The allowed values of one physical constant: ``lo`` to ``hi``, each end included unless
    ``lo_open`` / ``hi_open``; ``unit`` for the message. One table (``PHYSICAL``) serves ``validate``,
    ``with_params`` and the calibration's bounds."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False
    unit: str = ""

    def check(self, key, value):
        if self.lo == 0.0 and self.lo_open and self.hi == math.inf:
            _positive(key, value, self.unit)
        else:
            _in_range(key, value, self.lo, self.hi, self.lo_open, self.hi_open)


def _above_zero(unit=""):
    return Range(0.0, math.inf, lo_open=True, unit=unit)


# The range of every physical constant (the traced params), one entry per key; gravity, three
# components each in [-1000, 1000] m/s^2, has its own rule (``_gravity``).
PHYSICAL: Dict[str, Range] = {
    "domain.inlet_velocity": Range(-1e3, 1e3, unit="m/s"),
    "domain.outlet_pressure": Range(-1e12, 1e12, unit="Pa"),
    "domain.pressure_difference": Range(-1e12, 1e12, unit="Pa"),
    "fluid.rho": _above_zero("kg/m^3"),
    "fluid.mu": _above_zero("Pa s"),
    "particles.rho": _above_zero("kg/m^3"),
    "contact.stiffness": _above_zero("N/m"),
    "contact.tangential_ratio": Range(0.0, 1.0),
    "contact.youngs_modulus": _above_zero("Pa"),
    "contact.poisson": Range(-1.0, 0.5, lo_open=True, hi_open=True),
    "contact.restitution": Range(0.0, 1.0, lo_open=True),
    "contact.friction": Range(0.0, 10.0),
    "contact.wall_friction": Range(0.0, 10.0),
    "drag.a": _above_zero(),
    # b >= 0: the dip of Di Felice's exponent (docs/calibration.md says why it is not let go negative).
    "drag.b": Range(0.0, 100.0),
    "drag.c": Range(-10.0, 10.0),
    "drag.d": _above_zero(),
    "drag.e": _above_zero(),
    "drag.beetstra_a": _above_zero(),
    "drag.beetstra_b": Range(0.0, 100.0),
    "drag.beetstra_c": Range(0.0, 100.0),
    "drag.koch_hill_a": _above_zero(),
    "drag.koch_hill_b": Range(0.0, 100.0),
    "drag.koch_hill_c": Range(0.0, 100.0),
    "drag.koch_hill_d": Range(0.0, 100.0),
    "drag.rong_a": _above_zero(),
    "drag.rong_b": Range(0.0, 100.0),
    "drag.rong_c": Range(0.0, 100.0),
    "drag.rong_d": Range(-10.0, 10.0),
    "drag.rong_e": _above_zero(),
    "drag.rong_f": _above_zero(),
    "gravity": None,
}


def check_physical(key: str, value) -> None:
    """Raise :class:`ConfigError` if the physical constant ``key`` is outside its range."""
    if key == "gravity":
        _gravity(key, value)
    else:
        PHYSICAL[key].check(key, value)


def physical_range(key: str) -> Range:
    """The range of the scalar physical constant ``key`` (a ConfigError naming the scalar keys otherwise)."""
    if PHYSICAL.get(key) is None:
        raise ConfigError(key, None, "not a scalar physical constant; those are " +
                          ", ".join(k for k, v in PHYSICAL.items() if v is not None))
    return PHYSICAL[key]


def particle_radii_bounds(cfg: Config) -> Tuple[float, float]:
    p = cfg.particles
    if p.radii is not None:
        return min(p.radii), max(p.radii)
    if p.radius_range is not None:
        return tuple(p.radius_range)
    return p.radius, p.radius


def smallest_particle(cfg: Config):
    """(mass kg, radius m) of the smallest configured sphere."""
    r_min, _ = particle_radii_bounds(cfg)
    return cfg.particles.rho * sphere_volume(r_min), r_min


def contact_time(cfg: Config) -> float:
    """Duration of the shortest particle–particle contact (s): the linear law's, or Hertz's at
    ``contact.impact_velocity`` (formulas in :mod:`cfddem_jax.dem`)."""
    m, r = smallest_particle(cfg)
    c = cfg.contact
    if c.model == "linear":
        return dem.linear_contact_time(0.5 * m, c.stiffness, c.restitution)
    e_star, _ = dem.effective_moduli(c.youngs_modulus, c.poisson)
    return dem.hertz_contact_time(0.5 * m, 0.5 * r, e_star, c.impact_velocity)


def drag_relaxation_time(cfg: Config) -> float:
    """Shortest drag relaxation time m / (d|F|/d|v|) of the smallest particle (s), for the configured
    law at voidages from ``coupling.eps_floor`` to 1 and slips up to the larger of the single
    sphere's terminal velocity and the inlet velocity over the floor: the explicit drag's stability
    limit (in a dense bed 10-100 times shorter than Stokes' m / (6 pi mu r))."""
    m, r = smallest_particle(cfg)
    law = drag_law(cfg)
    g = math.sqrt(sum(x * x for x in cfg.gravity))
    floor = cfg.coupling.eps_floor
    # The single sphere's terminal velocity: at eps = 1 formulation B's drag over eps is the law's.
    terminal = exchange.settling_velocity(law, r, cfg.particles.rho, cfg.fluid.rho, cfg.fluid.mu, g) if g > 0 else 0.0
    top = max(terminal, abs(cfg.domain.inlet_velocity) / floor, 1e-6)
    eps = [floor + (1.0 - floor) * k / 7 for k in range(8)]
    slopes = exchange.drag_slopes(law, r, cfg.fluid.rho, cfg.fluid.mu, eps, [top * 1e-3, 0.3 * top, top])
    if cfg.coupling.formulation == "B":  # the particles feel the law's drag over eps
        slopes = slopes / np.asarray(eps)[:, None]
    return m / float(slopes.max())


def particle_count(cfg: Config) -> int:
    p = cfg.particles
    return len(p.positions) if p.positions is not None else p.count


def validate(cfg: Config) -> Config:
    """Check every field once; raise :class:`ConfigError` naming the first bad key."""
    d = cfg.domain
    _triple("domain.size", d.size)
    for s in d.size:
        _positive("domain.size", s, "m")
    _triple("domain.cells", d.cells, int)
    for n in d.cells:
        if n < 2:
            raise ConfigError("domain.cells", d.cells, "each must be an integer >= 2")
    for name in FACE_NAMES:
        _choice(f"domain.{name}", getattr(d, name), FACE_KINDS)
    for axis in range(3):
        lo, hi = d.face(axis, 0), d.face(axis, 1)
        if (lo == "periodic") != (hi == "periodic"):
            raise ConfigError(f"domain.{FACE_NAMES[2 * axis]}", lo,
                              f"periodic must be set on both faces of the axis (other face is {hi!r})")
    kinds = [getattr(d, n) for n in FACE_NAMES]
    if "inlet" in kinds and "outlet" not in kinds:
        raise ConfigError("domain.inlet_velocity", d.inlet_velocity,
                          "an inlet needs an outlet face somewhere to let the fluid out")
    for key in PHYSICAL:
        check_physical(key, get(cfg, key))
    if d.pressure_difference != 0.0 and not d.periodic[2]:
        raise ConfigError("domain.pressure_difference", d.pressure_difference,
                          "needs periodic z faces (domain.z_lo = domain.z_hi = periodic); use an inlet and an "
                          "outlet otherwise")

    f = cfg.fluid
    _choice("fluid.advection", f.advection, ADVECTION_SCHEMES)
    _in_range("fluid.cfl_max", f.cfl_max, 0.0, 1.0, lo_open=True)
    _in_range("fluid.cg_tol", f.cg_tol, 0.0, 1e-2, lo_open=True)
    if not isinstance(f.cg_maxiter, int) or f.cg_maxiter < 1:
        raise ConfigError("fluid.cg_maxiter", f.cg_maxiter, "must be an integer >= 1")
    _choice("fluid.preconditioner", f.preconditioner, PRECONDITIONERS)

    p = cfg.particles
    if not isinstance(p.count, int) or isinstance(p.count, bool) or p.count < 0:
        raise ConfigError("particles.count", p.count, "must be an integer >= 0")
    if p.radius_range is not None:
        if not (isinstance(p.radius_range, tuple) and len(p.radius_range) == 2):
            raise ConfigError("particles.radius_range", p.radius_range, "must be (r_min, r_max) in m")
        _positive("particles.radius_range", p.radius_range[0], "m")
        if p.radius_range[1] < p.radius_range[0]:
            raise ConfigError("particles.radius_range", p.radius_range, "r_max must be >= r_min")
    else:
        _positive("particles.radius", p.radius, "m")
    if p.radii is not None:
        for r in p.radii:
            _positive("particles.radii", r, "m")
    r_min, r_max = particle_radii_bounds(cfg)
    if 2 * r_max >= min(d.size):
        raise ConfigError("particles.radius", r_max, f"diameter must be < the smallest box side {min(d.size)} m")
    if p.positions is not None:
        n = len(p.positions)
        for name in ("velocities", "radii"):
            arr = getattr(p, name)
            if arr is not None and len(arr) != n:
                raise ConfigError(f"particles.{name}", f"{len(arr)} entries", f"must have one entry per position ({n})")
        for i, x in enumerate(p.positions):
            for axis in range(3):
                if not (0.0 <= x[axis] <= d.size[axis]):
                    raise ConfigError("particles.positions", f"particle {i} at {tuple(x)}",
                                      f"must lie inside the domain [0, {d.size[axis]}] along axis {'xyz'[axis]}")
    _choice("particles.packing", p.packing, ("random", "rsa", "bcc", "relaxed"))
    if p.packing == "bcc":
        _in_range("particles.solid_fraction", p.solid_fraction, 0.0, BCC_MAX_SOLID_FRACTION, lo_open=True)
    if p.packing == "relaxed":
        _in_range("particles.solid_fraction", p.solid_fraction, 0.0, RELAXED_MAX_SOLID_FRACTION, lo_open=True)
    if not isinstance(p.fixed, bool):
        raise ConfigError("particles.fixed", p.fixed, "must be true or false")
    if p.region is not None:
        lo, hi = p.region
        for axis in range(3):
            if not (0.0 <= lo[axis] < hi[axis] <= d.size[axis]):
                raise ConfigError("particles.region", p.region,
                                  f"must satisfy 0 <= lo < hi <= {d.size[axis]} along axis {'xyz'[axis]}")

    c = cfg.contact
    _choice("contact.model", c.model, CONTACT_MODELS)
    _in_range("contact.dt_factor", c.dt_factor, 1.0, 1e6)
    _positive("contact.impact_velocity", c.impact_velocity, "m/s")
    if c.skin is not None:
        _positive("contact.skin", c.skin, "m")

    g = cfg.drag
    _choice("drag.law", g.law, DRAG_LAWS)
    _choice("drag.slip", g.slip, SLIP_CONVENTIONS)

    k = cfg.coupling
    if not isinstance(k.two_way, bool):
        raise ConfigError("coupling.two_way", k.two_way, "must be true or false")
    if not isinstance(k.fluid_forces, bool):
        raise ConfigError("coupling.fluid_forces", k.fluid_forces, "must be true or false")
    if not isinstance(k.substeps, int) or isinstance(k.substeps, bool) or k.substeps < 1:
        raise ConfigError("coupling.substeps", k.substeps, "must be an integer >= 1")
    _choice("coupling.kernel", k.kernel, KERNELS)
    _in_range("coupling.eps_floor", k.eps_floor, 0.0, 1.0, lo_open=True, hi_open=True)
    _choice("coupling.on_eps_floor", k.on_eps_floor, ("warn", "error"))
    _choice("coupling.drag", k.drag, DRAG_COUPLINGS)
    if not isinstance(k.pressure_kick, bool):
        raise ConfigError("coupling.pressure_kick", k.pressure_kick, "must be true or false")
    _choice("coupling.scheme", k.scheme, SCHEMES)
    _choice("coupling.formulation", k.formulation, FORMULATIONS)
    if k.scheme != "monolithic" and not (k.two_way and k.fluid_forces and not cfg.particles.fixed):
        raise ConfigError("coupling.scheme", k.scheme, "a partitioned run (coupling.scheme serial or parallel, "
                          "which --dem implies) couples moving particles both ways: needs coupling.two_way = true, "
                          "coupling.fluid_forces = true and particles.fixed = false (or scheme = monolithic)")

    t = cfg.time
    _positive("time.dt", t.dt, "s")
    _positive("time.t_end", t.t_end, "s")
    _positive("output.interval", cfg.output.interval, "s")
    if not isinstance(cfg.output.path, str) or not cfg.output.path:
        raise ConfigError("output.path", cfg.output.path, "must be a file path")
    _choice("precision", cfg.precision, PRECISIONS)

    _check_cells(cfg)
    _check_time_steps(cfg)
    return cfg


def _check_cells(cfg: Config) -> None:
    """The unresolved method averages over cells: a particle wider than a cell would put more than a
    cell's volume into it (eps below the floor, then NaN). Cells must be at least a diameter wide."""
    if not cfg.coupling.fluid_forces or (particle_count(cfg) == 0 and cfg.particles.packing == "random"):
        return
    _, r_max = particle_radii_bounds(cfg)
    d = 2.0 * r_max
    for axis, (side, n) in enumerate(zip(cfg.domain.size, cfg.domain.cells)):
        if side / n < d * (1 - 1e-9):
            raise ConfigError("domain.cells", cfg.domain.cells,
                              f"cells of {side / n:.3g} m along {'xyz'[axis]} are narrower than the largest particle "
                              f"diameter {d:.3g} m; the unresolved method needs cells at least one diameter wide "
                              f"(three or more for accurate drag): at most {max(1, int(side / d))} cells along "
                              f"{'xyz'[axis]}, or smaller particles.radius")


def _check_time_steps(cfg: Config) -> None:
    """Stability limits known before the run starts (the run checks CFL too)."""
    dt_visc = fluid.viscous_time_step_limit(cfg.fluid.mu / cfg.fluid.rho, cfg.domain.spacing, cfg.coupling.eps_floor)
    if cfg.time.dt > dt_visc:
        raise ConfigError("time.dt", cfg.time.dt,
                          f"must be <= {dt_visc:.3g} s, the explicit viscous stability limit "
                          f"eps_floor / (8/3 nu sum 1/dx_i^2) for this grid and viscosity")
    u_ref = abs(cfg.domain.inlet_velocity)
    dx_min = min(cfg.domain.spacing)
    if u_ref * cfg.time.dt / dx_min > cfg.fluid.cfl_max:
        raise ConfigError("time.dt", cfg.time.dt,
                          f"inlet CFL {u_ref * cfg.time.dt / dx_min:.3g} exceeds fluid.cfl_max = "
                          f"{cfg.fluid.cfl_max}; use time.dt <= {cfg.fluid.cfl_max * dx_min / u_ref:.3g} s")
    # The DEM substeps come after the fluid step is settled: their limits divide it.
    n = particle_count(cfg) if cfg.particles.packing == "random" else 1
    if n > 0 and not cfg.particles.fixed:  # a fixed bed has no contacts to resolve
        limits = [(contact_time(cfg) / cfg.contact.dt_factor,
                   f"the contact-time limit t_c/{cfg.contact.dt_factor:g}")]
        if cfg.coupling.fluid_forces and cfg.coupling.drag == "explicit":
            limits.append((drag_relaxation_time(cfg), f"the {cfg.drag.law} drag's relaxation time m / (dF/dv) of "
                           f"the smallest particle at voidages down to coupling.eps_floor = {cfg.coupling.eps_floor:g} "
                           "(explicit drag would be unstable)"))
        for limit, what in limits:
            if cfg.dt_dem > limit * (1 + 1e-12):
                fixes = f"use substeps >= {math.ceil(cfg.time.dt / limit)} or a smaller time.dt"
                if "drag" in what:
                    fixes = (f"use substeps >= {math.ceil(cfg.time.dt / limit)}, a smaller time.dt, or "
                             "coupling.drag = semi_implicit, which lifts the drag limit")
                raise ConfigError(
                    "coupling.substeps", cfg.coupling.substeps,
                    f"DEM step time.dt/substeps = {cfg.dt_dem:.3g} s exceeds {what} = {limit:.3g} s; {fixes}")


# ---------------------------------------------------------------------------
# round trip and reference


def _tuples(value):
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def from_dict(data: dict) -> Config:
    """Rebuild a :class:`Config` from ``dataclasses.asdict`` output (e.g. the JSON in a result file)."""
    kwargs = {}
    for f in dataclasses.fields(Config):
        if f.name not in data:
            continue
        value = data[f.name]
        default = getattr(Config(), f.name)
        if dataclasses.is_dataclass(default):
            known = {g.name for g in dataclasses.fields(default)}
            value = type(default)(**{k: _tuples(v) for k, v in value.items() if k in known})
        else:
            value = _tuples(value)
        kwargs[f.name] = value
    return validate(Config(**kwargs))


# ---------------------------------------------------------------------------
# the configured laws (their constants as arrays: the traced part starts here)


def drag_law(cfg: Config, dtype=jnp.float32):
    """The configured drag law with its constants (``drag.law``, ``drag.slip``, ``drag.a`` ...)."""
    cls = drag.LAWS[cfg.drag.law]
    names = [f.name for f in dataclasses.fields(cls) if f.name != "slip"]
    values = {n: jnp.asarray(getattr(cfg.drag, n), dtype) for n in names}
    return cls(**values, slip=cfg.drag.slip) if cls is drag.DiFelice else cls(**values)


def contact_law(cfg: Config, dtype=jnp.float32):
    """The configured contact law with its constants (``contact.model``, ``contact.stiffness`` ...)."""
    cls = dem.LAWS[cfg.contact.model]
    return cls(**{f.name: jnp.asarray(getattr(cfg.contact, f.name), dtype) for f in dataclasses.fields(cls)})
