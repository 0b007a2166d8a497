"""The fluidized bed's pressure-drop curve: runs of the built-in case at a series of inlet
velocities, and the minimum fluidization velocity read from them.

Units: SI (m, s, kg, Pa).
"""

from __future__ import annotations

import time
from typing import Callable, Optional, Sequence

import numpy as np

from .. import cases
from ..config import ConfigError
from ..correlations import ergun_velocity
from .runs import run_case


def sweep(ratios: Sequence[float], log: Optional[Callable[[str], None]] = None, **case_params) -> list:
    """Summaries of the case at inlet velocities ``ratio`` x U_mf (Wen & Yu) for each of ``ratios``,
    the other case parameters (``rho_p``, ``mu``, ``sides``, ``size`` ...) as given. Runs one after
    another in this process: the packing and the compiled step are made once and reused. ``log``
    gets one line per run."""
    if "velocity" in case_params or "velocity_ratio" in case_params:
        raise ConfigError("fluidized_bed.velocity", case_params.get("velocity", case_params.get("velocity_ratio")),
                          "the sweep sets the velocity from its ratios")
    out = []
    for k, ratio in enumerate(ratios):
        cfg = cases.get("fluidized-bed", {**case_params, "velocity_ratio": float(ratio)})
        t0 = time.time()
        _, _, summary = run_case(cfg)
        out.append(summary)
        if log is not None:
            log(f"fluidized-bed U/U_mf = {ratio:g} ({k + 1}/{len(ratios)}): dp/W' = "
                f"{summary['pressure_drop_ratio']:.3f}, eps = {summary['voidage']:.3f}, {time.time() - t0:.1f} s")
    return out


def measured_minimum_fluidization_velocity(summaries: Sequence[dict]) -> float:
    """U_mf (m/s) where the fixed-bed branch meets the plateau of a sweep's pressure-drop curve.

    The fixed-bed runs are those whose pressure drop is below 90% of the bed's buoyant weight
    (``bed_weight_pressure``), the plateau the mean drop of the others. The fixed-bed branch is
    Ergun at the fixed runs' mean voidage over their mean bed height, so U_mf solves
    Ergun(U, eps_fixed) H_fixed = plateau. NaN without runs on both sides.
    """
    fixed = [s for s in summaries if s["pressure_drop"] < 0.9 * s["bed_weight_pressure"]]
    floating = [s for s in summaries if s["pressure_drop"] >= 0.9 * s["bed_weight_pressure"]]
    if not fixed or not floating:
        return float("nan")
    eps = float(np.mean([s["voidage"] for s in fixed]))
    height = float(np.mean([s["bed_height"] for s in fixed]))
    plateau = float(np.mean([s["pressure_drop"] for s in floating]))
    d, rho, mu = fixed[0]["diameter"], fixed[0]["fluid_density"], fixed[0]["viscosity"]
    return ergun_velocity(plateau / height, eps, d, rho, mu)
