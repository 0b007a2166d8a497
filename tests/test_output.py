"""Output a user opens elsewhere: the XDMF sidecar, restart, info, the config reference."""

import json
import os
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

import cfddem_jax as cd
from cfddem_jax import casefile, cli, output

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(args, capsys):
    code = cli.main(args)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def cloud_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cloud") / "run.h5"
    assert cli.main(["run", "small-cloud", "--out", str(path), "--quiet", "--t-end", "0.1",
                     "--set", "particles.count=40"]) == 0
    return path


def _resolve(item, folder):
    """Values of an XDMF DataItem: XML text, an HDF reference, or a HyperSlab of one (XDMF 2 spec)."""
    dims = tuple(int(x) for x in item.get("Dimensions").split())
    if item.get("ItemType") == "HyperSlab":
        sel, src = list(item)
        s = np.array(sel.text.split(), int).reshape(3, -1)
        data = _resolve(src, folder)
        index = tuple(slice(a, a + c * st, st) for a, st, c in zip(s[0], s[1], s[2]))
        return data[index].reshape(dims)
    if item.get("Format") == "HDF":
        name, dataset = item.text.strip().split(":")
        with h5py.File(os.path.join(folder, name), "r") as f:
            data = f[dataset][()]
        assert data.shape == dims
        return data
    return np.array(item.text.split(), float).reshape(dims)


def test_xdmf_sidecar_describes_every_frame(cloud_file):
    data = output.read(str(cloud_file))
    tree = ET.parse(str(cloud_file).replace(".h5", ".xdmf"))
    series = tree.getroot().find("Domain/Grid")
    assert series.get("CollectionType") == "Temporal"
    frames = series.findall("Grid")
    assert len(frames) == len(data["time"]) == 3
    cfg = json.loads(data["attrs"]["config"])
    nx, ny, nz = cfg["domain"]["cells"]
    folder = os.path.dirname(str(cloud_file))
    for k, frame in enumerate(frames):
        assert float(frame.find("Time").get("Value")) == pytest.approx(data["time"][k])
        part, fl = frame.findall("Grid")
        np.testing.assert_array_equal(_resolve(part.find("Geometry/DataItem"), folder),
                                      data["particles/position"][k])
        attrs = {a.get("Name"): _resolve(a.find("DataItem"), folder) for a in part.findall("Attribute")}
        np.testing.assert_array_equal(attrs["velocity"], data["particles/velocity"][k])
        np.testing.assert_array_equal(attrs["radius"], data["radius"])
        assert set(np.unique(attrs["size_class"])) <= {0, 1, 2, 3} and attrs["size_class"].max() == 3
        assert fl.find("Topology").get("Dimensions") == f"{nz + 1} {ny + 1} {nx + 1}"
        spacing = _resolve(fl.findall("Geometry/DataItem")[1], folder)
        np.testing.assert_allclose(spacing, [0.05, 0.05, 0.05])
        cells = {a.get("Name"): _resolve(a.find("DataItem"), folder) for a in fl.findall("Attribute")}
        np.testing.assert_array_equal(cells["eps"], data["fluid/eps"][k].T)
        np.testing.assert_array_equal(cells["p"], data["fluid/p"][k].T)
        # Cell-centred u is the mean of the two faces of each cell (walls on every side here).
        uz = 0.5 * (data["fluid/u_z"][k][:, :, 1:] + data["fluid/u_z"][k][:, :, :-1])
        np.testing.assert_allclose(cells["u"][..., 2], uz.T, rtol=1e-6, atol=1e-9)


def test_restart_is_bit_identical_and_grows_the_file(tmp_path, capsys):
    whole, part = tmp_path / "whole.h5", tmp_path / "part.h5"
    common = ["--quiet", "--set", "particles.count=30"]
    assert _run(["run", "small-cloud", "--out", str(whole), "--t-end", "0.2"] + common, capsys)[0] == 0
    assert _run(["run", "small-cloud", "--out", str(part), "--t-end", "0.1"] + common, capsys)[0] == 0
    assert len(output.read(str(part))["time"]) == 3
    code, out, err = _run(["run", "--restart", str(part), "--t-end", "0.2", "--quiet", "--json"], capsys)
    assert code == 0, err
    a, b = output.read(str(whole)), output.read(str(part))
    assert len(b["time"]) == len(a["time"]) == 5
    for name in output.SERIES:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    np.testing.assert_array_equal(a["time"], b["time"])
    assert json.loads(b["attrs"]["config"])["time"]["t_end"] == 0.2
    assert len(ET.parse(str(part).replace(".h5", ".xdmf")).getroot().find("Domain/Grid")) == 5


