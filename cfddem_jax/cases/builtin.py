"""The built-in cases other than the fluidized bed: clouds, a single sphere, hindered settling and
packed beds (the reference paper's cases 2-5), each registered with its summary.

Units: SI throughout (m, s, kg, Pa).
"""

from __future__ import annotations

import numpy as np

from ..config import (RELAXED_MAX_SOLID_FRACTION, Config, ConfigError, ContactConfig, CouplingConfig, DomainConfig,
                      DragConfig, FluidConfig, OutputConfig, ParticlesConfig, TimeConfig)
from ..correlations import ergun_pressure_gradient, kozeny_carman_pressure_gradient
from ..dem import bcc_lattice_constant
from ..drag import sphere_volume
from ..fluid import face_voidage
from ..simulation import layout, settling_velocity, terminal_velocity
from .registry import Case, register

# ---------------------------------------------------------------------------
# small-cloud: the default case


def _water_cloud(name, domain, particles, t_end=1.0) -> Config:
    """Glass spheres released as a cloud in water: linear contacts, two-way coupled, ``t_end`` s."""
    return Config(
        name=name, domain=domain, particles=particles,
        fluid=FluidConfig(rho=1000.0, mu=1.0e-3),
        contact=ContactConfig(model="linear", stiffness=1.0e4, restitution=0.5, friction=0.5),
        coupling=CouplingConfig(two_way=True, substeps=50),
        time=TimeConfig(dt=2.0e-3, t_end=t_end),
        output=OutputConfig(interval=0.05),
    )


def _small_cloud() -> Config:
    # 0.5 s: the run (and its plot's last frame) ends with the cloud in mid-fall, about 0.3 m above
    # the floor; at 1 s every sphere lies on it.
    return _water_cloud(
        "small-cloud", DomainConfig(size=(0.4, 0.4, 0.8), cells=(8, 8, 16)),
        ParticlesConfig(count=150, radius_range=(0.005, 0.010), rho=2500.0,
                        region=((0.12, 0.12, 0.52), (0.28, 0.28, 0.68)), seed=1), t_end=0.5)


def _cloud_summary(cfg: Config, final, frames) -> dict:
    z = np.asarray(frames.position)[:, :, 2]
    t = np.asarray(frames.time)
    centre = z.mean(axis=1)
    return {
        "cloud_centre_height": float(centre[-1]),
        "cloud_drop": float(centre[0] - centre[-1]) if len(centre) > 1 else 0.0,
        "cloud_mean_velocity": float((centre[0] - centre[-1]) / (t[-1] - t[0])) if len(t) > 1 else 0.0,
    }


register(Case("small-cloud", "a 0.16 m cloud of 150 glass spheres (r 5-10 mm) settling in water, two-way "
              "coupled (about half a minute)", _small_cloud, _cloud_summary))


# ---------------------------------------------------------------------------
# cloud: the reference paper's case 5

SIZE_CLASSES = {"A": (0.0, 0.010), "B": (0.010, 0.015), "C": (0.015, 0.020), "D": (0.020, float("inf"))}  # radius, m


def _paper_cloud() -> Config:
    # About 1200 glass spheres, r uniform in 5-25 mm, packed by random sequential addition
    # into a 0.4 m cube at the top centre of a 1 x 1 x 2 m box of water (solid fraction ~0.39).
    return _water_cloud(
        "cloud", DomainConfig(size=(1.0, 1.0, 2.0), cells=(10, 10, 20)),
        ParticlesConfig(count=1200, radius_range=(0.005, 0.025), rho=2500.0, packing="rsa",
                        region=((0.3, 0.3, 1.55), (0.7, 0.7, 1.95)), seed=1))


