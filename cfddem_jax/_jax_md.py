"""jax-md's submodules, imported without jax-md's package ``__init__``.

``import jax_md`` runs an ``__init__`` that imports every submodule: rigid bodies, neural-network
potentials, elasticity. That costs seconds in every process (docs/design.md, "Dependencies"),
while the neighbour list needs only ``partition`` and ``space`` and the packing ``energy`` and
``minimize``. :func:`load` imports just the submodules asked for, under a bare package module, and
takes that module out of ``sys.modules`` again: a later ``import jax_md`` (by the user, say) runs
jax-md's own ``__init__``, which finds the submodules already loaded and uses the same objects.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import threading

_LOCK = threading.Lock()


def load(*names: str):
    """The submodules ``jax_md.<name>`` for ``names``, in order. (Another thread that imports
    ``jax_md`` during these few tens of milliseconds would get the bare package.)"""
    with _LOCK:
        bare = "jax_md" not in sys.modules  # else imported already (or being imported): the normal route
        if bare:
            spec = importlib.util.find_spec("jax_md")
            if spec is None:
                raise ModuleNotFoundError("No module named 'jax_md'", name="jax_md")
            sys.modules["jax_md"] = importlib.util.module_from_spec(spec)  # its __init__ is not run
        try:
            return tuple(importlib.import_module(f"jax_md.{name}") for name in names)
        finally:
            if bare:
                del sys.modules["jax_md"]
