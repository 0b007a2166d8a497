"""XLA CPU code-generation settings for the DEM substep: the one place the package sets XLA_FLAGS.

On jaxlib 0.10, two defaults of XLA's CPU backend slow the DEM substep down (the profile and
the figures are in docs/design.md, "Speed on the CPU"):

* reductions over the neighbour slots are handed to YNNPACK ("ynn fusions"), which become the
  largest kernels of the pair forces;
* the newer fusion emitters write slower loops for the substep than the classic ones.

The flags only choose how XLA writes the loops; the arithmetic is the same.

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
