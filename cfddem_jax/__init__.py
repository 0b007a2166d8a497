"""cfddem-jax: a differentiable, unresolved CFD–DEM simulator in JAX.

A research script needs three things::

    import cfddem_jax as cd
    cfg = cd.cases.get("single-sphere")
    state, params = cd.init(cfg)
    step = cd.make_step(cfg)
    final, saved = cd.rollout(step, state, params, n_steps=500, save_every=50)
"""

from . import _xla

_xla.configure()  # before anything creates JAX's CPU backend

from . import cases  # noqa: E402
from .config import Config, ConfigError, validate, with_updates  # noqa: E402
from .exchange import DragParams, Params  # noqa: E402
from .step import Frame, SimulationError, State, check, init, make_step, rollout  # noqa: E402

__version__ = "0.1.0"

__all__ = ["cases", "Config", "ConfigError", "validate", "with_updates", "DragParams", "Params",
           "Frame", "SimulationError", "State", "check", "init", "make_step", "rollout", "__version__"]
