"""Throughput benchmarks: the problems of ``cfddem bench`` (and ``benchmarks/compare.py``).

Each function builds its problem, compiles (timed separately), then times whole jitted chunks of
steps with ``block_until_ready``, so the figures are wall-clock throughput on the current JAX
device, compile excluded. They return plain dicts (the ``--json`` objects).

- ``dem``: the DEM settling column (``settle_column``; LIGGGHTS runs the same one from
  ``benchmarks/peers``): equal spheres d = 5 mm, rho 2500, Hertz with tangential history,
  E = 5e6 Pa, nu = 0.45, e = 0.3, friction 0.5 (walls too), dt = 1e-5 s, closed box, gravity;
  particles only.
- ``goldschmidt``: OpenFOAM's DPMFoam "Goldschmidt" tutorial (``goldschmidt_positions``): 24,750
  spheres d = 2.5 mm, rho 2526, in air (rho 1.2, nu 1e-5) entering at 1.875 m/s through the
  bottom of a 15 x 150 x 450 mm column on 2 x 30 x 90 cells, pressure outlet on top, fluid
  dt 2e-5 s, 12 DEM substeps, Gidaspow (Ergun / Wen-Yu) drag, restitution 0.97. The contact
  contacts are the tutorial's (Hertz, E = 1e8 Pa, nu = 0.35, friction 0.10 between spheres and
  0.09 at the walls); the stiffness and friction do not change the cost at a fixed substep count.
- ``fluid``: the VANS step alone on a 64^3 periodic box (eps = 1, no particles).
- ``grad``: value and value + gradient (w.r.t. the drag constants, or every constant) of a coupled
  rollout of the small cloud, or of that cloud scaled to N spheres (``gradient_cloud``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import statistics
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import cases, native
from ..config import (Config, ContactConfig, CouplingConfig, DomainConfig, DragConfig, FluidConfig, OutputConfig,
                      ParticlesConfig, TimeConfig, validate, with_updates)
from ..correlations import GRAVITY
from ..simulation import init, make_step
from ..step import _chunk, advance_chunk, check, rollout

DEM_DT = 1.0e-5  # s, the DEM step of the settling column (LIGGGHTS' too)
SETTLE_DIAMETER, SETTLE_DENSITY, SETTLE_GAP, SETTLE_VMAX = 0.005, 2500.0, 0.00005, 0.05  # m, kg/m^3, m, m/s


def machine() -> dict:
    """What the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    dev = jax.devices()[0]
    try:
        cores = len(os.sched_getaffinity(0))  # the cores this process may use (taskset), not the machine's
    except AttributeError:
        cores = os.cpu_count()
    return dict(cpu=cpu, cores=cores, machine_cores=os.cpu_count(), jax=jax.__version__, device=f"{dev.platform}:{dev.device_kind}",
                xla_flags=os.environ.get("XLA_FLAGS", ""), native_kernels=native.enabled())


# ---------------------------------------------------------------------------
# problems


def settle_column(n: int, seed: int = 12345):
    """The settling column of about ``n`` spheres: ``(positions (N, 3), velocities (N, 3), box (3,))``.

    Spheres of ``SETTLE_DIAMETER`` on a simple-cubic lattice of pitch d + 0.05 mm, a square column
    about three times as tall as wide (whole layers, so N >= n), velocities uniform in +-0.05 m/s per
    component from ``seed``, in a closed box 1.2 times the column's height.
    """
    pitch = SETTLE_DIAMETER + SETTLE_GAP
    side = max(2, round((n / 3.0) ** (1.0 / 3.0)))
    layers = math.ceil(n / side**2)
    ijk = np.stack(np.meshgrid(np.arange(side), np.arange(side), np.arange(layers), indexing="ij"), -1).reshape(-1, 3)
    pos = (ijk + 0.5) * pitch
    vel = np.random.default_rng(seed).uniform(-SETTLE_VMAX, SETTLE_VMAX, pos.shape)
    return pos, vel, np.array([side * pitch, side * pitch, 1.2 * layers * pitch])


def write_settle_csv(path, pos, vel, box) -> None:
    """The column as CSV (x,y,z,vx,vy,vz; the box, diameter and density in the first line)."""
    np.savetxt(path, np.hstack([pos, vel]), delimiter=",", comments="# ",
               header=f"box={box[0]:.6f},{box[1]:.6f},{box[2]:.6f} d={SETTLE_DIAMETER} rho={SETTLE_DENSITY}\n"
                      "x,y,z,vx,vy,vz")


