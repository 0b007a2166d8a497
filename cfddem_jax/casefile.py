"""Case files: a configuration as TOML, every key with its unit and allowed values.

``cfddem show CASE`` prints :func:`to_toml` of a built-in case; ``cfddem run FILE.toml`` reads
one with :func:`read_toml` (the standard library's ``tomllib``; the ``tomli`` backport on Python
< 3.11). Unknown or misspelled keys are errors naming the key and its line. ``KEYS`` holds each
key's unit and allowed values, the one source for these comments and docs/config-reference.md.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
from typing import Dict, Tuple

from .config import (ADVECTION_SCHEMES, CONTACT_MODELS, DRAG_COUPLINGS, DRAG_LAWS, FACE_KINDS, FORMULATIONS, KERNELS,
                     PRECISIONS, PRECONDITIONERS, SCHEMES, SLIP_CONVENTIONS, Config, ConfigError, keys, with_updates)

_FACE = ("-", " | ".join(FACE_KINDS))
_NUMBER = "a number"

# key: (unit, allowed values); checked against config.validate by tests/test_casefile.py.
KEYS: Dict[str, Tuple[str, str]] = {
    "name": ("-", "text (a built-in case's name selects its summary)"),
    "domain.size": ("m", "3 numbers > 0"),
    "domain.cells": ("-", "3 integers >= 2, each cell at least a particle diameter wide"),
    "domain.x_lo": _FACE, "domain.x_hi": _FACE, "domain.y_lo": _FACE, "domain.y_hi": _FACE,
    "domain.z_lo": _FACE, "domain.z_hi": _FACE,
    "domain.inlet_velocity": ("m/s", "[-1000, 1000]"),
    "domain.outlet_pressure": ("Pa", "[-1e12, 1e12]"),
    "domain.pressure_difference": ("Pa", "[-1e12, 1e12]; needs periodic z faces"),
    "fluid.rho": ("kg/m^3", "> 0"),
    "fluid.mu": ("Pa s", "> 0"),
    "fluid.advection": ("-", " | ".join(ADVECTION_SCHEMES)),
    "fluid.cfl_max": ("-", "(0, 1]"),
    "fluid.cg_tol": ("-", "(0, 0.01]"),
    "fluid.cg_maxiter": ("-", "integer >= 1"),
    "fluid.preconditioner": ("-", " | ".join(PRECONDITIONERS)),
    "particles.count": ("-", "integer >= 0 (random, rsa packings)"),
    "particles.radius": ("m", "> 0, diameter < the smallest box side"),
    "particles.radius_range": ("m", "[r_min, r_max], 0 < r_min <= r_max; leave out for equal spheres"),
    "particles.rho": ("kg/m^3", "> 0"),
    "particles.region": ("m", "[[x, y, z], [x, y, z]], lower and upper corner inside the box; leave out: the box"),
    "particles.positions": ("m", "[[x, y, z], ...] inside the box; leave out to place particles.count"),
    "particles.velocities": ("m/s", "[[vx, vy, vz], ...], one per position"),
    "particles.radii": ("m", "[r, ...] > 0, one per position"),
    "particles.seed": ("-", "integer"),
    "particles.packing": ("-", "random | rsa | bcc | relaxed"),
    "particles.solid_fraction": ("-", "(0, 0.68] for bcc, (0, 0.6] for relaxed"),
    "particles.fixed": ("-", "true | false"),
    "contact.model": ("-", " | ".join(CONTACT_MODELS)),
    "contact.stiffness": ("N/m", "> 0 (linear)"),
    "contact.tangential_ratio": ("-", "[0, 1] (linear)"),
    "contact.youngs_modulus": ("Pa", "> 0 (hertz)"),
    "contact.poisson": ("-", "(-1, 0.5) (hertz)"),
    "contact.restitution": ("-", "(0, 1]"),
    "contact.friction": ("-", "[0, 10]"),
    "contact.wall_friction": ("-", "[0, 10]"),
    "contact.dt_factor": ("-", "[1, 1e6]: DEM step <= contact time / dt_factor"),
    "contact.impact_velocity": ("m/s", "> 0 (hertz contact time)"),
    "contact.skin": ("m", "> 0; leave out for r_min / 2"),
    "drag.law": ("-", " | ".join(DRAG_LAWS)),
    "drag.slip": ("-", " | ".join(SLIP_CONVENTIONS)),
    "drag.a": ("-", "> 0"), "drag.b": ("-", "[0, 100]"), "drag.c": ("-", "[-10, 10]"),
    "drag.d": ("-", "> 0"), "drag.e": ("-", "> 0"),
    "drag.beetstra_a": ("-", "> 0"), "drag.beetstra_b": ("-", "[0, 100]"), "drag.beetstra_c": ("-", "[0, 100]"),
    "drag.koch_hill_a": ("-", "> 0"), "drag.koch_hill_b": ("-", "[0, 100]"), "drag.koch_hill_c": ("-", "[0, 100]"),
    "drag.koch_hill_d": ("-", "[0, 100]"),
    "drag.rong_a": ("-", "> 0"), "drag.rong_b": ("-", "[0, 100]"), "drag.rong_c": ("-", "[0, 100]"),
    "drag.rong_d": ("-", "[-10, 10]"), "drag.rong_e": ("-", "> 0"), "drag.rong_f": ("-", "> 0"),
    "coupling.two_way": ("-", "true | false"),
    "coupling.fluid_forces": ("-", "true | false"),
    "coupling.substeps": ("-", "integer >= 1, within the contact-time and drag limits"),
    "coupling.kernel": ("-", " | ".join(KERNELS)),
    "coupling.eps_floor": ("-", "(0, 1)"),
    "coupling.on_eps_floor": ("-", "warn | error"),
    "coupling.drag": ("-", " | ".join(DRAG_COUPLINGS)),
    "coupling.pressure_kick": ("-", "true | false"),
    "coupling.scheme": ("-", " | ".join(SCHEMES)),
    "coupling.formulation": ("-", " | ".join(FORMULATIONS)),
    "time.dt": ("s", "> 0, within the viscous and inlet-CFL limits"),
    "time.t_end": ("s", "> 0"),
    "output.path": ("-", "file path (.h5)"),
    "output.interval": ("s", "> 0"),
    "gravity": ("m/s^2", "3 numbers in [-1000, 1000]"),
    "precision": ("-", " | ".join(PRECISIONS)),
}


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _line(name: str, key: str, value) -> str:
    unit, allowed = KEYS[key]
    note = f"# {unit}: {allowed}" if unit != "-" else f"# {allowed}"
    if value is None:
        return f"# {name} =  {note} (not set)"
    return f"{name} = {_toml_value(value)}  {note}"


def to_toml(cfg: Config) -> str:
    """``cfg`` as a case file: every key, with its unit and allowed values as comments; keys that
    are not set (None) are commented out."""
    out = [f"# cfddem case file ({cfg.name}): cfddem run FILE.toml [--set KEY=VALUE ...]", "# SI units.", ""]
    sections = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            sections.append(f.name)
        else:
            out.append(_line(f.name, f.name, value))
    for sec in sections:
        out += ["", f"[{sec}]"]
        section = getattr(cfg, sec)
        out += [_line(g.name, f"{sec}.{g.name}", getattr(section, g.name)) for g in dataclasses.fields(section)]
    return "\n".join(out) + "\n"


def _tuples(value):
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def _line_of(text: str, section: str, name: str) -> int:
    """The line number of ``name = ...`` inside ``[section]`` ('' for the top level), else 0."""
    current = ""
    for number, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        header = re.match(r"^\[\s*([^\]]+?)\s*\]", stripped)
        if header:
            current = header.group(1)
        elif current == section and re.match(rf"^{re.escape(name)}\s*=", stripped):
            return number
    return 0


class CaseFileError(ConfigError):
    """A case file that cannot be read at all; the message is ``FILE: what is wrong``."""

    def __init__(self, path: str, problem: str):
        ValueError.__init__(self, f"{path}: {problem}")
        self.key, self.value, self.allowed = path, None, problem


def read_toml(path) -> Config:
    """The validated configuration of a case file; keys it leaves out keep ``Config()``'s defaults.

    Raises ConfigError for an unknown key (naming the file, line and key), a malformed file or a
    value out of range (naming the key).
    """
    try:
        import tomllib
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib

    path = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
        text = raw.decode("utf-8")
        data = tomllib.loads(text)
    except OSError as err:
        raise CaseFileError(path, f"cannot read the case file: {err.strerror}") from None
    except UnicodeDecodeError:
        raise CaseFileError(path, "not a text file (a TOML case file was expected)") from None
    except tomllib.TOMLDecodeError as err:
        raise CaseFileError(path, f"not valid TOML: {err}") from None
    known = set(keys())
    updates = {}
    for name, value in data.items():
        if isinstance(value, dict):
            for sub, v in value.items():
                key = f"{name}.{sub}"
                if key not in known:
                    line = _line_of(text, name, sub)
                    raise ConfigError(f"{path}, line {line}: {key}", v, "unknown key; known keys in this section: "
                                      + ", ".join(k for k in keys() if k.startswith(name + ".")) if any(
                                          k.startswith(name + ".") for k in known) else "unknown section")
                updates[key] = _tuples(v)
        elif name in known:
            updates[name] = _tuples(value)
        else:
            raise ConfigError(f"{path}, line {_line_of(text, '', name)}: {name}", value, "unknown key")
    return with_updates(Config(), updates)


def reference_markdown() -> str:
    """The configuration reference (docs/config-reference.md), generated from these dataclasses."""
    def row(key, value):
        unit, allowed = KEYS[key]
        allowed = allowed.replace("|", r"\|")  # a bare | would split the table's cell
        return f"| `{key}` | `{value!r}` | {unit} | {allowed} |"

    lines = ["# Configuration reference", "",
             "Generated from `cfddem_jax/config.py` by `cfddem reference > docs/config-reference.md`;",
             "a test fails when this file and the dataclasses disagree. Every key can be set with",
             "`cfddem run --set KEY=VALUE`, `cfddem_jax.with_updates(cfg, {KEY: VALUE})` or in a case file",
             "(`cfddem show CASE > my.toml`, then `cfddem run my.toml`). SI units.", ""]
    cfg = Config()
    top = [f for f in dataclasses.fields(cfg) if not dataclasses.is_dataclass(getattr(cfg, f.name))]
    head = ["| key | default | unit | allowed |", "| --- | --- | --- | --- |"]
    lines += ["## Top level", "", *head]
    lines += [row(f.name, getattr(cfg, f.name)) for f in top]
    for f in dataclasses.fields(cfg):
        section = getattr(cfg, f.name)
        if not dataclasses.is_dataclass(section):
            continue
        doc = inspect.cleandoc(type(section).__doc__ or "")
        lines += ["", f"## `{f.name}`", "", doc, "", *head]
        lines += [row(f"{f.name}.{g.name}", getattr(section, g.name)) for g in dataclasses.fields(section)]
    lines += ["", "Allowed values: boundary faces " + ", ".join(FACE_KINDS) + "; drag laws " + ", ".join(DRAG_LAWS)
              + "; slip conventions " + ", ".join(SLIP_CONVENTIONS) + "; contact models " + ", ".join(CONTACT_MODELS)
              + "; kernels " + ", ".join(KERNELS) + "; advection " + ", ".join(ADVECTION_SCHEMES)
              + "; pressure preconditioners " + ", ".join(PRECONDITIONERS)
              + "; precision " + ", ".join(PRECISIONS) + ".", ""]
    return "\n".join(lines)
