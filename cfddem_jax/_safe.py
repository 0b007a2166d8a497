"""Elementary functions whose value and gradient stay finite at zero ("double where")."""

from __future__ import annotations

import jax.numpy as jnp


def safe_norm(v, keepdims=False):
    """|v| over the last axis, with gradient 0 (not NaN) at v = 0."""
    s = jnp.sum(v * v, axis=-1, keepdims=keepdims)
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def safe_pow(x, p):
    """x**p for x >= 0 with a finite gradient at x = 0 (0 there; meant for p > 0)."""
    pos = x > 0
    return jnp.where(pos, jnp.where(pos, x, 1.0) ** p, 0.0)
