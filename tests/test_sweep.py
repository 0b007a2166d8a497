"""``cfddem sweep``: one batched ensemble equals separate runs, on 1 and on 4 (virtual) devices (five
members: four devices need the batch padded to eight)."""

import contextlib
import io
import json
import os
import subprocess
import sys

import h5py
import pytest

from cfddem_jax import cli

VALUES = ("0.005", "0.01", "0.0185", "0.03", "0.045")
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
    traced constant, so the runs share one compilation."""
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


@pytest.mark.parametrize("members, devices, used, padded", [
    (5, 4, 4, 8), (4, 4, 4, 4), (3, 4, 3, 3), (7, 8, 7, 7), (9, 8, 8, 16), (1, 8, 1, 1), (16, 1, 1, 16)])
def test_every_device_gets_members(members, devices, used, padded):
    from cfddem_jax.step import member_layout

    assert member_layout(members, devices) == (used, padded)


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


def test_sweep_a_case_parameter_and_a_case_file(tmp_path, capsys):
    # fluidized_bed.velocity_ratio changes only the inlet velocity (traced) at these two ratios: each
    # member builds the case anew, so each gets ratio x Wen & Yu's U_mf. d = 2 mm glass in water:
    # Ar = 117,720, Re_mf = 43.36, U_mf = 0.02168 m/s (by hand, Wen & Yu 1966).
    folder = tmp_path / "bed"
    code = cli.main(["sweep", "fluidized-bed", "--set", "fluidized_bed.velocity_ratio=1.5,3", "--t-end", "0.02",
                     "--out", str(folder), "--quiet", "--json"])
    out = capsys.readouterr().out
    assert code == 0
    members = json.loads(out.strip().splitlines()[-1])["members"]
    assert [m["set"] for m in members] == [{"fluidized_bed.velocity_ratio": 1.5}, {"fluidized_bed.velocity_ratio": 3}]
    for m, ratio in zip(members, (1.5, 3.0)):
        assert m["summary"]["superficial_velocity"] == pytest.approx(ratio * 0.02168, rel=2e-4)
    case = tmp_path / "sphere.toml"
    assert cli.main(["show", "single-sphere"]) == 0
    case.write_text(capsys.readouterr().out)
    code = cli.main(["sweep", str(case), "--set", "fluid.mu=0.05,0.1", "--t-end", "0.02", "--out", str(tmp_path / "f"),
                     "--quiet", "--json"])
    out = capsys.readouterr().out
    assert code == 0 and len(json.loads(out.strip().splitlines()[-1])["members"]) == 2


def test_sweep_refuses_what_cannot_share_one_program(tmp_path, capsys):
    # the side walls change the box: the case parameter is named as the cause
    code = cli.main(["sweep", "fluidized-bed", "--set", "fluidized_bed.sides=periodic,wall", "--out",
                     str(tmp_path / "a"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "cannot differ between ensemble members" in err
    assert "fluidized_bed.sides" in err and "separate" in err
    # a cross product beyond one batched ensemble is refused at once, with its size
    many = ",".join(str(0.01 + 1e-4 * k) for k in range(40))
    code = cli.main(["sweep", "single-sphere", "--set", f"fluid.mu={many}", "--set", f"drag.a={many}",
                     "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "1600 members (40 x 40)" in err and str(cli.MAX_SWEEP_MEMBERS) in err
    assert not (tmp_path / "b").exists()
