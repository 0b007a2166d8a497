"""An ensemble spread over two processes (jax.distributed, two CPU devices each, on this machine)
gives the members of the same ensemble run in one process: four members, one per device, and five,
which the four devices share as a batch padded to eight."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

# The ensemble, run by each of the two processes and, for the reference, in this one.
ENSEMBLE = r"""
import cfddem_jax as cd
cfg = cd.with_updates(cd.cases.get("small-cloud"), {"particles.count": 20, "time.t_end": 0.02,
                                                   "output.interval": 0.01, "precision": "float64"})
state, params = cd.ensemble(cfg, [{"fluid.mu": m} for m in (1e-3, 2e-3, 4e-3, 8e-3, 1.6e-2)[:MEMBERS]])
final, frames = cd.rollout(cd.make_step(cfg), state, params, n_steps=cfg.n_steps, save_every=cfg.save_every)
"""

SCRIPT = r"""
import json, sys
import jax
jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2, process_id=int(sys.argv[2]))
import numpy as np
MEMBERS = int(sys.argv[3])
""" + ENSEMBLE + r"""
from cfddem_jax.step import _host, member_mesh
mine = [int(s.index[0].start or 0) for s in final.position.addressable_shards]
print(json.dumps({"process": jax.process_index(), "devices": int(member_mesh(4).devices.size),
                  "members_here": sorted(mine), "position": np.asarray(_host(final.position)).tolist()}))
"""


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    return env


def _one_process(members):
    """The same ensemble in this process."""
    namespace = {"MEMBERS": members}
    exec(ENSEMBLE, namespace)
    return np.asarray(namespace["final"].position)


@pytest.mark.parametrize("members", [4, 5])
def test_ensemble_over_two_processes_equals_one_process(tmp_path, members):
    script = tmp_path / "members.py"
    script.write_text(SCRIPT)
    address = f"127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen([sys.executable, str(script), address, str(k), str(members)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=_env(2)) for k in range(2)]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
        outs.append(json.loads(out.strip().splitlines()[-1]))
    ref = _one_process(members)
    assert [o["devices"] for o in outs] == [4, 4]  # five members too: every device is used
    if members == 4:
        # Each process advanced its own two members (one per local device) ...
        assert sorted(m for o in outs for m in o["members_here"]) == [0, 1, 2, 3]
        assert all(len(o["members_here"]) == 2 for o in outs)
    # ... and both see every member, equal to the one-process ensemble.
    for o in outs:
        np.testing.assert_allclose(np.asarray(o["position"]), ref, rtol=0, atol=1e-12)
