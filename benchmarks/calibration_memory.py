"""Peak memory of the calibration loss + gradient through one row of 10,000 DEM substeps.

One row (voidage 0.6, r = 1 mm, rho_p 2500, rho_f 1000, mu 0.02 Pa s) in a SettlingBox of 1,000
fluid steps x 10 substeps, checkpointed every 10 fluid steps; prints the time of the first
loss + gradient (compilation included) and the process's peak resident memory.

    python benchmarks/calibration_memory.py
"""

import resource
import time

import jax

jax.config.update("jax_enable_x64", True)

from cfddem_jax import calibration as cal  # noqa: E402

box = cal.SettlingBox(steps=1000, substeps=10, save_every=10, relaxation_times=40.0)
rows = [cal.DataRow(0.6, 0.016, 1e-3, 2500.0, 1000.0, 0.02)]
prob = cal.problem(rows, fit=("a", "b"), box=box)
print("substeps", prob.configs[0].n_steps * prob.configs[0].coupling.substeps)
f = cal.loss_function(prob)
vg = jax.jit(jax.value_and_grad(lambda t: f(t)[0]))
t0 = time.time()
out = jax.block_until_ready(vg(cal.initial_constants(prob)))
print("loss + gradient", round(time.time() - t0, 1), "s (compile included):", out)
print("peak RSS MiB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