def read_settle_csv(path):
    """(positions, velocities, box size) of a settling-column CSV (``write_settle_csv``); SI units."""
    with open(path) as f:
        header = f.readline()
    if not header.startswith("# box="):
        raise ValueError(f"{path}: not a settling-column CSV (first line should start with '# box='; "
                         f"benchmarks/peers/settle_data.py N PREFIX writes one)")
    fields = dict(item.split("=", 1) for item in header[2:].split())
    box = tuple(float(x) for x in fields["box"].split(","))
    if float(fields.get("d", SETTLE_DIAMETER)) != SETTLE_DIAMETER or float(fields.get("rho", SETTLE_DENSITY)) != SETTLE_DENSITY:
        raise ValueError(f"{path}: expected d = 0.005, rho = 2500 (the settling column)")
    data = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    return data[:, :3], data[:, 3:6], box


def goldschmidt_positions():
    """The tutorial's initial centres (m, domain x and y centred on 0): a lattice of pitch 3 mm,
    5 x 50 x 99 = 24,750 sites from (-6, -73.5, 1.5) mm, the centres DPMFoam reads from the tutorial."""
    x, y, z = -0.006 + 0.003 * np.arange(5), -0.0735 + 0.003 * np.arange(50), 0.0015 + 0.003 * np.arange(99)
    # In the tutorial's order, x fastest, then y, then z (the order sets the memory locality).
    return np.stack(np.meshgrid(z, y, x, indexing="ij"), -1).reshape(-1, 3)[:, ::-1].copy()


def dem_config(path, substeps: int = 100, precision: str = "float32") -> Config:
    """The DEM settling column of ``path`` (a CSV, or a sphere count for ``settle_column``): particles
    only, DEM step 1e-5 s."""
    pos, vel, box = settle_column(path) if isinstance(path, int) else read_settle_csv(path)
    return validate(Config(
        name="bench-dem",
        domain=DomainConfig(size=tuple(float(s) for s in box), cells=(2, 2, 2)),
        particles=ParticlesConfig(count=len(pos), radius=0.0025, rho=2500.0, positions=tuple(map(tuple, pos)),
                                  velocities=tuple(map(tuple, vel))),
        contact=ContactConfig(model="hertz", youngs_modulus=5.0e6, poisson=0.45, restitution=0.3, friction=0.5,
                              wall_friction=0.5),
        coupling=CouplingConfig(fluid_forces=False, two_way=False, substeps=substeps),
        time=TimeConfig(dt=DEM_DT * substeps, t_end=DEM_DT * substeps),
        output=OutputConfig(interval=DEM_DT * substeps),
        gravity=(0.0, 0.0, -GRAVITY), precision=precision))


def goldschmidt_config(positions_path=None, t_end: float = 0.004, precision: str = "float32") -> Config:
    """The Goldschmidt column; positions from a CSV of centres (x,y,z, domain x and y centred on 0)
    or, by default, the tutorial's lattice (``goldschmidt_positions``); the domain starts at 0."""
    if positions_path is None:
        pos = goldschmidt_positions()
    else:
        with open(positions_path) as f:
            lines = [line for line in f if line.strip() and not line.startswith("#")]
        if lines and lines[0].strip().lower().startswith("x"):
            lines = lines[1:]  # the header x,y,z
        pos = np.loadtxt(lines, delimiter=",", ndmin=2)[:, :3]
    pos = pos + np.array([0.0075, 0.075, 0.0])
    dt = 2.0e-5
    return validate(Config(
        name="bench-goldschmidt",
        domain=DomainConfig(size=(0.015, 0.15, 0.45), cells=(2, 30, 90), z_lo="inlet", z_hi="outlet",
                            inlet_velocity=1.875),
        fluid=FluidConfig(rho=1.2, mu=1.2e-5),
        particles=ParticlesConfig(count=len(pos), radius=0.00125, rho=2526.0, positions=tuple(map(tuple, pos))),
        contact=ContactConfig(model="hertz", youngs_modulus=1.0e8, poisson=0.35, restitution=0.97, friction=0.10,
                              wall_friction=0.09),
        drag=DragConfig(law="gidaspow"),
        coupling=CouplingConfig(substeps=12, eps_floor=0.3),
        time=TimeConfig(dt=dt, t_end=t_end),
        output=OutputConfig(interval=t_end),
        gravity=(0.0, 0.0, -GRAVITY), precision=precision))


