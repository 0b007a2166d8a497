"""Configuration: frozen dataclasses, validated once at the edge.

Everything that changes array shapes or control flow (grid, boundary types,
particle count, substeps, contact model, drag law) becomes the hashable
``Static`` part that :func:`cfddem_jax.make_step` compiles; every physical
constant (the keys declared with :func:`constant`, ``PHYSICAL`` lists them with
their ranges) becomes the traced ``Params`` pytree made by :func:`cfddem_jax.init`
(see :mod:`cfddem_jax.simulation`).

All quantities are SI: metres, seconds, kilograms, pascals.

Dotted keys (``fluid.mu``, ``drag.a`` ...) address the fields below; the
command line's ``--set KEY=VALUE`` goes through :func:`with_updates`, and
:func:`validate` raises :class:`ConfigError` whose message starts with the key.

Each field is declared once, with :func:`key` or :func:`constant`: type (the
annotation), default, unit, range or choices and a one-line doc. ``SCHEMA``,
read from those declarations, is the one table behind :func:`validate`'s
per-key checks, ``PHYSICAL`` (the traced constants' ranges: ``with_params`` and
the calibration's bounds), the case file's comments and docs/config-reference.md
(:mod:`cfddem_jax.casefile`). Checks that involve several keys (time-step
limits, particles inside the box) are written out in :func:`validate`.
"""

from __future__ import annotations

import ast
import dataclasses
import math
import typing
from collections.abc import Mapping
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
DRAG_LAWS = tuple(drag.LAWS)
SLIP_CONVENTIONS = ("superficial", "interstitial")
CONTACT_MODELS = tuple(dem.LAWS)
KERNELS = ("trilinear", "centroid")
SCHEMES = ("monolithic", "serial", "parallel")
FORMULATIONS = ("A", "B")
ADVECTION_SCHEMES = ("upwind", "central")
PRECONDITIONERS = ("auto", "multigrid", "jacobi")
PRECISIONS = ("float32", "float64")
PACKINGS = ("random", "rsa", "bcc", "relaxed")
SHAPES = ("box", "cylinder")
ON_EPS_FLOOR = ("warn", "error")
MAX_STEPS = 1e9  # fluid steps of one run: beyond, a t_end is a typo (1e9 steps of a tiny case take weeks)
MAX_OVERLAP = 0.05  # of the smaller diameter, between given positions
BCC_MAX_SOLID_FRACTION = 0.68  # sqrt(3) pi / 8 = 0.6802 when neighbours touch
RELAXED_MAX_SOLID_FRACTION = 0.6  # below random close packing (~0.64), where relaxation reaches zero overlap


class ConfigError(ValueError):
    """A configuration value outside its allowed range; the message names the key."""

    def __init__(self, key: str, value: Any, allowed: str):
        self.key = key
        self.value = value
        self.allowed = allowed
        super().__init__(f"{key} = {value!r}: {allowed}")


# ---------------------------------------------------------------------------
# the schema: what a key is declared with


