"""Ready-made cases: ``get(name)`` gives a validated :class:`~cfddem_jax.config.Config`.

Each case also has a summary (what ``cfddem run CASE --json`` prints), built
from the final state and the saved frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict

import numpy as np

from ..config import (Config, ContactConfig, CouplingConfig, DomainConfig, DragConfig, FluidConfig,
                      OutputConfig, ParticlesConfig, TimeConfig, validate)


@dataclass(frozen=True)
class Case:
    name: str
    description: str
    build: Callable[[], Config]
    summary: Callable


_CASES: Dict[str, Case] = {}
DEFAULT = "cloud"


def register(case: Case) -> Case:
    _CASES[case.name] = case
    return case


def names():
    return list(_CASES)


def describe(name: str) -> str:
    return _case(name).description


def _case(name: str) -> Case:
    if name not in _CASES:
        from ..config import ConfigError

        raise ConfigError("case", name, "unknown case; built-in cases: " + ", ".join(_CASES))
    return _CASES[name]


def get(name: str = DEFAULT) -> Config:
    """The validated configuration of a built-in case."""
    return validate(_case(name).build())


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
        "mean_settling_velocity": float(-vel[:, 2].mean()) if len(vel) else 0.0,
        "max_fluid_speed": float(max(np.abs(np.asarray(u)).max() for u in final.fluid.u)),
        "eps_min": float(eps.min()),
        "eps_floor_hits": int(d.eps_clamped),
        "max_cfl": float(d.max_cfl),
    }


# ---------------------------------------------------------------------------
# cloud: the default case


def _cloud() -> Config:
    return Config(
        name="cloud",
        domain=DomainConfig(size=(0.4, 0.4, 0.8), cells=(8, 8, 16)),
        fluid=FluidConfig(rho=1000.0, mu=1.0e-3),
        particles=ParticlesConfig(count=150, radius_range=(0.005, 0.010), rho=2500.0,
                                  region=((0.12, 0.12, 0.52), (0.28, 0.28, 0.68)), seed=1),
        contact=ContactConfig(model="linear", stiffness=1.0e4, restitution=0.5, friction=0.5),
        drag=DragConfig(),
        coupling=CouplingConfig(two_way=True, substeps=50),
        time=TimeConfig(dt=2.0e-3, t_end=1.0),
        output=OutputConfig(interval=0.05),
    )


def _cloud_summary(cfg: Config, final, frames) -> dict:
    z = np.asarray(frames.position)[:, :, 2]
    t = np.asarray(frames.time)
    centre = z.mean(axis=1)
    return {
        "cloud_centre_height": float(centre[-1]),
        "cloud_drop": float(centre[0] - centre[-1]) if len(centre) > 1 else 0.0,
        "cloud_mean_velocity": float((centre[0] - centre[-1]) / (t[-1] - t[0])) if len(t) > 1 else 0.0,
    }


register(Case("cloud", "a 0.16 m cloud of 150 glass spheres (r 5-10 mm) settling in water, two-way coupled "
              "(the default)", _cloud, _cloud_summary))


# ---------------------------------------------------------------------------
# single sphere settling in still fluid


def _single_sphere() -> Config:
    # r = 1 mm in cells of 4 cm (dx = 40 r): the unresolved regime, where the sphere barely
    # changes the cell's voidage and the fluid it displaces spreads over the whole cross-section.
    # mu = 0.0185 Pa s puts Re near 10 for the Di Felice C_D.
    return Config(
        name="single-sphere",
        domain=DomainConfig(size=(0.08, 0.08, 0.32), cells=(2, 2, 8)),
        fluid=FluidConfig(rho=1000.0, mu=0.0185),
        particles=ParticlesConfig(count=1, radius=0.001, rho=2500.0, positions=((0.04, 0.04, 0.30),)),
        contact=ContactConfig(model="linear", stiffness=10.0, restitution=0.5),
        coupling=CouplingConfig(two_way=True, substeps=50),
        time=TimeConfig(dt=5.0e-3, t_end=0.4),
        output=OutputConfig(interval=0.02),
    )


def _single_sphere_summary(cfg: Config, final, frames) -> dict:
    from ..exchange import terminal_velocity

    v = np.asarray(final.particles.velocity)[0]
    speed = float(np.linalg.norm(v))
    analytic = terminal_velocity(cfg)
    r = float(np.asarray(final.particles.radius)[0])
    z = float(np.asarray(final.particles.position)[0, 2])
    return {
        "terminal_velocity": speed,
        "reynolds": 2.0 * cfg.fluid.rho * r * speed / cfg.fluid.mu,
        "analytic_terminal_velocity": analytic,
        "relative_error": abs(speed - analytic) / analytic,
        "reached_floor": bool(z < 2.0 * r),
    }


register(Case("single-sphere", "one glass sphere (r = 1 mm) released from rest in still fluid, Re about 10",
              _single_sphere, _single_sphere_summary))
