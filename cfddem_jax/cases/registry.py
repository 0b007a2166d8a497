"""The registry of built-in cases: ``get(name)`` gives a validated :class:`~cfddem_jax.config.Config`.

Each case also has a summary (what ``cfddem run CASE --json`` prints), built
from the final state and the saved frames; the keys every case reports are :func:`common_summary`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict

import numpy as np

from ..config import Config, ConfigError, parse_value, validate


@dataclass(frozen=True)
class Case:
    """A built-in case. ``parameters`` (defaults) are the case's own knobs, set as
    ``NAMESPACE.KEY`` (e.g. ``packed_bed.voidage``) and passed to ``build``."""

    name: str
    description: str
    build: Callable[..., Config]
    summary: Callable
    namespace: str = ""
    parameters: tuple = ()


_CASES: Dict[str, Case] = {}
DEFAULT = "small-cloud"


# The unit of every summary key a case or the command reports ("-": a number without one, "": text).
SUMMARY_UNITS = {
    "case": "", "particles": "-", "time": "s", "fluid_steps": "-", "dem_substeps_per_fluid_step": "-",
    "final_fall_velocity": "m/s", "final_velocity_x": "m/s", "max_fluid_speed": "m/s", "eps_min": "-",
    "eps_floor_hits": "cell-steps", "max_cfl": "-",
    "cloud_centre_height": "m", "cloud_drop": "m", "cloud_mean_velocity": "m/s", "class_mean_velocity": "m/s",
    "class_count": "-", "class_spread": "-", "measured_over": "s",
    "terminal_velocity": "m/s", "reynolds": "-", "analytic_terminal_velocity": "m/s", "relative_error": "-",
    "reached_floor": "-",
    "settling_velocity": "m/s", "voidage": "-", "measurement_frames": "-", "measurement_window": "s",
    "terminal_velocity_single": "m/s", "force_balance_settling_velocity": "m/s", "count": "-",
    "pressure_drop": "Pa", "bed_length": "m", "superficial_velocity": "m/s", "ergun_pressure_drop": "Pa",
    "kozeny_carman_pressure_drop": "Pa", "ratio_to_ergun": "-", "particles_in_bed": "-", "packing": "",
    "solid_fraction": "-", "ergun_layered_pressure_drop": "Pa", "entry_length": "m", "exit_length": "m",
    "velocity_ratio": "-", "pressure_drop_std": "Pa", "bed_weight_pressure": "Pa", "pressure_drop_ratio": "-",
    "bed_height": "m", "interior_pressure_gradient": "Pa/m", "interior_voidage": "-",
    "ergun_interior_pressure_gradient": "Pa/m", "interior_weight_gradient": "Pa/m", "interior_cells": "-",
    "wen_yu_minimum_fluidization_velocity": "m/s", "ergun_minimum_fluidization_velocity": "m/s",
    "terminal_reynolds": "-", "richardson_zaki_n": "-", "richardson_zaki_voidage": "-",
    "force_balance_voidage": "-", "diameter": "m", "particle_density": "kg/m^3", "fluid_density": "kg/m^3",
    "viscosity": "Pa s", "freeboard_clear": "-", "inlet_wall_load_fraction": "-", "max_overlap": "-",
    # what cfddem run adds
    "wall_time_s": "s", "scheme": "", "dem": "", "fluid_s": "s", "dem_wait_s": "s", "exchange_s": "s",
    "output": "", "frames": "-",
}


def unit(key: str) -> str:
    """The unit of summary key ``key`` ('' for a number without one or text)."""
    u = SUMMARY_UNITS[key]
    return "" if u == "-" else u


def register(case: Case) -> Case:
    _CASES[case.name] = case
    return case


def names():
    return list(_CASES)


def describe(name: str) -> str:
    return _case(name).description


def cases_of_namespace(namespace: str):
    """The names of the cases whose own parameters are ``NAMESPACE.KEY`` (two cases may share one)."""
    return [c.name for c in _CASES.values() if c.namespace and c.namespace == namespace]


def parameters(name: str) -> Dict[str, object]:
    """The case's own parameters with their defaults (``{}`` for a case without any)."""
    return dict(_case(name).parameters)


def namespace(name: str) -> str:
    return _case(name).namespace


def _case(name: str) -> Case:
    if name not in _CASES:
        raise ConfigError("case", name, "unknown case; built-in cases: " + ", ".join(_CASES))
    return _CASES[name]


def get(name: str = DEFAULT, params: dict | None = None) -> Config:
    """The validated configuration of a built-in case; ``params`` sets the case's own parameters."""
    case = _case(name)
    values = dict(case.parameters)
    for key, value in (params or {}).items():
        if key not in values:
            known = ", ".join(f"{case.namespace}.{k}" for k in values) or "none"
            raise ConfigError(f"{case.namespace or name}.{key}", value, f"unknown case parameter; known: {known}")
        values[key] = value
    return validate(case.build(**values))


def split_parameters(name: str, updates):
    """Split ``[(key, value)]`` into the case's own parameters (by its namespace) and config keys."""
    case = _case(name)
    defaults = dict(case.parameters)
    params, rest = {}, []
    for key, value in updates:
        prefix, _, field = key.partition(".")
        if case.namespace and prefix == case.namespace:
            if field not in defaults:
                raise ConfigError(key, value, "unknown case parameter; known: "
                                  + ", ".join(f"{case.namespace}.{k}" for k in defaults))
            params[field] = parse_value(key, value, defaults[field]) if isinstance(value, str) else value
        else:
            rest.append((key, value))
    return params, rest


def summarize(cfg: Config, final, frames) -> dict:
    """The case's summary (a JSON-ready dict)."""
    base = common_summary(cfg, final, frames)
    case = _CASES.get(cfg.name)
    if case is not None and case.summary is not None:
        base.update(case.summary(cfg, final, frames))
    return base


def common_summary(cfg: Config, final, frames) -> dict:
    d = final.diagnostics
    vel = np.asarray(final.particles.velocity)
    eps = np.asarray(final.fluid.eps)
    return {
        "case": cfg.name,
        "particles": int(vel.shape[0]),
        "time": float(final.time),
        "fluid_steps": int(round(float(final.time) / cfg.time.dt)),
        "dem_substeps_per_fluid_step": cfg.coupling.substeps,
        "final_fall_velocity": float(-vel[:, 2].mean()) if len(vel) else 0.0,
        "final_velocity_x": float(vel[:, 0].mean()) if len(vel) else 0.0,
        "max_fluid_speed": float(max(np.abs(np.asarray(u)).max() for u in final.fluid.u)),
        "eps_min": float(eps.min()),
        "eps_floor_hits": int(d.eps_clamped),
        "max_cfl": float(d.max_cfl),
    }