def test_restart_errors_are_one_line(tmp_path, capsys, cloud_file):
    code, _, err = _run(["run", "--restart", str(cloud_file), "--t-end", "0.05", "--quiet"], capsys)
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("cfddem: error: --t-end 0.05: must be later than the file's last frame at t = 0.1 s"), err
    assert "pass --t-end" not in err  # it was passed
    code, _, err = _run(["run", "--restart", str(cloud_file), "--quiet"], capsys)
    assert code == 2 and err.count("\n") == 1 and "is complete" in err and "pass a later --t-end" in err, err
    code, _, err = _run(["run", "--restart", str(cloud_file), "--set", "fluid.mu=1"], capsys)
    assert code == 2 and "--restart" in err and err.count("\n") == 1
    code, _, err = _run(["run", "--restart", str(tmp_path / "none.h5")], capsys)
    assert code == 2 and "no such file" in err


def test_incompatible_file_version_is_named(tmp_path, capsys, cloud_file):
    old = tmp_path / "old.h5"
    with h5py.File(cloud_file, "r") as src, h5py.File(old, "w") as dst:
        for key in src:
            src.copy(key, dst)
        dst.attrs.update(dict(src.attrs))
        dst.attrs["format_version"] = 99
    code, _, err = _run(["info", str(old)], capsys)
    assert code == 2 and "format 99" in err and err.count("\n") == 1


def test_info_describes_the_file(cloud_file, capsys):
    code, out, _ = _run(["info", str(cloud_file)], capsys)
    assert code == 0
    assert "case: small-cloud" in out and "particles: 40" in out and "frames: 3" in out and "0.1 s" in out
    assert "written by cfddem 0.1.0" in out
    assert "substeps=50, drag explicit, model A, scheme monolithic" in out


def test_config_reference_is_current():
    # docs/config-reference.md is generated (`cfddem reference`); regenerate it when this fails.
    with open(os.path.join(ROOT, "docs", "config-reference.md")) as f:
        assert f.read() == casefile.reference_markdown()


def test_two_forced_runs_on_one_output_keep_every_result(tmp_path):
    # Two --force runs on one output at once: each writes its own partial file, the first to finish
    # replaces the file both found, and the second, finding it replaced, keeps its frames beside it.
    cfg = cd.cases.get("single-sphere")
    state = cd.init(cfg)[0]
    path = str(tmp_path / "same.h5")
    with output.Writer(path, cfg, state) as first:
        first.append(state)
    good = output.read(path)["time"].shape[0]
    a = output.Writer(path, cfg, state, force=True)
    b = output.Writer(path, cfg, state, force=True)
    assert a.written_path != b.written_path and path not in (a.written_path, b.written_path)
    for _ in range(3):
        a.append(state)
        b.append(state)
    b.append(state)
    a.close()
    assert not a.displaced and a.written_path == path
    assert output.read(path)["time"].shape[0] == 3 != good
    b.close()
    assert b.displaced and b.written_path.endswith(".partial")
    assert output.read(path)["time"].shape[0] == 3  # the first run's result stands
    assert output.read(b.written_path)["time"].shape[0] == 4  # and the second's is kept whole


def test_a_run_that_finds_its_free_name_taken_writes_beside_it(tmp_path):
    cfg = cd.cases.get("single-sphere")
    state = cd.init(cfg)[0]
    path = str(tmp_path / "new.h5")
    a = output.Writer(path, cfg, state)  # created exclusively
    a.append(state)
    with pytest.raises(output.OutputError, match="already exists"):
        output.Writer(path, cfg, state)
    b = output.Writer(path, cfg, state, force=True)
    b.append(state)
    a.append(state)
    b.close()  # the file it found is still being written by the other run: not replaced
    assert b.displaced and os.path.exists(b.written_path)
    a.close()
    assert output.read(path)["time"].shape[0] == 2


# ---------------------------------------------------------------------------
# the run's output paths: the HDF5 file and its sidecar, checked before any computing


def _one_line(err):
    lines = [line for line in err.strip().splitlines() if line.strip()]
    return len(lines) == 1 and "Traceback" not in err


def _no_computing(monkeypatch):
    from cfddem_jax import simulation

    monkeypatch.setattr(simulation, "init", lambda *a, **k: pytest.fail("computing started"))


