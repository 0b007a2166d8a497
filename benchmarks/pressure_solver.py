"""The pressure CG with each preconditioner, on Goldschmidt's column and on a 64^3 bed.

    python benchmarks/pressure_solver.py [--problems goldschmidt,bed64,beds,cases] [--step-steps 600] [--out F.json]

For each problem and preconditioner (``fluid.preconditioner``: jacobi, multigrid) it prints the CG
iterations to the solver's tolerance (1e-6 of the right-hand side), the median wall time of the
jitted solve (5 solves after a warm-up) and its compile time. The right-hand side is a fluid step's
own: the projection of a step taken from the problem's state.

* goldschmidt: ``bench.goldschmidt_config`` (2 x 30 x 90 cells, 24,750 spheres) after 50 coupled
  steps (1 ms); with ``--step-steps N`` also the whole coupled step, the mean wall time per
  fluid step over N - 100 steps after 100 (compilation included in those first 100).
* bed64: 64^3 cells of water in a 0.1 m cube, inlet below (0.01 m/s), outlet above, walls around;
  a random voidage in [0.38, 0.6] in the lower half, 1 above (no particles: the grid of a
  fine-resolved bed).
* beds: the same bed on 8^3 to 32^3 cells (where the default ``auto`` changes over).
* cases: the built-in cases with small grids, 50 coupled fluid steps each (after 50 that
  compile): the compile time and the wall time per fluid step with each preconditioner.

The default runs goldschmidt and bed64.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from cfddem_jax import fluid, multigrid
from cfddem_jax.config import (Config, CouplingConfig, DomainConfig, OutputConfig, ParticlesConfig, TimeConfig,
                               validate, with_updates)
from cfddem_jax.lab import bench
from cfddem_jax.paths import write_text
from cfddem_jax.simulation import init, layout, make_step
from cfddem_jax.step import advance_chunk

TOL = 1e-6
PRECONDITIONERS = ("jacobi", "multigrid")  # "auto" is one of the two, by the grid's size


def cg_iterations(matvec, b, precondition, tol, maxiter=10000):
    """The iterations jax's CG takes to |r| <= tol |b|: its recurrences, counted (jax's
    ``cg`` does not report the count)."""
    def cond(s):
        _, r, _, _, k = s
        return (jnp.vdot(r, r) > tol ** 2 * jnp.vdot(b, b)) & (k < maxiter)

    def body(s):
        x, r, p, gamma, k = s
        ap = matvec(p)
        alpha = gamma / jnp.vdot(p, ap)
        x, r = x + alpha * p, r - alpha * ap
        z = precondition(r)
        gamma_new = jnp.vdot(r, z)
        return x, r, z + (gamma_new / gamma) * p, gamma_new, k + 1

    z = precondition(b)
    return int(jax.jit(lambda: jax.lax.while_loop(cond, body, (jnp.zeros_like(b), b, z, jnp.vdot(b, z), 0))[-1])())


def solve_figures(label, lay, eps, rhs):
    eps_f = fluid.face_voidage(lay, eps)
    c = fluid.face_conductances(lay, eps_f)
    rows = []
    for name in PRECONDITIONERS:
        its = cg_iterations(lambda x: multigrid.apply(c, x, lay.periodic), -rhs,
                            fluid.pressure_preconditioner(lay, eps_f, name), TOL)
        solve = jax.jit(lambda e, r, name=name: fluid.solve_pressure(lay, fluid.face_voidage(lay, e), r, TOL, 10000,
                                                                      name))
        t0 = time.perf_counter()
        jax.block_until_ready(solve(eps, rhs))
        first = time.perf_counter() - t0
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(solve(eps, rhs))
            times.append(time.perf_counter() - t0)
        ms = 1e3 * statistics.median(times)
        rows.append((label, name, its, ms, ms / its, max(first - ms / 1e3, 0.0)))
    return rows


def _projection_rhs(cfg, state, params):
    """The right-hand side of the projection of one fluid step from ``state`` (particle force left out)."""
    lay = layout(cfg)
    zero = fluid.zero_faces(lay, state.fluid.p.dtype)
    _, phi = jax.jit(lambda f: fluid.advance(lay, f, f.eps, zero, cfg.time.dt, params.fluid, params.domain,
                                             params.gravity))(state.fluid)
    c = fluid.face_conductances(lay, fluid.face_voidage(lay, state.fluid.eps))
    return lay, state.fluid.eps, -multigrid.apply(c, phi, lay.periodic)


def goldschmidt(step_steps):
    cfg = bench.goldschmidt_config(t_end=0.001)
    state, params = init(cfg)
    state = jax.block_until_ready(advance_chunk(make_step(cfg), state, params, 50))
    rows = solve_figures("Goldschmidt 2x30x90, at 1 ms", *_projection_rhs(cfg, state, params))
    steps = []
    if step_steps > 100:
        for name in PRECONDITIONERS:
            c = with_updates(cfg, {"fluid.preconditioner": name})
            st, pa = init(c)
            step = make_step(c)
            t0 = time.perf_counter()
            st = jax.block_until_ready(advance_chunk(step, st, pa, 100))
            t1 = time.perf_counter()
            st = jax.block_until_ready(advance_chunk(step, st, pa, step_steps - 100))
            t2 = time.perf_counter()
            steps.append((name, t1 - t0, 1e3 * (t2 - t1) / (step_steps - 100),
                          float(jnp.mean(st.particles.velocity[:, 2]))))
    return rows, steps


def bed64(n=64):
    cfg = validate(Config(
        name="bed64", domain=DomainConfig(size=(0.1, 0.1, 0.1), cells=(n,) * 3, z_lo="inlet", z_hi="outlet",
                                          inlet_velocity=0.01),
        particles=ParticlesConfig(count=0), coupling=CouplingConfig(substeps=1),
        time=TimeConfig(dt=1e-3, t_end=1e-3), output=OutputConfig(interval=1e-3)))
    state, params = init(cfg)
    z = (np.arange(n) + 0.5) / n
    eps = np.where(z[None, None, :] < 0.5, np.random.default_rng(1).uniform(0.38, 0.6, (n, n, n)), 1.0)
    state = dataclasses.replace(state, fluid=dataclasses.replace(state.fluid, eps=jnp.asarray(eps, state.fluid.p.dtype)))
    return solve_figures(f"bed {n}^3", *_projection_rhs(cfg, state, params))


def cases(names=("small-cloud", "hindered-settling", "packed-bed-inlet", "fluidized-bed", "cloud")):
    import cfddem_jax

    out = []
    for case in names:
        base = cfddem_jax.cases.get(case)
        for name in PRECONDITIONERS:
            cfg = with_updates(base, {"fluid.preconditioner": name})
            compile_s, median, _, _ = bench._time_chunks(cfg, 50, 3)
            out.append((f"{case} {'x'.join(map(str, cfg.domain.cells))}", name, compile_s, 1e3 * median / 50))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", default="goldschmidt,bed64")
    ap.add_argument("--step-steps", type=int, default=600,
                    help="coupled Goldschmidt steps per preconditioner (0: the solve alone)")
    ap.add_argument("--out", default=None, help="also write the figures as JSON")
    args = ap.parse_args(argv)
    print(f"# {bench.machine()}")
    rows, steps = [], []
    problems = args.problems.split(",")
    if "goldschmidt" in problems:
        r, steps = goldschmidt(args.step_steps)
        rows += r
    if "bed64" in problems:
        rows += bed64()
    if "beds" in problems:
        for n in (8, 12, 16, 20, 24, 32):
            rows += bed64(n)
    coupled = cases() if "cases" in problems else []
    print("| problem | preconditioner | CG iterations to 1e-6 | solve ms | ms per iteration | compile s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for label, name, its, ms, per, comp in rows:
        print(f"| {label} | {name} | {its} | {ms:.2f} | {per:.3f} | {comp:.1f} |")
    if steps:
        print()
        print(f"| Goldschmidt coupled step, {args.step_steps} steps | first 100 steps s (compile included) "
              "| ms per fluid step after them | mean particle v_z at the end (m/s) |")
        print("| --- | --- | --- | --- |")
        for name, first, ms, vz in steps:
            print(f"| {name} | {first:.1f} | {ms:.1f} | {vz:.5f} |")
    if args.out:
        keys = ("problem", "preconditioner", "iterations", "solve_ms", "ms_per_iteration", "compile_s")
        write_text(args.out, json.dumps(dict(
            solves=[dict(zip(keys, r)) for r in rows],
            steps=[dict(preconditioner=a, first_100_s=b, ms_per_step=c, mean_vz=d) for a, b, c, d in steps],
            step_steps=args.step_steps, date=datetime.date.today().isoformat(), machine=bench.machine()), indent=1))
    if coupled:
        print()
        print("| case, cells | preconditioner | compile s (50 steps' chunk) | ms per fluid step |")
        print("| --- | --- | --- | --- |")
        for label, name, compile_s, ms in coupled:
            print(f"| {label} | {name} | {compile_s:.2f} | {ms:.2f} |")


if __name__ == "__main__":
    main()
