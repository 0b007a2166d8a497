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


def slice_members(tree, lo: int, hi: int):
    """Members ``lo`` to ``hi`` of a batched pytree (a leading member axis on every leaf)."""
    return jax.tree_util.tree_map(lambda x: x[lo:hi], tree)


def tile_members(tree, times: int):
    """A batched pytree with its members repeated ``times`` times along the member axis."""
    import jax.numpy as jnp

    return tree if times == 1 else jax.tree_util.tree_map(lambda x: jnp.concatenate([x] * times), tree)