def _written_file(path, frames=1):
    """A small result file written through Writer (no simulation)."""
    cfg = cd.with_updates(cd.cases.get("single-sphere"), {"output.path": str(path)})
    state = cd.init(cfg)[0]
    with output.Writer(str(path), cfg, state) as w:
        for _ in range(frames):
            w.append(state)
    return cfg, state


SHORT_RUN = ["run", "single-sphere", "--t-end", "0.02", "--quiet"]


def test_an_output_path_that_is_a_folder_is_refused_at_once(tmp_path, capsys, monkeypatch):
    _no_computing(monkeypatch)
    folder = tmp_path / "d"
    folder.mkdir()
    for force in ([], ["--force"]):
        code, _, err = _run(SHORT_RUN + ["--out", str(folder)] + force, capsys)
        assert code == 2 and _one_line(err) and f"--out {folder}: is a folder" in err, err
        assert "already exists" not in err
    assert os.listdir(folder) == []


def test_an_xdmf_output_path_is_refused_naming_the_option(tmp_path, capsys, monkeypatch):
    _no_computing(monkeypatch)
    for name in ("r.xdmf", "R.XDMF"):
        out = tmp_path / name
        code, _, err = _run(SHORT_RUN + ["--out", str(out)], capsys)
        assert code == 2 and _one_line(err) and f"--out {out}:" in err and "sidecar" in err, err
        assert not out.exists()
    cfg = cd.cases.get("single-sphere")
    with pytest.raises(output.OutputError, match="sidecar"):  # refused before the state is looked at
        output.Writer(str(tmp_path / "w.xdmf"), cfg, None)
    assert os.listdir(tmp_path) == []


def test_an_output_that_is_not_a_regular_file_is_never_replaced(tmp_path, capsys, monkeypatch):
    import socket
    import stat

    _no_computing(monkeypatch)
    nodes = {}
    os.mkfifo(tmp_path / "pipe.h5")
    nodes["pipe.h5"] = stat.S_ISFIFO
    if os.geteuid() == 0:  # a device like /dev/null (only root may make one)
        os.mknod(tmp_path / "null.h5", stat.S_IFCHR | 0o666, os.makedev(1, 3))
        nodes["null.h5"] = stat.S_ISCHR
    sock = None
    if len(str(tmp_path / "sock.h5")) < 100:  # a socket's path is short
        sock = socket.socket(socket.AF_UNIX)
        sock.bind(str(tmp_path / "sock.h5"))
        nodes["sock.h5"] = stat.S_ISSOCK
    os.mkfifo(tmp_path / "side.xdmf")  # a sidecar that is a pipe
    nodes["side.xdmf"] = stat.S_ISFIFO
    try:
        before = {name: os.lstat(tmp_path / name).st_ino for name in nodes}
        for name in [n for n in nodes if n.endswith(".h5")] + ["side.h5"]:
            code, _, err = _run(SHORT_RUN + ["--out", str(tmp_path / name), "--force"], capsys)
            assert code == 2 and _one_line(err) and "not a regular file" in err and "even with --force" in err, err
        for name, kind in nodes.items():
            st = os.lstat(tmp_path / name)
            assert kind(st.st_mode) and st.st_ino == before[name], name
        assert sorted(os.listdir(tmp_path)) == sorted(nodes)
    finally:
        if sock is not None:
            sock.close()


def test_forced_output_on_a_symlink_replaces_the_link_not_its_target(tmp_path):
    # Decided: a symbolic link is treated like a file: it needs --force, and the new file then takes
    # the link's place; the file it named is left as it was.
    target = tmp_path / "target.h5"
    cfg, state = _written_file(target)
    target_bytes = target.read_bytes()
    link = tmp_path / "link.h5"
    link.symlink_to(target)
    with pytest.raises(output.OutputError, match="already exists"):
        output.Writer(str(link), cfg, state)
    with output.Writer(str(link), cfg, state, force=True) as w:
        w.append(state)
        w.append(state)
    assert not link.is_symlink() and output.read(str(link))["time"].shape[0] == 2
    assert target.read_bytes() == target_bytes
    dangling = tmp_path / "dangling.h5"
    dangling.symlink_to(tmp_path / "nowhere.h5")
    with pytest.raises(output.OutputError, match="already exists"):
        output.Writer(str(dangling), cfg, state)
    assert dangling.is_symlink() and not (tmp_path / "nowhere.h5").exists()


