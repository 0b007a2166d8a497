"""XLA CPU code-generation settings for the DEM substep: the one place the package sets XLA_FLAGS.

On jaxlib 0.10, two defaults of XLA's CPU backend slow the contact kernels down (measured with
``jax.profiler`` on the 20,216-sphere column of ``cfddem bench dem``, 2-core Xeon):

* reductions over the neighbour slots are handed to YNNPACK ("ynn fusions"), which were the
  largest kernels of the pair forces in the trace;
* the newer fusion emitters; with the classic ones the same substep ran faster again.

Turning both off took the DEM substep from 19.0 to 11.1 ms (1.06e6 -> 1.82e6 particle-steps/s)
and Goldschmidt from 1.40e4 to 1.20e4 wall-s per simulated s (one run each). The VANS step
alone went from 2.27e7 to 1.96e7 cell-steps/s in that run, within this machine's noise (the
side-by-side runs with the flags gave 2.07e7 and 1.66e7, the one before them 1.9e7), perhaps a
little slower. The flags only choose how XLA writes the loops; the arithmetic is the same.

XLA aborts the process on a flag it does not know, so they are set only for the jaxlib versions
they were measured on (``TESTED``), and never over a choice already in ``XLA_FLAGS``. They take
effect if this module runs before JAX creates its CPU backend (importing ``cfddem_jax`` first
does that). ``CFDDEM_XLA_FLAGS=0`` leaves ``XLA_FLAGS`` alone.
"""

from __future__ import annotations

import os
from importlib import metadata

CPU_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=", "--xla_cpu_use_fusion_emitters=false")
TESTED = ((0, 10), (0, 11))  # jaxlib versions [from, below) on which CPU_FLAGS exist and were measured


def _version(text: str):
    parts = []
    for piece in text.split(".")[:2]:
        digits = "".join(c for c in piece if c.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def merged_flags(existing: str, jaxlib_version: str) -> str:
    """``existing`` XLA_FLAGS plus those of ``CPU_FLAGS`` it does not set, if the version is tested."""
    lo, hi = TESTED
    if not lo <= _version(jaxlib_version) < hi:
        return existing
    have = {item.split("=", 1)[0] for item in existing.split()}
    extra = [flag for flag in CPU_FLAGS if flag.split("=", 1)[0] not in have]
    return " ".join([existing.strip()] + extra).strip() if extra else existing


def configure() -> None:
    """Add the CPU flags to ``os.environ["XLA_FLAGS"]`` (see the module docstring)."""
    if os.environ.get("CFDDEM_XLA_FLAGS", "1") == "0":
        return
    try:
        version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return
    existing = os.environ.get("XLA_FLAGS", "")
    merged = merged_flags(existing, version)
    if merged != existing:
        os.environ["XLA_FLAGS"] = merged
