import os
import sys

import jax

# Verification runs in float64; float32 configs still build float32 arrays (see test_precision).
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, os.path.dirname(__file__))
