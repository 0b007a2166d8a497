import atexit
import os
import shutil
import sys
import tempfile

# One XLA compilation cache for the session, set before jax is imported: the notebook kernels
# inherit it through the environment, so notebooks/03 reuses what test_calibration compiled for
# the same calibration boxes (a cache of compiled code: results are unchanged). A cache the user
# set up is used as it is and kept.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="cfddem-jax-xla-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    # Every compilation, the eager operations' small ones included: the suite's subprocesses (the
    # CLI, the notebooks' kernels) would otherwise compile them again, each.
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402

# Verification runs in float64; float32 configs still build float32 arrays (see test_precision).
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, os.path.dirname(__file__))


# Files that take minutes, started first: each file runs on one worker, and a long one started
# last keeps the suite waiting while the other worker idles. Each worker starts with two files
# (pytest-xdist's loadfile), so the first worker takes test_validation then test_notebooks, the
# second test_calibration then test_params: notebooks/03 (its boxes are test_calibration's) starts
# when they are in the cache (test_validation takes longer). The rest follow in collection order
# (reordering by test count is turned off in pyproject.toml).
SLOW_FILES = ("test_validation.py", "test_calibration.py", "test_notebooks.py", "test_params.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: k for k, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FILES)))  # stable within a file
