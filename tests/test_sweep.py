"""``cfddem sweep``: one batched ensemble equals separate runs, on 1 and on 4 (virtual) devices."""

import contextlib
import io
import json
import os
import subprocess
import sys

import h5py
import pytest

from cfddem_jax import cli

VALUES = ("0.005", "0.01", "0.0185", "0.03")
SHORT = ["--t-end", "0.05"]


def _cli(args, devices=None, cwd=None):
    env = dict(os.environ)
    if devices:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    res = subprocess.run([sys.executable, "-m", "cfddem_jax.cli", *args], capture_output=True, text=True, env=env,
                         cwd=cwd, timeout=600)
    return res.returncode, res.stdout, res.stderr


@pytest.fixture(scope="module")
def separate(tmp_path_factory):
    """Each value as its own ``cfddem run`` (the reference), in this process: the viscosity is a
    traced constant, so the four runs share one compilation."""
    folder = tmp_path_factory.mktemp("runs")
    out = {}
    for value in VALUES:
        stdout = io.StringIO()
        with contextlib.redirect_stdout(stdout):
            code = cli.main(["run", "single-sphere", "--set", f"fluid.mu={value}", *SHORT, "--json", "--quiet",
                             "--out", str(folder / f"{value}.h5")])
        assert code == 0
        out[float(value)] = json.loads(stdout.getvalue().strip().splitlines()[-1])
    return out


@pytest.mark.parametrize("devices", [1, 4])
def test_sweep_members_equal_separate_runs(tmp_path, separate, devices):
    folder = tmp_path / "sweep"
    code, stdout, err = _cli(["sweep", "single-sphere", "--set", "fluid.mu=" + ",".join(VALUES), *SHORT, "--json",
                              "--quiet", "--out", str(folder)], devices=devices)
    assert code == 0, err
    result = json.loads(stdout.strip().splitlines()[-1])
    assert result["devices"] == devices and result["wall_s"] > 0 and result["compile_s"] >= 0
    assert [m["set"] for m in result["members"]] == [{"fluid.mu": float(v)} for v in VALUES]
    for m, member in enumerate(result["members"]):
        ref = separate[member["set"]["fluid.mu"]]
        got = member["summary"]
        for key in ("terminal_velocity", "reynolds", "analytic_terminal_velocity", "max_fluid_speed"):
            assert got[key] == pytest.approx(ref[key], rel=1e-6, abs=1e-12), (m, key)
        path = folder / f"member-{m:03d}.h5"
        assert got["output"] == str(path) and (folder / f"member-{m:03d}.xdmf").exists()
        with h5py.File(path) as f:
            assert f["time"].shape[0] == ref["frames"]
    assert json.loads((folder / "summary.json").read_text())["members"] == result["members"]


def test_sweep_replicas_and_refusals(tmp_path, capsys):
    # In this process: the devices do not matter here.
    folder = tmp_path / "replicas"
    code = cli.main(["sweep", "small-cloud", "--set", "particles.count=20", "--replicas", "2",
                     "--set", "drag.a=3.5,3.7", "--t-end", "0.02", "--set", "output.interval=0.01", "--json",
                     "--quiet", "--out", str(folder)])
    out = capsys.readouterr()
    assert code == 0, out.err
    members = json.loads(out.out.strip().splitlines()[-1])["members"]
    assert [m["set"] for m in members] == [{"drag.a": a, "particles.seed": s} for a in (3.5, 3.7) for s in (0, 1)]
    # Replicas differ (other packings), members of one seed differ only by drag.a.
    assert members[0]["summary"]["cloud_drop"] != members[1]["summary"]["cloud_drop"]
    # Earlier results are not replaced without --force; a key that changes shapes is refused.
    before = (folder / "member-000.h5").stat().st_mtime_ns
    code = cli.main(["sweep", "small-cloud", "--set", "drag.a=3.5,3.7", "--out", str(folder)])
    err = capsys.readouterr().err
    assert code == 2 and "already holds results" in err and err.count("\n") == 1
    assert (folder / "member-000.h5").stat().st_mtime_ns == before
    code = cli.main(["sweep", "small-cloud", "--set", "particles.count=20,30", "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("cfddem: error: particles.count") and err.count("\n") == 1
