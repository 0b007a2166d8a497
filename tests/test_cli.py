"""The cfddem command: cases, run, --set, --json, output safety, interrupted runs."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import h5py
import numpy as np
import pytest

from cfddem_jax import cli, output

SHORT = ["--set", "time.t_end=0.04"]


def run_cli(args, capsys):
    code = cli.main(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_cases_lists_one_line_each(capsys):
    code, out, _ = run_cli(["cases"], capsys)
    assert code == 0
    lines = out.strip().splitlines()
    assert any(line.startswith("small-cloud ") and "(default)" in line for line in lines)
    assert any(line.startswith("single-sphere ") for line in lines)


def test_run_json_summary_and_hdf5(tmp_path, capsys):
    out_file = tmp_path / "sphere.h5"
    code, out, err = run_cli(["run", "single-sphere", "--out", str(out_file), "--json", "--quiet",
                              "--set", "fluid.mu=0.0185", "--t-end", "0.1"], capsys)
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    for key in ("terminal_velocity", "reynolds", "analytic_terminal_velocity"):
        assert isinstance(summary[key], float)
    assert str(out_file) in out
    with h5py.File(out_file, "r") as f:
        n = f["time"].shape[0]
        assert n == 6  # t = 0 and every 0.02 s up to 0.1 s
        assert f["particles/position"].shape == (n, 1, 3)
        assert f["particles/velocity"].shape == (n, 1, 3)
        assert f["fluid/u_x"].shape == (n, 3, 2, 8) and f["fluid/eps"].shape == (n, 2, 2, 8)
        assert json.loads(f.attrs["config"])["fluid"]["mu"] == 0.0185
        assert f.attrs["cfddem_version"]
        np.testing.assert_allclose(f["time"][:], np.arange(n) * 0.02, atol=1e-6)


def test_existing_output_is_not_overwritten(tmp_path, capsys):
    out_file = tmp_path / "keep.h5"
    out_file.write_bytes(b"precious")
    code, _, err = run_cli(["run", "single-sphere", "--out", str(out_file), "--quiet"] + SHORT, capsys)
    assert code == 2
    assert err.count("\n") == 1 and "--force" in err and "Traceback" not in err
    assert out_file.read_bytes() == b"precious"
    code, _, err = run_cli(["run", "single-sphere", "--out", str(out_file), "--quiet", "--force"] + SHORT, capsys)
    assert code == 0, err
    assert output.read(str(out_file))["time"].shape[0] >= 2
    assert sorted(os.listdir(tmp_path)) == ["keep.h5", "keep.xdmf"]  # no partial file left beside it


@pytest.mark.parametrize("setting,key", [
    ("particles.radius=-1", "particles.radius"), ("drag.law=magic", "drag.law"), ("time.dt=x", "time.dt"),
    ("coupling.substeps=1", "coupling.substeps"), ("nope.key=1", "nope.key"), ("fluid.mu", "fluid.mu"),
])
def test_bad_set_is_one_line_naming_the_key(tmp_path, capsys, setting, key):
    code, out, err = run_cli(["run", "single-sphere", "--out", str(tmp_path / "x.h5"), "--set", setting], capsys)
    assert code == 2
    assert err.startswith("cfddem: error: ") and err.count("\n") == 1
    assert key in err
    assert not (tmp_path / "x.h5").exists()


def test_bad_value_from_the_shell_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "cfddem_jax.cli", "run", "--set", "fluid.mu=-1",
                           "--out", str(tmp_path / "x.h5")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["cfddem: error: fluid.mu = -1.0: must be a finite number > 0 Pa s (at most 1e8)"]


def test_killed_run_leaves_a_readable_file(tmp_path):
    # Kill -9 a run once it has written a few frames: the file must open and hold complete frames.
    out_file = tmp_path / "killed.h5"
    proc = subprocess.Popen([sys.executable, "-m", "cfddem_jax.cli", "run", "small-cloud", "--out", str(out_file),
                             "--t-end", "5"], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    seen = []

    def watch():
        buf = b""
        while True:
            ch = proc.stderr.read(1)
            if not ch:
                return
            buf += ch
            seen.append(buf.count(b"t=0."))

    threading.Thread(target=watch, daemon=True).start()
    deadline = time.time() + 240
    while time.time() < deadline and (not seen or seen[-1] < 3):
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    data = output.read(str(out_file))
    n = len(data["time"])
    assert n >= 3
    assert data["particles/position"].shape == (n, 150, 3)
    assert np.all(np.isfinite(data["particles/position"]))
    assert np.all(np.diff(data["time"]) > 0)


def test_info_and_bad_paths(tmp_path, capsys):
    code, _, err = run_cli(["info", str(tmp_path / "missing.h5")], capsys)
    assert code == 2 and "no such file" in err
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    code, _, err = run_cli(["info", str(junk)], capsys)
    assert code == 2 and "not a readable HDF5 file" in err and err.count("\n") == 1


def test_the_main_command_repeated_writes_the_next_free_name(tmp_path, capsys, monkeypatch):
    # README's `cfddem run`, twice: the second run keeps the first's result and says where it writes.
    monkeypatch.chdir(tmp_path)
    short = ["run", "single-sphere", "--t-end", "0.02"]
    assert cli.main(short + ["--quiet"]) == 0
    first = output.read("cfddem-out.h5")["time"].shape[0]
    capsys.readouterr()
    assert cli.main(short) == 0
    out, err = capsys.readouterr()
    assert "cfddem-out.h5 exists (kept); writing cfddem-out-2.h5" in err
    assert "to cfddem-out-2.h5" in out
    assert output.read("cfddem-out.h5")["time"].shape[0] == first and os.path.exists("cfddem-out-2.xdmf")
    assert cli.main(short + ["--quiet"]) == 0 and os.path.exists("cfddem-out-3.h5")


def test_the_printed_summary_says_its_units(tmp_path, capsys):
    from cfddem_jax import cases

    assert cli.main(["run", "small-cloud", "--set", "particles.count=20", "--t-end", "0.02", "--out",
                     str(tmp_path / "c.h5"), "--quiet"]) == 0
    lines = [line.strip() for line in capsys.readouterr().out.splitlines() if line.startswith("  ")]
    printed = dict(line.split(": ", 1) for line in lines)
    assert set(printed) <= set(cases.SUMMARY_UNITS) and "cloud_mean_velocity" in printed
    assert printed["time"].endswith(" s") and printed["cloud_drop"].endswith(" m")
    assert printed["final_fall_velocity"].endswith(" m/s") and printed["wall_time_s"].endswith(" s")
    assert not printed["particles"].endswith(("s", "m"))  # a count has none