def _paper_cloud_summary(cfg: Config, final, frames) -> dict:
    """Mean settling speed per size class between the first frame and the one nearest t = 1 s."""
    z = np.asarray(frames.position)[:, :, 2]
    t = np.asarray(frames.time)
    r = np.asarray(final.particles.radius)
    k = int(np.argmin(np.abs(t - 1.0)))
    speed = (z[0] - z[k]) / (t[k] - t[0]) if k > 0 else np.zeros(len(r))
    classes = {c: (r >= lo) & (r < hi) for c, (lo, hi) in SIZE_CLASSES.items()}
    means = {c: float(speed[m].mean()) if m.any() else float("nan") for c, m in classes.items()}
    finite = [v for v in means.values() if np.isfinite(v)]
    return {
        "class_mean_velocity": means,
        "class_count": {c: int(m.sum()) for c, m in classes.items()},
        "class_spread": (max(finite) - min(finite)) / float(np.mean(finite)) if finite else float("nan"),
        "measured_over": [float(t[0]), float(t[k])],
    }


register(Case("cloud", "about 1200 glass spheres (r 5-25 mm) released as a 0.4 m cube in a 1 x 1 x 2 m box of water; "
              "--set coupling.two_way=false for the uncoupled run", _paper_cloud, _paper_cloud_summary))


# ---------------------------------------------------------------------------
# single sphere settling in still fluid


def _single_sphere() -> Config:
    # r = 1 mm in cells of 4 cm (dx = 40 r): the unresolved regime, where the sphere barely
    # changes the cell's voidage and the fluid it displaces spreads over the whole cross-section.
    # mu = 0.0185 Pa s puts Re near 10 for the Di Felice C_D. One sphere never takes its cells below
    # eps = 0.99: a voidage floor of 0.9 keeps the explicit drag bound (taken at the floor) that of a
    # dilute sphere.
    return Config(
        name="single-sphere",
        domain=DomainConfig(size=(0.08, 0.08, 0.32), cells=(2, 2, 8)),
        fluid=FluidConfig(rho=1000.0, mu=0.0185),
        particles=ParticlesConfig(count=1, radius=0.001, rho=2500.0, positions=((0.04, 0.04, 0.30),)),
        contact=ContactConfig(model="linear", stiffness=10.0, restitution=0.5),
        coupling=CouplingConfig(two_way=True, substeps=50, eps_floor=0.9),
        time=TimeConfig(dt=5.0e-3, t_end=0.4),
        output=OutputConfig(interval=0.02),
    )


