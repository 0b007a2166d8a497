"""Time of the calibration loss + gradient over the loss alone, for the default fit.

The default fit is the README's: four rows (voidage 0.6, 0.7, 0.8, 0.9; r = 1 mm, rho_p 2500,
rho_f 1000, mu 0.02 Pa s), the default SettlingBox (float64, its replicas, fluid steps x 10 DEM
substeps per row: printed), constants a and b fitted. Both functions are jitted and compiled first; each is then
run ``--repeats`` times, alternating, and the medians are compared. Prints one JSON object on
its last line: value_s, value_and_grad_s, ratio, compile times, and the machine.

    python benchmarks/calibration_gradient.py [--repeats 7]
"""

import argparse
import json

import jax

jax.config.update("jax_enable_x64", True)

from cfddem_jax import calibration as cal  # noqa: E402
from cfddem_jax.lab.bench import machine, value_and_grad_times  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    rows = [cal.DataRow(eps, 1.0, 1e-3, 2500.0, 1000.0, 0.02) for eps in (0.6, 0.7, 0.8, 0.9)]
    prob = cal.problem(rows, fit=("a", "b"))
    loss = cal.loss_function(prob)
    theta = cal.initial_constants(prob)
    compile_s, medians = value_and_grad_times(lambda t: loss(t)[0], theta, args.repeats)
    v, vg = medians["value"], medians["value_and_grad"]
    result = dict(value_s=v, value_and_grad_s=vg, ratio=vg / v, repeats=args.repeats,
                  compile_value_s=compile_s["value"], compile_value_and_grad_s=compile_s["value_and_grad"],
                  rows=len(rows), spheres=prob.spheres,
                  substeps_per_row=prob.configs[0].n_steps * prob.configs[0].coupling.substeps,
                  **machine())
    print(f"loss alone {v:.3f} s, loss + gradient {vg:.3f} s (medians of {args.repeats}): ratio {vg / v:.2f}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