def fluid_config(cells: int = 64, steps: int = 10, precision: str = "float32") -> Config:
    periodic = {f: "periodic" for f in ("x_lo", "x_hi", "y_lo", "y_hi", "z_lo", "z_hi")}
    return validate(Config(
        name="bench-fluid", domain=DomainConfig(size=(1.0, 1.0, 1.0), cells=(cells,) * 3, **periodic),
        particles=ParticlesConfig(count=0), coupling=CouplingConfig(substeps=1),
        time=TimeConfig(dt=1e-3, t_end=1e-3 * steps), output=OutputConfig(interval=1e-3 * steps),
        precision=precision))


# ---------------------------------------------------------------------------
# timing


def _time_chunks(cfg: Config, fluid_steps: int, repeats: int):
    """Compile time and the median wall time of ``fluid_steps`` jitted steps (after one warm-up)."""
    state, params = init(cfg)
    step = make_step(cfg)
    t0 = time.perf_counter()
    state = jax.block_until_ready(advance_chunk(step, state, params, fluid_steps))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state = jax.block_until_ready(advance_chunk(step, state, params, fluid_steps))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    check(state, cfg)
    return max(first - median, 0.0), median, times, state


def dem(path, steps: int = 2000, substeps: int = 100, precision: str = "float32", window: int = 2000) -> dict:
    """The whole DEM run of ``steps`` steps on the column in ``path`` (a CSV or a sphere count), as a
    user runs it: ``compile_s`` the first compilation alone; ``wall_s`` every step after it, with any
    later compilation (a neighbour list that regrows recompiles the step) and the runtime checks;
    ``window_rates`` particle-steps/s in each window of ``window`` DEM steps; ``particle_steps_per_s``
    over ``wall_s`` and ``total_s`` = compile_s + wall_s."""
    substeps = min(substeps, steps)
    cfg = dem_config(path, substeps, precision)
    fluid_steps = max(1, math.ceil(steps / substeps))
    per_window = max(1, min(fluid_steps, window // substeps))
    state, params = init(cfg)
    step = make_step(cfg)
    t0 = time.perf_counter()
    _chunk(step, per_window, 0).lower(state, params).compile()
    compile_s = time.perf_counter() - t0
    rates, done, wall = [], 0, 0.0
    n = int(state.particles.position.shape[0])
    while done < fluid_steps:
        k = min(per_window, fluid_steps - done)
        t0 = time.perf_counter()
        state = jax.block_until_ready(advance_chunk(step, state, params, k))
        check(state, cfg)
        elapsed = time.perf_counter() - t0
        wall += elapsed
        rates.append(n * k * substeps / elapsed)
        done += k
    dem_steps = fluid_steps * substeps
    return dict(bench="dem", particles=n, steps=dem_steps, compile_s=compile_s, wall_s=wall,
                total_s=compile_s + wall, window_steps=per_window * substeps, window_rates=rates,
                particle_steps_per_s=n * dem_steps / wall, **neighbour_occupancy(state),
                precision=precision, **machine())


def neighbour_occupancy(state) -> dict:
    """The neighbour list at the end of a run: ``neighbour_slots`` per sphere, ``neighbour_entries``
    filled (each pair within the list's reach appears once for each of its spheres) and
    ``contact_pairs`` (the pairs that touch, each once)."""
    idx = np.asarray(state.neighbors.idx)
    pos = np.asarray(state.particles.position, dtype=float)
    radius = np.asarray(state.particles.radius, dtype=float)
    n = len(pos)
    i, k = np.nonzero(idx < n)
    j = idx[i, k]
    gap = np.linalg.norm(pos[i] - pos[j], axis=1) - radius[i] - radius[j]
    return dict(neighbour_slots=int(idx.shape[1]), neighbour_entries=int(len(i)),
                contact_pairs=int(np.count_nonzero((gap < 0) & (i < j))))


def goldschmidt(positions_path=None, t_end: float = 0.001, repeats: int = 2, precision: str = "float32") -> dict:
    """Wall seconds per simulated second of the Goldschmidt column (``t_end`` simulated per timing)."""
    cfg = goldschmidt_config(positions_path, t_end, precision)
    fluid_steps = cfg.n_steps
    compile_s, wall, times, state = _time_chunks(cfg, fluid_steps, repeats)
    n = int(state.particles.position.shape[0])
    return dict(bench="goldschmidt", particles=n, fluid_steps=fluid_steps, substeps=cfg.coupling.substeps,
                simulated_s=fluid_steps * cfg.time.dt, compile_s=compile_s, wall_s=wall, repeats=repeats,
                wall_per_sim_second=wall / (fluid_steps * cfg.time.dt),
                particle_fluid_steps_per_s=n * fluid_steps / wall, precision=precision, **machine())


def fluid(cells: int = 64, steps: int = 10, repeats: int = 3, precision: str = "float32") -> dict:
    """Cell-steps per second of the VANS step alone on a periodic cells^3 box."""
    cfg = fluid_config(cells, steps, precision)
    compile_s, wall, times, _ = _time_chunks(cfg, steps, repeats)
    return dict(bench="fluid", cells=cells**3, steps=steps, compile_s=compile_s, wall_s=wall, repeats=repeats,
                cell_steps_per_s=cells**3 * steps / wall, precision=precision, **machine())


def value_and_grad_times(fn, arg, repeats: int):
    """Compile times and median run times (s) of ``jit(fn)`` and ``jit(value_and_grad(fn))`` at ``arg``.

    Each is compiled (and run once) first; then they run alternately ``repeats`` times, so both
    see the same machine.
    """
    fns = dict(value=jax.jit(fn), value_and_grad=jax.jit(jax.value_and_grad(fn)))
    compile_s, times = {}, {k: [] for k in fns}
    for name, f in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f(arg))
        compile_s[name] = time.perf_counter() - t0
    for _ in range(repeats):
        for name, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(arg))
            times[name].append(time.perf_counter() - t0)
    return compile_s, {k: statistics.median(v) for k, v in times.items()}