def test_the_sidecar_is_part_of_the_output(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "r.xdmf").write_text("mine")
    code, _, err = _run(SHORT_RUN + ["--out", "r.h5"], capsys)
    assert code == 2 and _one_line(err) and "r.xdmf" in err and "already exists" in err and "--force" in err, err
    assert (tmp_path / "r.xdmf").read_text() == "mine" and not (tmp_path / "r.h5").exists()
    # Without --out the next free name is one whose .h5 and .xdmf are both free.
    (tmp_path / "cfddem-out.xdmf").write_text("mine")
    (tmp_path / "cfddem-out-2.xdmf").write_text("mine")
    code, out, err = _run(["run", "single-sphere", "--t-end", "0.02"], capsys)
    assert code == 0, err
    assert "cfddem-out.xdmf exists (kept); writing cfddem-out-3.h5" in err
    assert "to cfddem-out-3.h5" in out and output.read("cfddem-out-3.h5")["time"].shape[0] == 2
    assert not os.path.exists("cfddem-out.h5") and not os.path.exists("cfddem-out-2.h5")
    assert (tmp_path / "cfddem-out.xdmf").read_text() == (tmp_path / "cfddem-out-2.xdmf").read_text() == "mine"
    # A sidecar that is a folder is refused before computing, even with --force.
    (tmp_path / "q.xdmf").mkdir()
    _no_computing(monkeypatch)
    for force in ([], ["--force"]):
        code, _, err = _run(SHORT_RUN + ["--out", "q.h5"] + force, capsys)
        assert code == 2 and _one_line(err) and "q.xdmf" in err and "is a folder" in err and ".tmp" not in err, err
    assert not os.path.exists("q.h5") and os.listdir("q.xdmf") == []
    # and a Writer used directly refuses a taken sidecar the same way
    cfg = cd.cases.get("single-sphere")
    with pytest.raises(output.OutputError, match="r.xdmf"):
        output.Writer("r.h5", cfg, None)
    assert not os.path.exists("r.h5")


def test_info_on_a_file_being_written_says_so(tmp_path, capsys, monkeypatch):
    import subprocess
    import sys

    monkeypatch.delenv("HDF5_USE_FILE_LOCKING", raising=False)
    path = tmp_path / "w.h5"
    _written_file(path)
    # Another process holds it open for writing, as a run does.
    writer = subprocess.Popen([sys.executable, "-c", "import sys, h5py\nf = h5py.File(sys.argv[1], 'a')\n"
                               "print('open', flush=True)\nsys.stdin.read()\n", str(path)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                              env={k: v for k, v in os.environ.items() if k != "HDF5_USE_FILE_LOCKING"})
    try:
        assert writer.stdout.readline().strip() == "open"
        code, _, err = _run(["info", str(path)], capsys)
    finally:
        writer.stdin.close()
        writer.wait(timeout=60)
    assert code == 2 and _one_line(err) and "being written by another process" in err, err
    assert "HDF5_USE_FILE_LOCKING=FALSE" in err and "errno" not in err and str(path) in err
    code, out, _ = _run(["info", str(path)], capsys)  # once it is closed
    assert code == 0 and "frames: 1" in out


def test_a_config_attribute_that_is_not_json_is_named(tmp_path, capsys):
    path = tmp_path / "bad.h5"
    _written_file(path, frames=2)
    with h5py.File(path, "a") as f:
        f.attrs["config"] = "{not json"
    png = tmp_path / "bad.png"
    for args in (["info", str(path)], ["run", "--restart", str(path), "--t-end", "1", "--quiet"],
                 ["plot", str(path), "--out", str(png)], ["plot", str(path), "--movie", str(tmp_path / "m.gif")]):
        code, _, err = _run(args, capsys)
        assert code == 2 and _one_line(err), (args, err)
        assert err.startswith(f"cfddem: error: {path}: its config attribute is not valid JSON ("), (args, err)
    with pytest.raises(output.OutputError, match="not valid JSON"):
        output.read_config(str(path))
    assert sorted(os.listdir(tmp_path)) == ["bad.h5", "bad.xdmf"]
    # JSON that is not a configuration object: one line too
    for text in ("[1, 2]", "{}"):
        with h5py.File(path, "a") as f:
            f.attrs["config"] = text
        code, _, err = _run(["info", str(path)], capsys)
        assert code == 2 and _one_line(err) and str(path) in err and "config" in err, (text, err)
