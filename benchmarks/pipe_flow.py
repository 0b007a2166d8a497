"""Poiseuille flow in the cylindrical column's pipe: the error against cells per diameter.

A viscous fluid (rho 1000 kg/m^3, mu 1 Pa s) in a periodic pipe of diameter 0.1 m and length
0.02 m (4 cells), driven by a pressure drop of 10 Pa over its length, from rest to six viscous
times R^2 / nu, float64. The cylinder's fluid is the cells whose centre lies inside it (a
stair-stepped wall). Against Hagen-Poiseuille, u(r) = G (R^2 - r^2) / (4 mu): the flow rate
(pi R^4 G / (8 mu)), the centre speed, and the largest error at a cell over the centre speed.

    python benchmarks/pipe_flow.py                  # 10, 20 and 40 cells per diameter
    python benchmarks/pipe_flow.py --cells 10,20    # a quicker look
"""

import argparse
import math
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import cfddem_jax as cd  # noqa: E402
from cfddem_jax.config import (Config, CouplingConfig, DomainConfig, FluidConfig, OutputConfig,  # noqa: E402
                               ParticlesConfig, TimeConfig)
from cfddem_jax.fluid import viscous_time_step_limit  # noqa: E402

DIAMETER, LENGTH, MU, RHO, DROP = 0.1, 0.02, 1.0, 1000.0, 10.0  # m, m, Pa s, kg/m^3, Pa


def pipe(cells_per_diameter: int) -> Config:
    n, nu = cells_per_diameter, MU / RHO
    dt = 0.95 * viscous_time_step_limit(nu, (DIAMETER / n, DIAMETER / n, LENGTH / 4), CouplingConfig().eps_floor)
    t_end = 6 * (DIAMETER / 2) ** 2 / nu
    cfg = Config(name="pipe", domain=DomainConfig(size=(DIAMETER, DIAMETER, LENGTH), cells=(n, n, 4),
                                                  z_lo="periodic", z_hi="periodic", shape="cylinder",
                                                  diameter=DIAMETER, pressure_difference=DROP),
                 fluid=FluidConfig(rho=RHO, mu=MU), particles=ParticlesConfig(count=0),
                 time=TimeConfig(dt=dt, t_end=t_end), gravity=(0.0, 0.0, 0.0), precision="float64",
                 output=OutputConfig(interval=t_end))
    return cd.validate(cfg)


def errors(cfg: Config, final) -> dict:
    n = cfg.domain.cells[0]
    h, radius, gradient = DIAMETER / n, DIAMETER / 2, DROP / LENGTH
    u = np.asarray(final.fluid.u[2])[:, :, 0]
    centres = (np.arange(n) + 0.5) * h - radius
    r = np.hypot(*np.meshgrid(centres, centres, indexing="ij"))
    inside = r < radius
    exact = np.where(inside, gradient * (radius**2 - r**2) / (4 * MU), 0.0)
    centre = gradient * radius**2 / (4 * MU)
    return dict(flow_rate=u.sum() * h * h / (math.pi * radius**4 * gradient / (8 * MU)) - 1,
                centre_speed=u[inside].max() / centre - 1, largest=np.abs(u - exact)[inside].max() / centre)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="10,20,40", help="comma-separated cells per diameter")
    args = ap.parse_args()
    print("cells per diameter | flow rate | centre speed | largest cell error / centre speed | steps | wall s")
    for n in (int(x) for x in args.cells.split(",")):
        cfg = pipe(n)
        state, params = cd.init(cfg)
        t0 = time.perf_counter()
        final, _ = cd.rollout(cd.make_step(cfg), state, params, n_steps=cfg.n_steps, save_every=cfg.n_steps)
        e = errors(cfg, final)
        print(f"{n} | {e['flow_rate']:+.2%} | {e['centre_speed']:+.2%} | {e['largest']:.1%} | {cfg.n_steps} | "
              f"{time.perf_counter() - t0:.0f}", flush=True)


if __name__ == "__main__":
    main()
