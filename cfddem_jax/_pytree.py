"""Frozen dataclasses registered as JAX pytrees (one helper, used by every state type)."""

from __future__ import annotations

import dataclasses

import jax


def pytree_dataclass(cls=None, *, meta=()):
    """Make ``cls`` a frozen dataclass whose fields are pytree leaves.

    Fields named in ``meta`` are static metadata (hashable, not traced).
    """

    def wrap(c):
        c = dataclasses.dataclass(frozen=True)(c)
        names = [f.name for f in dataclasses.fields(c)]
        data = [n for n in names if n not in meta]
        return jax.tree_util.register_dataclass(c, data_fields=data, meta_fields=list(meta))

    return wrap if cls is None else wrap(cls)


def replace(obj, **changes):
    return dataclasses.replace(obj, **changes)