def _is_number(value) -> bool:
    """A finite real number: Python's, numpy's (np.float32(0.02)) or a 0-d array's (jnp.array(0.02))."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, (int, float, np.integer, np.floating)):
        return math.isfinite(value)
    if getattr(value, "shape", None) == () and np.issubdtype(getattr(value, "dtype", np.dtype(object)), np.number):
        return bool(np.isfinite(value)) and not np.issubdtype(value.dtype, np.complexfloating)
    return False


def _is_integer(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _num(x: float) -> str:
    """A bound as people write it: 1e12, -1000, 0.01."""
    mantissa, _, exponent = f"{x:g}".partition("e")
    return f"{mantissa}e{int(exponent)}" if exponent else mantissa


@dataclass(frozen=True)
class Range:
    """The allowed values of a number: ``lo`` to ``hi``, each end included unless ``lo_open`` /
    ``hi_open``; ``unit`` for the message (:func:`schema` sets it from the key's)."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False
    unit: str = ""
    guard: bool = False  # hi is no physical limit, only far past any real value (a typo's guard)

    def contains(self, value, integer: bool = False) -> bool:
        if not (_is_integer(value) if integer else _is_number(value)):
            return False
        return (value > self.lo if self.lo_open else value >= self.lo) and \
            (value < self.hi if self.hi_open else value <= self.hi)

    def rule(self, integer: bool = False) -> str:
        """What a value outside the range is told (the part of the ConfigError after the colon)."""
        unbounded = self.hi == math.inf
        if integer:
            bound = f"{'>' if self.lo_open else '>='} {_num(self.lo)}" if unbounded else f"in {self.text()}"
            return f"must be an integer {bound}"
        if self.lo == 0.0 and self.lo_open and (unbounded or self.guard):
            top = f" (at most {_num(self.hi)})" if self.guard else ""
            return f"must be a finite number > 0{(' ' + self.unit) if self.unit else ''}{top}"
        return f"must be in {'(' if self.lo_open else '['}{self.lo}, {self.hi}{')' if self.hi_open else ']'}"

    def text(self) -> str:
        """The range as the case file's comments and the reference write it: ``> 0``, ``[0, 100]``."""
        if self.hi == math.inf:
            return f"{'>' if self.lo_open else '>='} {_num(self.lo)}"
        return f"{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.hi_open else ']'}"

    def check(self, key, value, integer: bool = False):
        if not self.contains(value, integer):
            raise ConfigError(key, value, self.rule(integer))


_POSITIVE = Range(0.0, math.inf, lo_open=True)


def _kind(tp):
    """``(optional, base, element, length)`` of an annotation: ``Optional[Tuple[float, float]]`` is
    ``(True, tuple, float, 2)``, ``Tuple[float, ...]`` ``(False, tuple, float, None)``."""
    args = typing.get_args(tp)
    optional = typing.get_origin(tp) is typing.Union and type(None) in args
    if optional:
        tp = next(a for a in args if a is not type(None))
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        return (optional, tuple, args[0], None) if len(args) == 2 and args[1] is Ellipsis else \
            (optional, tuple, args[0], len(args))
    return optional, tp, None, None


@dataclass(frozen=True)
class Key:
    """One configuration key as its field declares it (:func:`key`): ``unit``, the ``range`` of a
    number (of each component of a tuple) or the ``choices`` of a text, a one-line ``doc``, and
    whether it is ``traced`` (a physical constant of the Params pytree). ``note`` says what the
    type and range cannot, checked by hand in :func:`validate` (limits that involve other keys);
    ``form`` replaces the generated description of a nested value. :func:`schema` adds the dotted
    ``name``, the ``type`` (the field's annotation) and the ``default``."""

    unit: str = "-"
    range: Optional[Range] = None
    choices: Optional[Tuple[str, ...]] = None
    doc: str = ""
    note: str = ""
    form: str = ""
    traced: bool = False
    name: str = ""
    type: Any = None
    default: Any = None

    @property
    def scalar(self) -> bool:
        return _kind(self.type)[1] is not tuple

    @property
    def allowed(self) -> str:
        """The allowed values as text: the case file's comment and the reference's column."""
        _, base, element, length = _kind(self.type)
        rng = self.range.text() if self.range else ""
        if self.form:
            text = self.form
        elif self.choices:
            text = " | ".join(self.choices)
        elif base is bool:
            text = "true | false"
        elif base is str:
            text = "text"
        elif base is int:
            text = f"integer {rng}".strip()
        elif base is tuple:
            noun = "integers" if element is int else "numbers"
            text = (f"{length} {noun}" if length else noun) + ((" in " if rng[0] in "[(" else " ") + rng if rng else "")
        else:
            text = rng or "a number"
        return f"{text}; {self.note}" if self.note else text

    def check(self, value) -> None:
        """Raise :class:`ConfigError` if ``value`` is not of this key's type, range and choices."""
        optional, base, element, length = _kind(self.type)
        if value is None and optional:
            return
        if base is tuple:
            if typing.get_origin(element) is tuple:
                return  # points, checked against the domain by validate
            if not isinstance(value, tuple) or (length is not None and len(value) != length):
                raise ConfigError(self.name, value, f"must be a tuple of {length or 'any number of'} numbers")
            if element is int and not all(_is_integer(v) for v in value):
                raise ConfigError(self.name, value, f"must be {length} integers")
            for v in value:
                self._check_one(v, element, value, "each ")
        else:
            self._check_one(value, base, value)

    def _check_one(self, v, base, shown, each=""):
        if base is bool:
            if not isinstance(v, bool):
                raise ConfigError(self.name, shown, "must be true or false")
        elif self.choices is not None:
            if v not in self.choices:
                raise ConfigError(self.name, shown, "must be one of " + ", ".join(self.choices))
        elif base is str:
            if not isinstance(v, str):
                raise ConfigError(self.name, shown, "must be text")
        elif self.range is not None:
            if not self.range.contains(v, base is int):
                raise ConfigError(self.name, shown, each + self.range.rule(base is int))
        elif not (_is_integer(v) if base is int else _is_number(v)):
            raise ConfigError(self.name, shown, each + ("must be an integer" if base is int else "must be a number"))


def key(default=dataclasses.MISSING, *, doc: str, unit: str = "-", range: Optional[Range] = None,
        choices: Optional[Tuple[str, ...]] = None, note: str = "", form: str = "", traced: bool = False):
    """A configuration field with its default and its :class:`Key` (unit, range or choices, doc)."""
    return field(default=default, metadata={"key": Key(unit=unit, range=range, choices=choices, doc=doc, note=note,
                                                       form=form, traced=traced)})


def constant(default, *, doc: str, unit: str = "-", range: Optional[Range] = None, note: str = ""):
    """A physical constant: a :func:`key` that is traced (``Params``), differentiable and range-checked
    by ``with_params`` and the calibration's bounds too."""
    return key(default, doc=doc, unit=unit, range=range, note=note, traced=True)


# ---------------------------------------------------------------------------
# the configuration

_FACE = dict(choices=FACE_KINDS)


@dataclass(frozen=True)
class DomainConfig:
    """Box [0, size] on a uniform grid; one boundary kind per face (``shape = cylinder``: a
    cylindrical column inside the box, whose wall then replaces the x and y faces' for the fluid
    and the particles).

    A face is ``periodic`` (both faces of the axis), ``wall`` (no-slip, also a
    DEM plane wall), ``inlet`` (fluid enters normal to the face at
    ``inlet_velocity``; a DEM wall) or ``outlet`` (pressure ``outlet_pressure``,
    zero-gradient velocity; a DEM wall). ``pressure_difference`` drives flow
    towards +z along a periodic z axis: a body force dp/L on fluid and particles.
    """

    size: Tuple[float, float, float] = key((0.4, 0.4, 0.8), unit="m", range=_POSITIVE, doc="side lengths of the box")
    cells: Tuple[int, int, int] = key((8, 8, 16), range=Range(2, math.inf), doc="grid cells along x, y, z",
                                      note="each cell at least a particle diameter wide")
    x_lo: str = key("wall", **_FACE, doc="boundary at x = 0")
    x_hi: str = key("wall", **_FACE, doc="boundary at x = size[0]")
    y_lo: str = key("wall", **_FACE, doc="boundary at y = 0")
    y_hi: str = key("wall", **_FACE, doc="boundary at y = size[1]")
    z_lo: str = key("wall", **_FACE, doc="boundary at z = 0")
    z_hi: str = key("wall", **_FACE, doc="boundary at z = size[2]")
    inlet_velocity: float = constant(0.0, unit="m/s", range=Range(-1e3, 1e3),
                                     doc="fluid velocity into the box, normal to the inlet faces")
    outlet_pressure: float = constant(0.0, unit="Pa", range=Range(-1e12, 1e12), doc="pressure on the outlet faces")
    pressure_difference: float = constant(0.0, unit="Pa", range=Range(-1e12, 1e12),
                                          doc="mean pressure drop over the box's length along z",
                                          note="needs periodic z faces")
    shape: str = key("box", choices=SHAPES, doc="the column's shape: the box, or a cylinder inside it",
                     note="cylinder: axis along z through the box's centre, the fluid in the cells whose centre "
                          "lies inside it")
    diameter: Optional[float] = key(None, unit="m", range=_POSITIVE, doc="the cylinder's inner diameter",
                                    note="shape = cylinder; at most the box's x and y sides")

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
    """Newtonian fluid. The pressure CG's preconditioner ``auto`` is the multigrid V-cycle on grids
    of 4,096 cells or more and Jacobi below (docs/performance.md, "The pressure preconditioner")."""

    # Upper ends far beyond any fluid (mercury 13,546 kg/m^3, bitumen ~1e5 Pa s): a value past them
    # is a typo, and the time-step limits computed from it would underflow to 0 s.
    rho: float = constant(1000.0, unit="kg/m^3", range=Range(0.0, 1e5, lo_open=True, guard=True),
                          doc="fluid density")
    mu: float = constant(1.0e-3, unit="Pa s", range=Range(0.0, 1e8, lo_open=True, guard=True),
                         doc="dynamic viscosity")
    advection: str = key("upwind", choices=ADVECTION_SCHEMES, doc="discretisation of the advective term")
    cfl_max: float = key(0.5, range=Range(0.0, 1.0, lo_open=True), doc="largest CFL number a run may reach")
    cg_tol: float = key(1.0e-6, range=Range(0.0, 1e-2, lo_open=True),
                        doc="relative residual at which the pressure CG stops")
    cg_maxiter: int = key(400, range=Range(1, math.inf), doc="most iterations of the pressure CG")
    preconditioner: str = key("auto", choices=PRECONDITIONERS, doc="preconditioner of the pressure CG")


@dataclass(frozen=True)
class ParticlesConfig:
    """Spheres: either ``count`` put on random sites of a jittered cubic lattice (spacing
    2.02 r_max) in ``region``, without overlap, or explicit ``positions`` (and optionally
    ``velocities``/``radii``).

    ``radius`` gives equal spheres; ``radius_range`` a uniform distribution of radii instead.
    ``packing = "rsa"`` places them by random sequential addition, largest first (denser
    than the lattice sites, up to a solid fraction of about 0.35 for wide size ranges).
    ``packing = "bcc"`` instead fills ``region`` with a body-centred cubic lattice of equal
    spheres at ``solid_fraction`` (``count`` is then ignored), its first site at the region's
    lower corner. ``packing = "relaxed"`` fills ``region`` at ``solid_fraction`` with a random
    packing of equal spheres: uniform random centres whose overlaps are then relaxed away (see
    :mod:`cfddem_jax.packing`). ``fixed`` holds every particle in place (a fixed bed): no DEM
    motion, the fluid still feels their drag.
    """

    count: int = key(200, range=Range(0, math.inf), doc="number of spheres", note="random and rsa packings")
    radius: float = key(0.006, unit="m", range=_POSITIVE, doc="radius of equal spheres",
                        note="diameter < the smallest box side")
    radius_range: Optional[Tuple[float, float]] = key(None, unit="m", range=_POSITIVE,
                                                      doc="(r_min, r_max) of uniformly distributed radii",
                                                      note="r_min <= r_max; leave out for equal spheres")
    rho: float = constant(2500.0, unit="kg/m^3", range=Range(0.0, 1e5, lo_open=True, guard=True),
                          doc="solid density (osmium, the densest element: 22,590)")
    region: Optional[Tuple[Tuple[float, float, float], Tuple[float, float, float]]] = key(
        None, unit="m", doc="box the spheres are placed in",
        form="[[x, y, z], [x, y, z]], lower and upper corner inside the box", note="leave out: the whole box")
    positions: Optional[Tuple[Tuple[float, float, float], ...]] = key(
        None, unit="m", doc="centres of explicitly placed spheres", form="[[x, y, z], ...] inside the box",
        note="leave out to place particles.count")
    velocities: Optional[Tuple[Tuple[float, float, float], ...]] = key(
        None, unit="m/s", doc="initial velocities of explicitly placed spheres", form="[[vx, vy, vz], ...]",
        note="one per position")
    radii: Optional[Tuple[float, ...]] = key(None, unit="m", range=_POSITIVE,
                                             doc="radii of explicitly placed spheres", note="one per position")
    seed: int = key(0, doc="seed of the random placement")
    packing: str = key("random", choices=PACKINGS, doc="how count spheres are placed in region")
    solid_fraction: float = key(0.5, doc="solid fraction of the bcc and relaxed packings",
                                form=f"(0, {_num(BCC_MAX_SOLID_FRACTION)}] for bcc, "
                                     f"(0, {_num(RELAXED_MAX_SOLID_FRACTION)}] for relaxed")
    fixed: bool = key(False, doc="hold every particle in place (a fixed bed)")


@dataclass(frozen=True)
class ContactConfig:
    """Soft-sphere contacts.

    ``linear``: normal spring ``stiffness`` k_n, tangential spring ``tangential_ratio`` * k_n.
    ``hertz``: Hertz–Mindlin from ``youngs_modulus`` E and ``poisson`` nu. Both: viscous
    damping from the coefficient of ``restitution`` e, Coulomb ``friction`` coefficient. The DEM
    step must satisfy dt_dem <= t_c / ``dt_factor`` (t_c the contact time; for Hertz evaluated at
    ``impact_velocity``). ``skin`` is added to the neighbour-list cutoff 2 r_max; the list is
    rebuilt when a particle has moved skin/2.
    """

    model: str = key("linear", choices=CONTACT_MODELS, doc="contact law (formulas in cfddem_jax.dem)")
    stiffness: float = constant(1.0e4, unit="N/m", range=_POSITIVE, doc="normal spring k_n", note="linear model")
    tangential_ratio: float = constant(2.0 / 7.0, range=Range(0.0, 1.0), doc="tangential spring over k_n",
                                       note="linear model")
    youngs_modulus: float = constant(5.0e6, unit="Pa", range=_POSITIVE, doc="Young's modulus E", note="hertz model")
    poisson: float = constant(0.45, range=Range(-1.0, 0.5, lo_open=True, hi_open=True), doc="Poisson's ratio nu",
                              note="hertz model")
    restitution: float = constant(0.5, range=Range(0.0, 1.0, lo_open=True),
                                  doc="coefficient of restitution e (sets the damping)")
    friction: float = constant(0.5, range=Range(0.0, 10.0), doc="Coulomb friction between particles")
    wall_friction: float = constant(0.5, range=Range(0.0, 10.0), doc="Coulomb friction between particles and walls")
    dt_factor: float = key(20.0, range=Range(1.0, 1e6), doc="contact time over the largest DEM step",
                           note="DEM step <= contact time / dt_factor")
    impact_velocity: float = key(1.0, unit="m/s", range=_POSITIVE,
                                 doc="impact speed at which the Hertz contact time is evaluated")
    skin: Optional[float] = key(None, unit="m", range=_POSITIVE, doc="neighbour-list skin",
                                note="leave out for r_min / 2")


@dataclass(frozen=True)
class DragConfig:
    """Drag law and its constants (see :mod:`cfddem_jax.exchange`).

    Di Felice: chi = a - b exp(-(c - log10 Re)^2 / 2), C_D = (d + e / sqrt(Re))^2.
    ``slip``: ``superficial`` (Di Felice 1994: U = eps (u - v) in force and Re,
    the default) or ``interstitial`` (the reference paper: U = u - v).

    Each law reads its own constants only, named after it; phi = 1 - eps,
    Re = eps rho |u - v| d / mu, the published values (the law's defaults in
    :mod:`cfddem_jax.drag`, with formulas and references) as defaults. Beetstra et al. (2007):
    F / (3 pi mu d eps |u - v|) = beetstra_a phi / eps^2
    + eps^2 (1 + beetstra_b sqrt(phi)) + beetstra_c Re / (24 eps^2) (...).
    Koch & Hill (2001): F0 = koch_hill_a phi / eps^3 for phi >= 0.4,
    F3 = koch_hill_b + koch_hill_c phi + koch_hill_d / eps^5.
    Rong et al. (2013), Di Felice's form with superficial slip:
    chi = rong_a (1 + eps) - (rong_b - rong_c eps) eps^2 exp(-(rong_d - log10 Re)^2 / 2),
    C_D = (rong_e + rong_f / sqrt(Re))^2.
    """

    law: str = key("di_felice", choices=DRAG_LAWS, doc="drag law (formulas in cfddem_jax.drag)")
    slip: str = key(drag.DiFelice.slip, choices=SLIP_CONVENTIONS, doc="Di Felice's slip convention")
    a: float = constant(drag.DiFelice.a, range=_POSITIVE, doc="Di Felice's exponent chi at Re -> 0")
    # b >= 0: the dip of Di Felice's exponent (docs/calibration.md says why it is not let go negative).
    b: float = constant(drag.DiFelice.b, range=Range(0.0, 100.0), doc="depth of the dip of Di Felice's exponent")
    c: float = constant(drag.DiFelice.c, range=Range(-10.0, 10.0), doc="log10 Re at the centre of Di Felice's dip")
    d: float = constant(drag.DiFelice.d, range=_POSITIVE, doc="Di Felice's C_D at Re -> inf is d^2")
    e: float = constant(drag.DiFelice.e, range=_POSITIVE, doc="Di Felice's C_D viscous term e / sqrt(Re)")
    beetstra_a: float = constant(drag.Beetstra.beetstra_a, range=_POSITIVE,
                                 doc="Beetstra's dense Stokes term beetstra_a phi / eps^2")
    beetstra_b: float = constant(drag.Beetstra.beetstra_b, range=Range(0.0, 100.0),
                                 doc="Beetstra's dilute term eps^2 (1 + beetstra_b sqrt(phi))")
    beetstra_c: float = constant(drag.Beetstra.beetstra_c, range=Range(0.0, 100.0),
                                 doc="Beetstra's inertial term's coefficient")
    koch_hill_a: float = constant(drag.KochHill.koch_hill_a, range=_POSITIVE,
                                  doc="Koch & Hill's dense F0 = koch_hill_a phi / eps^3")
    koch_hill_b: float = constant(drag.KochHill.koch_hill_b, range=Range(0.0, 100.0),
                                  doc="Koch & Hill's F3, constant term")
    koch_hill_c: float = constant(drag.KochHill.koch_hill_c, range=Range(0.0, 100.0),
                                  doc="Koch & Hill's F3, term in phi")
    koch_hill_d: float = constant(drag.KochHill.koch_hill_d, range=Range(0.0, 100.0),
                                  doc="Koch & Hill's F3, term in 1 / eps^5")
    rong_a: float = constant(drag.Rong.rong_a, range=_POSITIVE, doc="Rong's exponent chi at Re -> 0 over 1 + eps")
    rong_b: float = constant(drag.Rong.rong_b, range=Range(0.0, 100.0), doc="Rong's dip depth, constant term")
    rong_c: float = constant(drag.Rong.rong_c, range=Range(0.0, 100.0), doc="Rong's dip depth, term in eps")
    rong_d: float = constant(drag.Rong.rong_d, range=Range(-10.0, 10.0), doc="log10 Re at the centre of Rong's dip")
    rong_e: float = constant(drag.Rong.rong_e, range=_POSITIVE, doc="Rong's C_D at Re -> inf is rong_e^2")
    rong_f: float = constant(drag.Rong.rong_f, range=_POSITIVE, doc="Rong's C_D viscous term rong_f / sqrt(Re)")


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

    two_way: bool = key(True, doc="particles act on the fluid (voidage and reaction force)")
    fluid_forces: bool = key(True, doc="fluid forces on the particles; false: a pure DEM run")
    substeps: int = key(50, range=Range(1, math.inf), doc="DEM steps per fluid step",
                        note="within the contact-time and drag limits")
    kernel: str = key("trilinear", choices=KERNELS, doc="particle-to-grid kernel")
    eps_floor: float = key(0.3, range=Range(0.0, 1.0, lo_open=True, hi_open=True), doc="lower clamp of the voidage")
    on_eps_floor: str = key("warn", choices=ON_EPS_FLOOR, doc="what reaching the voidage floor is")
    drag: str = key("explicit", choices=DRAG_COUPLINGS, doc="time integration of the drag in the DEM step")
    pressure_kick: bool = key(True, doc="give the particles the pressure increment's force after the fluid step")
    scheme: str = key("monolithic", choices=SCHEMES, doc="one jitted step, or fluid and DEM partitioned")
    formulation: str = key("A", choices=FORMULATIONS, doc="split of the pressure force between fluid and particles")


@dataclass(frozen=True)
class TimeConfig:
    """The fluid time step and the end time; the DEM step is ``dt / coupling.substeps``."""

    dt: float = key(2.0e-3, unit="s", range=_POSITIVE, doc="fluid time step",
                    note="within the viscous and inlet-CFL limits")
    t_end: float = key(1.0, unit="s", range=_POSITIVE, doc="end time")


@dataclass(frozen=True)
class OutputConfig:
    """The HDF5 output file and how often a frame is written to it."""

    path: str = key("cfddem-out.h5", doc="HDF5 output file", form="file path (.h5)")
    interval: float = key(0.05, unit="s", range=_POSITIVE, doc="time between frames")


@dataclass(frozen=True)
class Config:
    name: str = key("custom", doc="name of the run", form="text (a built-in case's name selects its summary)")
    domain: DomainConfig = field(default_factory=DomainConfig)
    fluid: FluidConfig = field(default_factory=FluidConfig)
    particles: ParticlesConfig = field(default_factory=ParticlesConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    drag: DragConfig = field(default_factory=DragConfig)
    coupling: CouplingConfig = field(default_factory=CouplingConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    gravity: Tuple[float, float, float] = constant((0.0, 0.0, -GRAVITY), unit="m/s^2", range=Range(-1e3, 1e3),
                                                   doc="gravitational acceleration")
    precision: str = key("float32", choices=PRECISIONS, doc="floating-point precision of the run")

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
# the schema, read from the declarations above


def schema(cls=Config, prefix: str = "") -> Dict[str, Key]:
    """Every dotted key of ``cls`` (sections recursed into) with its :class:`Key`, in field order."""
    out = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out.update(schema(tp, f"{prefix}{f.name}."))
            continue
        if "key" not in f.metadata:
            raise TypeError(f"{cls.__name__}.{f.name} is declared without config.key(...) (unit, range, doc)")
        k = f.metadata["key"]
        rng = dataclasses.replace(k.range, unit="" if k.unit == "-" else k.unit) if k.range else None
        out[prefix + f.name] = dataclasses.replace(k, name=prefix + f.name, type=tp, default=f.default, range=rng)
    return out


# The one table every per-key check and text reads (a test may swap an entry: all of them follow).
SCHEMA: Dict[str, Key] = schema()


class _Physical(Mapping):
    """``{key: Range}`` of the traced constants, read from ``SCHEMA`` on each use; ``gravity``, a
    triple whose components each have the range, maps to None."""

    def _table(self):
        return {k: (s.range if s.scalar else None) for k, s in SCHEMA.items() if s.traced}

    def __getitem__(self, key):
        return self._table()[key]

    def __iter__(self):
        return iter(self._table())

    def __len__(self):
        return len(self._table())


# The range of every physical constant (the traced params): ``validate``, ``with_params`` and the
# calibration's bounds.
PHYSICAL: Mapping = _Physical()


def check_physical(key: str, value) -> None:
    """Raise :class:`ConfigError` if the physical constant ``key`` is outside its range."""
    if key not in PHYSICAL:
        raise ConfigError(key, value, "not a physical constant; those are " + ", ".join(PHYSICAL))
    SCHEMA[key].check(value)


def physical_range(key: str) -> Range:
    """The range of the scalar physical constant ``key`` (a ConfigError naming the scalar keys otherwise)."""
    if PHYSICAL.get(key) is None:
        raise ConfigError(key, None, "not a scalar physical constant; those are " +
                          ", ".join(k for k, v in PHYSICAL.items() if v is not None))
    return PHYSICAL[key]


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


def _plain(value):
    """numpy's and JAX's scalars (np.float32(0.02), jnp.array(0.02)) as Python numbers, in tuples
    too: a configuration holds plain values (it is hashed, compared and written as JSON)."""
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    if isinstance(value, (np.generic, np.ndarray)) or (hasattr(value, "shape") and hasattr(value, "dtype")):
        try:
            return np.asarray(value).item() if np.ndim(value) == 0 else value
        except (TypeError, ValueError):
            return value
    return value


def _packing_after(cfg: Config, items) -> str:
    given = dict(items).get("particles.packing")
    return str(given).strip().strip("'\"") if given is not None else cfg.particles.packing


def with_updates(cfg: Config, updates) -> Config:
    """Apply ``{"fluid.mu": "0.1", ...}`` (strings are parsed) and validate.

    Values that are not strings are used as they are.
    """
    items = [(key, _plain(raw)) for key, raw in (updates.items() if isinstance(updates, dict) else updates)]
    sections = {}
    top = {}
    for key, raw in items:
        if not isinstance(key, str):
            raise ConfigError(repr(key), raw, "a key is a dotted name as text, e.g. 'fluid.mu'")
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
        if sec == "particles" and name == "count" and "particles.positions" not in dict(items) and \
                _packing_after(cfg, items) in ("bcc", "relaxed"):
            raise ConfigError(key, raw, f"not used by the {_packing_after(cfg, items)} packing, which fills "
                              f"particles.region at particles.solid_fraction: set those (or particles.packing = "
                              f"random)")
        if sec == "particles" and name == "radius" and cfg.particles.radius_range is not None:
            # An explicit radius means equal spheres.
            sub = dataclasses.replace(sub, radius_range=None)
        sections[sec] = dataclasses.replace(sub, **{name: value})
    new = dataclasses.replace(cfg, **top, **sections)
    validate(new)
    return new


# ---------------------------------------------------------------------------
# validation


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


def _check_cylinder(cfg: Config) -> None:
    """The rules of ``domain.shape = cylinder``: a diameter that fits the box, walls on the x and y
    faces, the trilinear kernel, and particles placed (or given) inside it."""
    d = cfg.domain
    if d.shape != "cylinder":
        if d.diameter is not None:
            raise ConfigError("domain.diameter", d.diameter, "needs domain.shape = cylinder (leave it out for a box)")
        return
    if d.diameter is None:
        raise ConfigError("domain.diameter", None, f"domain.shape = cylinder needs the cylinder's diameter: > 0 and at "
                          f"most the box's x and y sides ({d.size[0]:g} m, {d.size[1]:g} m)")
    if d.diameter > min(d.size[0], d.size[1]) * (1 + 1e-12):
        raise ConfigError("domain.diameter", d.diameter,
                          f"must be at most the box's x and y sides ({d.size[0]:g} m, {d.size[1]:g} m)")
    if not fluid.cylinder_cells(tuple(d.cells), tuple(float(h) for h in d.spacing), 0.5 * float(d.diameter)).any():
        raise ConfigError("domain.diameter", d.diameter, f"holds no cell centre of the {d.cells[0]} x {d.cells[1]} "
                          f"grid, so the cylinder would hold no fluid: widen it or refine domain.cells")
    for name in FACE_NAMES[:4]:
        if getattr(d, name) != "wall":
            raise ConfigError(f"domain.{name}", getattr(d, name), "must be wall around a cylinder (domain.shape = "
                              "cylinder: its x and y faces lie outside the column)")
    if cfg.coupling.kernel != "trilinear":
        raise ConfigError("coupling.kernel", cfg.coupling.kernel, "must be trilinear in a cylinder (its weights move "
                          "off the cells outside it; a centroid cell there would lose the particle)")
    p = cfg.particles
    if p.positions is None and p.packing == "rsa":
        raise ConfigError("particles.packing", p.packing, "must be random, bcc or relaxed in a cylinder (or give "
                          "particles.positions)")
    r_max = particle_radii_bounds(cfg)[1]
    if 2 * r_max >= d.diameter:
        raise ConfigError("particles.radius", r_max, f"diameter must be < the cylinder's diameter {d.diameter} m")
    for i, x in enumerate(p.positions or ()):
        if math.hypot(x[0] - 0.5 * d.size[0], x[1] - 0.5 * d.size[1]) > 0.5 * d.diameter:
            raise ConfigError("particles.positions", f"particle {i} at {tuple(x)}",
                              f"centres must lie inside the cylinder of diameter {d.diameter} m around the box's centre "
                              f"({0.5 * d.size[0]:g}, {0.5 * d.size[1]:g})")


def validate(cfg: Config) -> Config:
    """Check every field once; raise :class:`ConfigError` naming the first bad key.

    First each key against its declaration in ``SCHEMA`` (type, range, choices), then the rules
    that involve several keys."""
    for name, k in SCHEMA.items():
        k.check(get(cfg, name))

    d = cfg.domain
    for axis in range(3):
        lo, hi = d.face(axis, 0), d.face(axis, 1)
        if (lo == "periodic") != (hi == "periodic"):
            raise ConfigError(f"domain.{FACE_NAMES[2 * axis]}", lo,
                              f"periodic must be set on both faces of the axis (other face is {hi!r})")
    kinds = [getattr(d, n) for n in FACE_NAMES]
    if "inlet" in kinds and "outlet" not in kinds:
        raise ConfigError("domain.inlet_velocity", d.inlet_velocity,
                          "an inlet needs an outlet face somewhere to let the fluid out")
    if d.pressure_difference != 0.0 and not d.periodic[2]:
        raise ConfigError("domain.pressure_difference", d.pressure_difference,
                          "needs periodic z faces (domain.z_lo = domain.z_hi = periodic); use an inlet and an "
                          "outlet otherwise")

    p = cfg.particles
    if p.radius_range is not None and p.radius_range[1] < p.radius_range[0]:
        raise ConfigError("particles.radius_range", p.radius_range, "r_max must be >= r_min")
    r_min, r_max = particle_radii_bounds(cfg)
    if 2 * r_max >= min(d.size):
        raise ConfigError("particles.radius", r_max, f"diameter must be < the smallest box side {min(d.size)} m")
    if p.positions is not None:
        n = len(p.positions)
        for name in ("velocities", "radii"):
            arr = getattr(p, name)
            if arr is not None and len(arr) != n:
                raise ConfigError(f"particles.{name}", f"{len(arr)} entries", f"must have one entry per position ({n})")
        for name, unit in (("positions", "m"), ("velocities", "m/s")):
            for i, x in enumerate(getattr(p, name) or ()):
                if not (isinstance(x, (tuple, list)) and len(x) == 3 and all(_is_number(v) for v in x)):
                    raise ConfigError(f"particles.{name}", f"entry {i}: {x!r}", f"must be 3 finite numbers [x, y, z] "
                                      f"in {unit}")
        for i, x in enumerate(p.positions):
            for axis in range(3):
                if not (0.0 <= x[axis] <= d.size[axis]):
                    raise ConfigError("particles.positions", f"particle {i} at {tuple(x)}",
                                      f"must lie inside the domain [0, {d.size[axis]}] along axis {'xyz'[axis]}")
    if p.packing in ("bcc", "relaxed") and p.positions is None and p.radius_range is not None:
        raise ConfigError("particles.radius_range", p.radius_range,
                          f"the {p.packing} packing is of equal spheres of particles.radius: leave radius_range "
                          f"out, or use particles.packing = random or rsa")
    if p.positions is not None:
        _check_overlaps(cfg)
    _check_cylinder(cfg)
    if p.packing == "bcc":
        Range(0.0, BCC_MAX_SOLID_FRACTION, lo_open=True).check("particles.solid_fraction", p.solid_fraction)
    if p.packing == "relaxed":
        Range(0.0, RELAXED_MAX_SOLID_FRACTION, lo_open=True).check("particles.solid_fraction", p.solid_fraction)
    if p.region is not None:
        lo, hi = p.region
        for axis in range(3):
            if not (0.0 <= lo[axis] < hi[axis] <= d.size[axis]):
                raise ConfigError("particles.region", p.region,
                                  f"must satisfy 0 <= lo < hi <= {d.size[axis]} along axis {'xyz'[axis]}")

    k = cfg.coupling
    if k.scheme != "monolithic" and not (k.two_way and k.fluid_forces and not cfg.particles.fixed):
        raise ConfigError("coupling.scheme", k.scheme, "a partitioned run (coupling.scheme serial or parallel, "
                          "which --dem implies) couples moving particles both ways: needs coupling.two_way = true, "
                          "coupling.fluid_forces = true and particles.fixed = false (or scheme = monolithic)")

    if not cfg.output.path:
        raise ConfigError("output.path", cfg.output.path, "must be a file path")

    if cfg.precision == "float32":
        _check_float32(cfg)
    steps = cfg.time.t_end / cfg.time.dt
    if steps > MAX_STEPS:
        raise ConfigError("time.t_end", cfg.time.t_end, f"must be at most {MAX_STEPS:.0e} fluid steps of time.dt = "
                          f"{cfg.time.dt:g} s, i.e. <= {MAX_STEPS * cfg.time.dt:.6g} s (this is {steps:.3g} steps)")
    _check_cells(cfg)
    _check_time_steps(cfg)
    return cfg


def _check_float32(cfg: Config) -> None:
    """A traced constant that float32 cannot hold (1e-300 passes '> 0', and becomes 0 in the run)."""
    info = np.finfo(np.float32)
    tiny, huge = float(info.tiny), float(info.max)
    for key in PHYSICAL:
        value = get(cfg, key)
        for v in (value if isinstance(value, tuple) else (value,)):
            if v != 0 and not tiny <= abs(v) <= huge:
                raise ConfigError(key, value, f"float32 cannot hold it (|x| from {tiny:.3g} to {huge:.3g}); use "
                                  f"precision = float64")


def _check_overlaps(cfg: Config) -> None:
    """Given positions that overlap by more than ``MAX_OVERLAP`` of the smaller diameter would be
    thrown apart by their contact force (or, coincident, feel none): a typo or a wrong unit.
    Pairs are looked for in the 27 cells around each sphere's (cells of the largest diameter), so
    a column of 20,000 spheres is checked in well under a second."""
    p = cfg.particles
    x = np.asarray(p.positions, float).reshape(-1, 3)
    n = len(x)
    if n < 2:
        return
    r = np.asarray(p.radii, float) if p.radii is not None else np.full(n, p.radius)
    size = np.asarray(cfg.domain.size, float)
    periodic = np.asarray(cfg.domain.periodic)
    h = 2.0 * float(r.max())
    cells = np.maximum(np.floor(size / h).astype(int), 1)
    c = np.clip(np.floor(x / h).astype(int), 0, cells - 1)
    flat = (c[:, 0] * cells[1] + c[:, 1]) * cells[2] + c[:, 2]
    order = np.argsort(flat, kind="stable")
    sorted_cells = flat[order]
    worst, pair = 0.0, None
    for offset in np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3):
        nc = c + offset
        nc = np.where(periodic, nc % cells, nc)
        inside = np.all((nc >= 0) & (nc < cells), axis=1)
        key = (nc[:, 0] * cells[1] + nc[:, 1]) * cells[2] + nc[:, 2]
        lo = np.searchsorted(sorted_cells, key, "left")
        count = np.where(inside, np.searchsorted(sorted_cells, key, "right") - lo, 0)
        i = np.repeat(np.arange(n), count)
        j = order[np.repeat(lo - np.cumsum(count) + count, count) + np.arange(count.sum())]
        keep = j > i
        i, j = i[keep], j[keep]
        d = x[i] - x[j]
        d = np.where(periodic, d - size * np.round(d / size), d)
        share = (r[i] + r[j] - np.sqrt(np.sum(d * d, axis=1))) / (2.0 * np.minimum(r[i], r[j]))
        if share.size and share.max() > worst:
            k = int(np.argmax(share))
            worst, pair = float(share[k]), (int(i[k]), int(j[k]))
    if worst > MAX_OVERLAP:
        a, b = pair
        where = f"particles {a} and {b} at {tuple(float(v) for v in x[a])}, {tuple(float(v) for v in x[b])}"
        how = "coincide" if np.allclose(x[a], x[b]) else f"overlap by {worst:.0%} of the smaller diameter"
        raise ConfigError("particles.positions", where, f"{how}; at most {MAX_OVERLAP:.0%} is accepted (a "
                          f"settled packing's contacts overlap by about 1%)")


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


def _law(cls, cfg: Config, section: str, dtype):
    """``cls`` from the ``section.*`` keys its fields name: the traced ones as arrays of ``dtype``, the
    static ones (Di Felice's slip convention) as they are."""
    values = getattr(cfg, section)
    return cls(**{f.name: jnp.asarray(getattr(values, f.name), dtype) if SCHEMA[f"{section}.{f.name}"].traced
                  else getattr(values, f.name) for f in dataclasses.fields(cls)})


def drag_law(cfg: Config, dtype=jnp.float32):
    """The configured drag law with its constants (``drag.law``, ``drag.slip``, ``drag.a`` ...)."""
    return _law(drag.LAWS[cfg.drag.law], cfg, "drag", dtype)


def contact_law(cfg: Config, dtype=jnp.float32):
    """The configured contact law with its constants (``contact.model``, ``contact.stiffness`` ...)."""
    return _law(dem.LAWS[cfg.contact.model], cfg, "contact", dtype)
