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