def _single_sphere_summary(cfg: Config, final, frames) -> dict:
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
    # Di Felice C_D). Cells of 20 cm (3.3 d): with 10 cm cells (1.7 d) each sphere's own drag
    # reaction, deposited in its cell and read back, cut its slip and the dense suspensions settled
    # up to 11% faster than the force balance (n 0.24 below it); at 20 cm the excess is 3%.
    return Config(
        name="hindered-settling",
        domain=DomainConfig(size=(1.0, 1.0, 2.0), cells=(5, 5, 10)),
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


# ---------------------------------------------------------------------------
# packed beds (the reference paper's cases 2 and 3)

BED_DIAMETER = 2.5e-3  # m
CELL_LATTICE_UNITS = 3  # BCC cube sides per cell: an aligned lattice gives each cell the same voidage


def _bed_geometry(voidage, packing, target_xy, target_z):
    """Cell size and whole-cell counts close to the target lengths (m, -, -).

    A BCC lattice gets cells of 3 lattice constants (every cell then has the same voidage); a
    random packing cells of 1 cm (4 diameters, the unresolved regime's usual minimum).
    """
    cell = CELL_LATTICE_UNITS * bcc_lattice_constant(BED_DIAMETER / 2, 1.0 - voidage) if packing == "bcc" else 0.01
    return cell, max(2, round(target_xy / cell)), max(2, round(target_z / cell))


def _check_bed(voidage, packing, lo=0.32, hi=0.9):
    if packing not in ("relaxed", "bcc"):
        raise ConfigError("packed_bed.packing", packing, "must be one of relaxed (random packing), bcc (lattice)")
    if packing == "relaxed":
        lo = max(lo, 1.0 - RELAXED_MAX_SOLID_FRACTION)
    if not isinstance(voidage, (int, float)) or not lo <= voidage <= hi:
        extra = "; a random packing of equal spheres is no denser than this, use packed_bed.packing=bcc" \
            if packing == "relaxed" and isinstance(voidage, (int, float)) and voidage < lo else ""
        raise ConfigError("packed_bed.voidage", voidage, f"must be in [{lo:g}, {hi:g}]{extra}")


def _fixed_bed(name, voidage, packing, domain, region=None, kernel="trilinear") -> Config:
    """A fixed bed of 2.5 mm spheres in water with Gidaspow drag, no gravity (flow is driven)."""
    return Config(
        name=name, domain=domain,
        fluid=FluidConfig(rho=1000.0, mu=1.0e-3),
        particles=ParticlesConfig(radius=BED_DIAMETER / 2, rho=2500.0, packing=packing, solid_fraction=1.0 - voidage,
                                  fixed=True, region=region, seed=1),
        drag=DragConfig(law="gidaspow"),
        coupling=CouplingConfig(substeps=1, kernel=kernel, eps_floor=0.2),
        time=TimeConfig(dt=1.0e-3, t_end=0.5),
        output=OutputConfig(interval=0.05),
        gravity=(0.0, 0.0, 0.0),
    )


def _packed_bed(pressure_difference=1.5, voidage=0.524, packing="relaxed") -> Config:
    # A 0.05 x 0.05 x 0.1 m bed of d = 2.5 mm spheres (solid fraction 0.476), periodic on all
    # faces so the bed has no ends: the pressure difference is imposed over its length.
    _check_bed(voidage, packing)
    cell, nxy, nz = _bed_geometry(voidage, packing, 0.05, 0.1)
    faces = {f: "periodic" for f in ("x_lo", "x_hi", "y_lo", "y_hi", "z_lo", "z_hi")}
    domain = DomainConfig(size=(nxy * cell, nxy * cell, nz * cell), cells=(nxy, nxy, nz),
                          pressure_difference=float(pressure_difference), **faces)
    return _fixed_bed("packed-bed", voidage, packing, domain)


def _bed_summary(cfg: Config, final, bed_cells, pressure_drop) -> dict:
    """Ergun and Kozeny–Carman beside the measured flow through the cells ``bed_cells`` (z slice)."""
    lay = layout(cfg)
    eps = np.asarray(final.fluid.eps)
    eps_f = face_voidage(lay, final.fluid.eps)
    superficial = float(np.mean(np.asarray(eps_f[2]) * np.asarray(final.fluid.u[2])))
    voidage = float(eps[:, :, bed_cells].mean())
    length = (bed_cells.stop - bed_cells.start) * cfg.domain.spacing[2]
    d, rho, mu = 2.0 * cfg.particles.radius, cfg.fluid.rho, cfg.fluid.mu
    ergun = ergun_pressure_gradient(superficial, voidage, d, rho, mu) * length
    return {
        "pressure_drop": float(pressure_drop),
        "bed_length": length,
        "superficial_velocity": superficial,
        "voidage": voidage,
        "reynolds": rho * superficial * d / mu,
        "ergun_pressure_drop": ergun,
        "kozeny_carman_pressure_drop": kozeny_carman_pressure_gradient(superficial, voidage, d, mu) * length,
        "ratio_to_ergun": float(pressure_drop) / ergun if ergun else float("nan"),
        "particles_in_bed": int(final.particles.position.shape[0]),
        "packing": cfg.particles.packing,
        "solid_fraction": packed_solid_fraction(cfg, final),
    }


def packed_solid_fraction(cfg: Config, final) -> float:
    """Volume of the spheres over the volume of the region they were packed in."""
    region = cfg.particles.region or ((0.0, 0.0, 0.0), cfg.domain.size)
    volume = float(np.prod(np.subtract(region[1], region[0])))
    return float(np.sum(sphere_volume(np.asarray(final.particles.radius, float)))) / volume


def _packed_bed_summary(cfg: Config, final, frames) -> dict:
    nz = cfg.domain.cells[2]
    return _bed_summary(cfg, final, slice(0, nz), cfg.domain.pressure_difference)


register(Case("packed-bed", "fixed bed of 2.5 mm spheres (solid fraction 0.476), periodic, imposed pressure "
              "difference (packed_bed.pressure_difference, Pa); flow against Ergun and Kozeny-Carman",
              _packed_bed, _packed_bed_summary, namespace="packed_bed",
              parameters=(("pressure_difference", 1.5), ("voidage", 0.524), ("packing", "relaxed"))))


def _packed_bed_inlet(voidage=0.524, velocity=0.01, packing="relaxed") -> Config:
    # The same bed, 0.1 m long, between 0.05 m entry and exit lengths of clear fluid; velocity
    # inlet at the bottom, pressure outlet at the top, periodic sides. Bed faces on cell faces and
    # the centroid kernel: the voidage steps from 1 to the bed's at the bed's ends.
    _check_bed(voidage, packing, 0.35, 0.6)
    cell, nxy, nz_bed = _bed_geometry(voidage, packing, 0.05, 0.1)
    n_entry = max(2, round(0.05 / cell))
    nz = nz_bed + 2 * n_entry
    z0, z1 = n_entry * cell, (n_entry + nz_bed) * cell
    faces = {"x_lo": "periodic", "x_hi": "periodic", "y_lo": "periodic", "y_hi": "periodic",
             "z_lo": "inlet", "z_hi": "outlet"}
    domain = DomainConfig(size=(nxy * cell, nxy * cell, nz * cell), cells=(nxy, nxy, nz),
                          inlet_velocity=float(velocity), **faces)
    # Centres on the bed's top face must fall in the bed's last cell (lattice) or just below it.
    top = z1 + 1e-9 if packing == "bcc" else z1 - 1e-9
    region = ((0.0, 0.0, z0), (nxy * cell, nxy * cell, top))
    return _fixed_bed("packed-bed-inlet", voidage, packing, domain, region=region, kernel="centroid")


def _packed_bed_inlet_summary(cfg: Config, final, frames) -> dict:
    nz = cfg.domain.cells[2]
    eps_z = np.asarray(final.fluid.eps).mean(axis=(0, 1))
    bed = np.nonzero(eps_z < 0.999)[0]
    below, above = int(bed[0]) - 1, int(bed[-1]) + 1
    p_z = np.asarray(final.fluid.p).mean(axis=(0, 1))
    # Between the clear-fluid cells next to the bed: the bed's drop plus half a cell of clear
    # fluid on each side, whose viscous drop is negligible.
    out = _bed_summary(cfg, final, slice(int(bed[0]), int(bed[-1]) + 1), p_z[below] - p_z[above])
    # A random packing's end layers are denser than its middle: Ergun summed over the cell layers,
    # each at its own voidage, is the bed the fluid sees (its mean voidage alone is 1% off at eps 0.4).
    d, dz = 2.0 * cfg.particles.radius, cfg.domain.spacing[2]
    out["ergun_layered_pressure_drop"] = float(sum(
        ergun_pressure_gradient(out["superficial_velocity"], e, d, cfg.fluid.rho, cfg.fluid.mu) * dz
        for e in eps_z[int(bed[0]):int(bed[-1]) + 1]))
    out["entry_length"] = below * cfg.domain.spacing[2] + 0.5 * cfg.domain.spacing[2]
    out["exit_length"] = (nz - above) * cfg.domain.spacing[2] - 0.5 * cfg.domain.spacing[2]
    return out


register(Case("packed-bed-inlet", "the packed bed between entry and exit lengths, velocity inlet 0.01 m/s, "
              "pressure outlet; packed_bed.voidage in [0.4, 0.6] (random packing) or [0.35, 0.6] with "
              "packed_bed.packing=bcc", _packed_bed_inlet, _packed_bed_inlet_summary,
              namespace="packed_bed", parameters=(("voidage", 0.524), ("velocity", 0.01), ("packing", "relaxed"))))
