"""The traced half of a simulation: every physical constant, as a pytree of arrays.

``Params`` mirrors the configuration's physical keys (``params.fluid.mu`` is ``fluid.mu``), so
a gradient, a sweep or an ensemble can vary any of them without recompiling the step. What
decides the compiled program (shapes, boundary kinds, which laws, substeps, precision) is the
hashable :class:`cfddem_jax.step.Static`. The laws are objects carrying their own constants
(:mod:`cfddem_jax.drag`, ``dem.LinearContact`` / ``dem.HertzContact``): which law is used is the
pytree's structure, hence static; its constants are leaves, hence traced.
"""

from __future__ import annotations

import jax

from ._pytree import pytree_dataclass
from .fluid import DomainParams, FluidParams


@pytree_dataclass
class ParticleParams:
    """The particles' constants (traced): solid density ``rho`` (kg/m^3)."""

    rho: jax.Array


@pytree_dataclass
class Params:
    """Every physical constant of a run (SI): ``fluid`` (rho, mu), ``particles`` (rho),
    ``contact`` (the contact law with its constants), ``drag`` (the drag law with its
    constants), ``domain`` (inlet_velocity, outlet_pressure, pressure_difference) and
    ``gravity`` (3 components, m/s^2)."""

    fluid: FluidParams
    particles: ParticleParams
    contact: object
    drag: object
    domain: DomainParams
    gravity: jax.Array


def leaves_with_keys(params: Params):
    """``[("fluid.mu", leaf), ...]``: each traced constant under its configuration key."""
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        out.append((".".join(p.name for p in path), leaf))
    return out


def with_leaves(params: Params, values) -> Params:
    """``params`` with the leaves of the configuration keys in ``values`` (``{"fluid.mu": x}``)
    replaced by the given arrays (traced or not; their shapes must fit the leaves')."""
    known = [k for k, _ in leaves_with_keys(params)]
    unknown = [k for k in values if k not in known]
    if unknown:
        raise KeyError(f"{unknown[0]}: not a traced constant of these params; they hold " + ", ".join(known))

    def pick(path, leaf):
        key = ".".join(p.name for p in path)
        return values[key] if key in values else leaf

    return jax.tree_util.tree_map_with_path(pick, params)