def gradient_cloud(particles: Optional[int] = None, precision: str = "float32") -> Config:
    """The ``small-cloud`` case with ``particles`` spheres instead of 150 (None: as it is).

    More spheres keep the cloud's region, solid fraction and contact dynamics: the radii (5-10 mm)
    scale by s = (150 / particles)^(1/3) and the linear stiffness by s^3, the masses' factor, so a
    contact lasts the same number of substeps. Fewer keep their radii (a sparser cloud: larger
    spheres would not fit the cells). The fluid grid is the case's (8 x 8 x 16 cells).
    """
    cfg = cases.get("small-cloud")
    updates = {"precision": precision, "coupling.substeps": 50}
    if particles is not None:
        base = cfg.particles
        s = min(1.0, (base.count / particles) ** (1.0 / 3.0))
        r_min, r_max = base.radius_range
        updates.update({"particles.count": particles, "particles.radius_range": (r_min * s, r_max * s),
                        "contact.stiffness": cfg.contact.stiffness * s**3})
    return with_updates(cfg, updates)


def grad(substeps: int = 1000, particles: Optional[int] = None, repeats: int = 3, precision: str = "float32",
         wrt: str = "drag") -> dict:
    """Time of value + gradient over value for a coupled rollout of ``substeps`` DEM substeps.

    The rollout: the ``small-cloud`` case (150 spheres settling in water, two-way coupled; another
    ``particles`` count scales the cloud, ``gradient_cloud``), ``substeps // 50`` fluid steps of
    50 DEM substeps; the value is the cloud's mean height at the end, the gradient is with respect
    to the five drag constants (``wrt="drag"``, what the calibration needs) or every constant of
    the params (``wrt="all"``: the contact constants' derivative then also runs the JAX version of
    the contact law backwards, see native.py).
    """
    cfg = gradient_cloud(particles, precision)
    n_steps = max(1, substeps // cfg.coupling.substeps)
    state, params = init(cfg)
    step = make_step(cfg)

    def height(p):
        final, _ = rollout(step, state, p, n_steps=n_steps, save_every=1)
        return jnp.mean(final.particles.position[:, 2])

    if wrt == "drag":
        compile_s, medians = value_and_grad_times(lambda law: height(dataclasses.replace(params, drag=law)),
                                                  params.drag, repeats)
    elif wrt == "all":
        compile_s, medians = value_and_grad_times(height, params, repeats)
    else:
        raise ValueError(f"--wrt {wrt}: must be drag or all")
    v, vg = medians["value"], medians["value_and_grad"]
    return dict(bench="grad", particles=int(state.particles.position.shape[0]),
                substeps=n_steps * cfg.coupling.substeps,
                value_s=v, value_and_grad_s=vg, ratio=vg / v, compile_value_s=compile_s["value"],
                compile_value_and_grad_s=compile_s["value_and_grad"], repeats=repeats, precision=precision, wrt=wrt,
                **machine())
