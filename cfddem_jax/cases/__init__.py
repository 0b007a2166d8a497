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


# ---------------------------------------------------------------------------
# hindered settling (the reference paper's case 4)


def _hindered_settling() -> Config:
    # 1 x 1 x 2 m closed box, mu = 1 Pa s, rho_p = 2500, r = 3 cm (u_t0 = 0.83 m/s, Re = 50 with the
    # Di Felice C_D). Cells of 10 cm (3.3 r) keep the kernel's voidage smooth at the particle scale.
    return Config(
        name="hindered-settling",
        domain=DomainConfig(size=(1.0, 1.0, 2.0), cells=(10, 10, 20)),
        fluid=FluidConfig(rho=1000.0, mu=1.0),
        particles=ParticlesConfig(count=3000, radius=0.03, rho=2500.0, seed=2),
        contact=ContactConfig(model="linear", stiffness=1.0e5, restitution=0.3, friction=0.3),
        coupling=CouplingConfig(two_way=True, substeps=60),
        time=TimeConfig(dt=1.0e-2, t_end=1.0),
        output=OutputConfig(interval=0.05),
    )


def hindered_settling_measurement(cfg: Config, frames) -> dict:
    """Mean settling speed of the suspension's uniform zone, between the bed and the top front.

    Particles start spread over the box up to a height H0 (the highest centre in the frames).
    In each frame the top front z_top is the suspension's 95th height percentile, and the
    uniform zone is 0.3 H0 < z < z_top - 0.1 H0 (the bed grows from the floor far more slowly
    than the front descends). Frames count once the acceleration is over
    (t >= 2.5 u_t0 / g', g' = g (1 - rho_f / rho_p)) and while the zone is at least 0.1 H0
    thick. The voidage is the fluid's eps averaged over the zone's cells in the same frames.
    """
    from ..exchange import terminal_velocity

    z = np.asarray(frames.position)[:, :, 2]
    vz = np.asarray(frames.velocity)[:, :, 2]
    t = np.asarray(frames.time)
    eps = np.asarray(frames.eps)
    h0 = float(z.max())  # the initial top (frames from rollout start after the first chunk)
    u0 = terminal_velocity(cfg)
    g = abs(cfg.gravity[2]) * (1.0 - cfg.fluid.rho / cfg.particles.rho)
    lower = 0.3 * h0
    upper = np.percentile(z, 95, axis=1) - 0.1 * h0
    use = (t >= 2.5 * u0 / g) & (upper - lower >= 0.1 * h0)
    nz = cfg.domain.cells[2]
    zc = (np.arange(nz) + 0.5) * cfg.domain.size[2] / nz
    speeds, voids = [], []
    for k in np.nonzero(use)[0]:
        zone = (z[k] > lower) & (z[k] < upper[k])
        cells = (zc > lower) & (zc < upper[k])
        if zone.any() and cells.any():
            speeds.append(-vz[k][zone].mean())
            voids.append(eps[k][:, :, cells].mean())
    if not speeds:
        return {"settling_velocity": float("nan"), "voidage": float("nan"), "measurement_frames": 0}
    return {"settling_velocity": float(np.mean(speeds)), "voidage": float(np.mean(voids)),
            "measurement_frames": len(speeds),
            "measurement_window": [float(t[use][0]), float(t[use][-1])]}


def _hindered_settling_summary(cfg: Config, final, frames) -> dict:
    from ..exchange import settling_velocity, terminal_velocity

    out = hindered_settling_measurement(cfg, frames)
    u0 = terminal_velocity(cfg)
    out["terminal_velocity_single"] = u0
    out["reynolds"] = 2.0 * cfg.fluid.rho * cfg.particles.radius * u0 / cfg.fluid.mu
    if np.isfinite(out["voidage"]):
        # What the model itself predicts for a uniform suspension at the measured voidage.
        out["force_balance_settling_velocity"] = settling_velocity(cfg, out["voidage"])
    return out


register(Case("hindered-settling", "spheres (r = 3 cm) settling in a 1 x 1 x 2 m box of viscous fluid (mu = 1 Pa s), "
              "Re about 50; --set particles.count=N sets the voidage", _hindered_settling,
              _hindered_settling_summary))
