"""cfddem-jax: a differentiable, unresolved CFD–DEM simulator in JAX.

A research script needs three things::

    import cfddem_jax as cd
    cfg = cd.cases.get("single-sphere")
    state, params = cd.init(cfg)          # params: every physical constant, traced
    step = cd.make_step(cfg)              # compiled once per static part
    final, saved = cd.rollout(step, state, params, n_steps=500, save_every=50)
"""

from . import _xla

_xla.configure()  # before anything creates JAX's CPU backend

from . import cases  # noqa: E402
from .case_calibration import calibrate  # noqa: E402
from .config import Config, ConfigError, validate, with_updates  # noqa: E402
from .dem import HertzContact, LinearContact  # noqa: E402
from .drag import Beetstra, DiFelice, Gidaspow, KochHill, Rong, SchillerNaumann, Stokes  # noqa: E402
from .params import Params  # noqa: E402
from .simulation import ensemble, init, make_step, params_of, static_of, with_params  # noqa: E402
from .step import Frame, SimulationError, State, Static, Step, check, rollout  # noqa: E402

__version__ = "0.1.0"

__all__ = ["cases", "calibrate", "Config", "ConfigError", "validate", "with_updates", "Params", "LinearContact", "HertzContact",
           "DiFelice", "Stokes", "SchillerNaumann", "Gidaspow", "Beetstra", "KochHill", "Rong", "ensemble", "init",
           "make_step", "params_of", "static_of", "with_params", "Frame", "SimulationError", "State", "Static", "Step",
           "check", "rollout", "__version__"]
