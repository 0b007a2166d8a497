"""The XLA CPU flags of cfddem_jax._xla: set on the tested jaxlib, never over the user's choice."""

import os
import subprocess
import sys
from importlib import metadata

import pytest

from cfddem_jax import _xla

YNN, EMITTERS = _xla.CPU_FLAGS


def test_flags_added_on_a_tested_jaxlib():
    assert _xla.merged_flags("", "0.10.2").split() == [YNN, EMITTERS]
    assert _xla.merged_flags("--xla_dump_to=/tmp/d", "0.10.0").split() == ["--xla_dump_to=/tmp/d", YNN, EMITTERS]


def test_the_users_own_setting_wins():
    mine = "--xla_cpu_use_fusion_emitters=true"
    assert _xla.merged_flags(mine, "0.10.2").split() == [mine, YNN]


def test_untested_jaxlib_left_alone():
    # XLA aborts the process on a flag it does not know: no guessing on other versions.
    for version in ("0.5.3", "0.9.9", "0.11.0", "1.0"):
        assert _xla.merged_flags("--xla_dump_to=/tmp/d", version) == "--xla_dump_to=/tmp/d"


_PROBE = """
import cfddem_jax, jax, jax.numpy as jnp
x = jnp.ones((2000, 9, 3), jnp.float32)
text = jax.jit(lambda a, b: jnp.sum(a * b, axis=1) + jnp.cross(a, b).sum(1)).lower(x, x).compile().as_text()
print("ynn" in text)
"""


def _probe(**env):
    environ = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | env
    out = subprocess.run([sys.executable, "-c", _PROBE], env=environ, capture_output=True, text=True, check=True)
    return out.stdout.strip().splitlines()[-1] == "True"


@pytest.mark.skipif(not _xla.TESTED[0] <= _xla._version(metadata.version("jaxlib")) < _xla.TESTED[1],
                    reason="the flags are only set on the jaxlib versions they were measured on")
def test_importing_the_package_takes_the_slot_reductions_away_from_ynnpack():
    # What the flags fix: by default XLA CPU hands the (N, k, 3) slot reductions to YNNPACK
    # fusions (slower for the contact kernels, see _xla's docstring); after `import cfddem_jax` it
    # does not, and CFDDEM_XLA_FLAGS=0 gives the default back.
    assert _probe(CFDDEM_XLA_FLAGS="0")
    assert not _probe()
