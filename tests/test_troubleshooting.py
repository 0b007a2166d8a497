"""The troubleshooting table of docs/user-guide.md: inputs a user can get wrong, each refused before
anything is computed, with one line on stderr that names the field or option and what is allowed,
and no file left behind. (The faults that need a run, a signal or a full disk have their tests
beside the code they check; the table names them.)"""

import os

import h5py
import pytest

from calibrate import cli as calibrate_cli
from cfddem_jax import calibration as cal, cli


def one_line(err):
    lines = [line for line in err.strip().splitlines() if line.strip()]
    return len(lines) == 1 and "Traceback" not in err


@pytest.fixture(scope="module")
def sphere_toml(tmp_path_factory):
    """The single-sphere case as `cfddem show` writes it (its keys, set or commented)."""
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(["show", "single-sphere"]) == 0
    return out.getvalue()


def _edited(text, old_start, new_line):
    """``text`` with the line starting ``old_start`` replaced by ``new_line``."""
    lines = text.splitlines()
    hits = [i for i, line in enumerate(lines) if line.startswith(old_start)]
    assert hits, old_start
    lines[hits[0]] = new_line
    return "\n".join(lines) + "\n"


# (row of the table, the edit of the case file: (line start, new line) or raw text, words of the error)
CASE_FILES = [
    (1, "APPEND:[bogus]\nx = 1\n", "bogus.x = 1: unknown section"),
    (3, ("rho = 1000.0", "rho = true"), "fluid.rho = True: must be a finite number > 0 kg/m^3"),
    (4, ("mu = ", "mu = { value = 1 }"), "fluid.mu = {'value': 1}: must be a finite number > 0"),
    (5, ("mu = ", "mu = 0.0185\nmu = 0.02"), "not valid TOML: Cannot overwrite a value"),
    (6, ("mu = ", "mu = 0.0185 = 3"), "not valid TOML"),
    (7, "BYTES", "not a text file (a TOML case file was expected)"),
    (9, ("mu = ", "mu = inf"), "fluid.mu = inf: must be a finite number > 0"),
    (10, ("rho = 2500.0", "rho = nan"), "particles.rho = nan: must be a finite number > 0"),
    (11, ("mu = ", "mu = -0.0"), "fluid.mu = -0.0: must be a finite number > 0"),
    (12, ("mu = ", "mu = 1e-300"), "fluid.mu = 1e-300: float32 cannot hold it"),
    (13, ("size = ", "size = [0.08, 0.08]"), "domain.size = (0.08, 0.08): must be a tuple of 3 numbers"),
    (14, ("positions = ", "positions = [[0.04, 0.04, 0.5]]"), "must lie inside the domain [0, 0.32] along axis z"),
    (15, ("positions = ", "positions = [[0.04, 0.04]]"), "particles.positions = 'entry 0: (0.04, 0.04)': must be 3"),
    (16, ("positions = ", "positions = [[0.04, 0.04, 0.3]]\nvelocities = [[0, 0, 0], [0, 0, 0]]"),
     "particles.velocities = '2 entries': must have one entry per position (1)"),
    (17, ("mu = ", "muu = 3"), "fluid.muu = 3: unknown key; known keys in this section"),
    (18, ("cells = ", "cells = [2.5, 2, 8]"), "domain.cells"),
    (19, ("gravity = ", 'gravity = "down"'), "gravity = 'down'"),
    (20, ("positions = ", "positions = [[nan, 0.04, 0.2]]"), "particles.positions"),
    (21, ("positions = ", "positions = []"), "particles.count = 0: must be >= 1 for cfddem run"),
    (22, ("t_end = ", "t_end = -1"), "time.t_end = -1: must be a finite number > 0 s"),
]


@pytest.mark.parametrize("row,edit,words", CASE_FILES, ids=[f"row{r}" for r, _, _ in CASE_FILES])
def test_case_file_edges(row, edit, words, sphere_toml, tmp_path, capsys):
    path = tmp_path / "case.toml"
    if edit == "BYTES":
        path.write_bytes(sphere_toml.encode() + b"# caf\xe9 \xff\n")
    elif isinstance(edit, str):
        path.write_text(sphere_toml + edit[len("APPEND:"):])
    else:
        path.write_text(_edited(sphere_toml, *edit))
    out = tmp_path / "r.h5"
    code = cli.main(["run", str(path), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and words in err, err
    assert not out.exists()


def test_a_case_file_that_is_a_folder(tmp_path, capsys):  # row 8
    folder = tmp_path / "dir.toml"
    folder.mkdir()
    assert cli.main(["run", str(folder), "--out", str(tmp_path / "r.h5")]) == 2
    err = capsys.readouterr().err
    assert one_line(err) and "cannot read the case file: Is a directory" in err


SETS = [
    (24, ["--set", "fluid.mu"], "--set 'fluid.mu': expected KEY=VALUE"),
    (25, ["--set", "fluid.mu="], "fluid.mu = '': must be a number"),
    (28, ["--set", "bogus.x=1"], "bogus.x = '1': unknown key"),
    (29, ["--set", "packed_bed.voidage=0.5"], "packed_bed.voidage = '0.5': unknown key"),
    (30, ["--set", "fluid.mu==0.02"], "fluid.mu = '=0.02': must be a number"),
    (31, ["--set", "fluid.mu=abc"], "fluid.mu = 'abc': must be a number"),
    (32, ["--set", "time.dt=1"], "exceeds the contact-time limit"),
    (35, ["--t-end", "-1"], "time.t_end = -1.0: must be a finite number > 0 s"),
    (35, ["--t-end", "nan"], "time.t_end = nan: must be a finite number > 0 s"),
    (37, ["--set", "coupling.substeps=0"], "coupling.substeps = 0: must be an integer >= 1"),
    (38, ["--set", "domain.cells=(0,2,8)"], "domain.cells = (0, 2, 8): each must be an integer >= 2"),
    (39, ["--set", "domain.size=(0.08,0,0.32)"], "domain.size = (0.08, 0, 0.32): each must be a finite number > 0"),
    (42, ["--set", "coupling.two_way=maybe"], "coupling.two_way = 'maybe': must be true or false"),
    (156, [], "case = 'nope': unknown case; built-in cases"),
]


@pytest.mark.parametrize("row,args,words", SETS, ids=[f"row{r}-{i}" for i, (r, _, _) in enumerate(SETS)])
def test_set_edges(row, args, words, tmp_path, capsys):
    case = "nope" if row == 156 else "single-sphere"
    out = tmp_path / "r.h5"
    code = cli.main(["run", case, *args, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and words in err, err
    assert not out.exists()


def test_more_spheres_than_fit_are_refused_at_once(tmp_path, capsys):  # rows 40, 41
    for count in ("10000000", "1e7"):
        code = cli.main(["run", "small-cloud", "--set", f"particles.count={count}", "--out", str(tmp_path / "r.h5")])
        err = capsys.readouterr().err
        assert code == 2 and one_line(err) and "particles.count = 10000000: at most" in err and "fit in" in err, err


DATA = "voidage,settling_velocity\n0.7,0.03\n0.8,0.05\n"
PROPS = ["--radius", "1e-3", "--rho-p", "2500", "--rho-f", "1000", "--mu", "0.02"]
FITS = [
    (102, "voidage,settling_velocity\n0.7,-0.0395\n", [], "-0.0395 must be positive"),
    (103, "voidage,settling_velocity\n1.0,0.03\n", [], "must be in [0.4, 1)"),
    (104, "voidage,speed\n0.7,0.03\n", [], "required column missing; the header has voidage, speed"),
    (104, "voidage,settling_velocity,colour\n0.7,0.03,red\n", [], "unknown column"),
    (105, "voidage,settling_velocity\n0.7,\n", [], "'' is not a number"),
    (105, "voidage,settling_velocity\n0.7\n", [], "1 fields, the header has 2"),
    (106, "voidage,settling_velocity,weight\n0.7,0.03,0\n", [], "the weights add up to 0"),
    (107, "voidage,settling_velocity\n", [], "no data rows after the header"),
    (107, "", [], "no header row"),
    (107, "voidage;settling_velocity\n0.7;0.03\n", [], "required column missing; the header has voidage;"),
    (108, "voidage,voidage,settling_velocity\n0.6,0.7,0.03\n", [], "named twice in the header"),
    (109, DATA, ["--iterations", "0"], "--iterations 0: must be >= 1"),
    (109, DATA, ["--starts", "0"], "--starts 0: must be >= 1"),
    (110, DATA, ["--fit", "a,zz"], "zz"),
    (110, DATA, ["--law", "foo"], "foo"),
    (111, DATA, ["--init", "a=-3"], "drag.a = -3.0: must be"),
    (111, DATA, ["--init", "q=3"], "q"),
    (111, DATA, ["--init", "a"], "expected NAME=NUMBER"),
    (112, DATA, ["--spheres", "7"], "--spheres = 7: must be a multiple of cells^3 = 8"),
    (112, DATA, ["--replicas", "0"], "--replicas = 0: must be an integer >= 1"),
    (112, DATA, ["--lr", "-1"], "--lr"),
]


@pytest.mark.parametrize("row,text,args,words", FITS, ids=[f"row{r}-{i}" for i, (r, _, _, _) in enumerate(FITS)])
def test_calibration_data_and_option_edges(row, text, args, words, tmp_path, capsys, monkeypatch):
    data = tmp_path / "data.csv"
    data.write_text(text)
    monkeypatch.setattr(cal, "problem", lambda *a, **k: pytest.fail("computing started"))
    monkeypatch.setattr(cal, "balance_model", lambda *a, **k: pytest.fail("computing started"), raising=False)
    out = tmp_path / "fit.json"
    code = calibrate_cli.main(["fit", "--data", str(data), *(PROPS if "radius" not in text else []), *args,
                               "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and words in err, err
    assert not out.exists()


def test_a_fit_whose_out_is_a_folder_or_whose_data_is_missing(tmp_path, capsys):  # row 113
    (tmp_path / "d").mkdir()
    data = tmp_path / "data.csv"
    data.write_text(DATA)
    assert calibrate_cli.main(["fit", "--data", str(data), *PROPS, "--out", str(tmp_path / "d")]) == 2
    assert "is a folder, not a file" in capsys.readouterr().err
    assert calibrate_cli.main(["fit", "--data", str(tmp_path / "none.csv"), *PROPS]) == 2
    assert "cannot read: No such file or directory" in capsys.readouterr().err


def _broken_files(tmp_path):
    truncated = tmp_path / "truncated.h5"
    with h5py.File(truncated, "w") as f:
        f.create_dataset("x", data=list(range(10000)))
    truncated.write_bytes(truncated.read_bytes()[:5000])
    text = tmp_path / "text.h5"
    text.write_text("not hdf5\n")
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f.create_dataset("time", data=[0.0])
    return {"truncated": (truncated, "is not a readable HDF5 file"), "text": (text, "is not a readable HDF5 file"),
            "empty": (empty, "is not a readable HDF5 file"), "foreign": (foreign, "is not a cfddem output file")}


@pytest.mark.parametrize("kind", ["truncated", "text", "empty", "foreign"])
def test_info_plot_and_restart_of_a_file_that_is_not_a_run(kind, tmp_path, capsys):  # rows 124, 131
    path, words = _broken_files(tmp_path)[kind]
    for args in (["info", str(path)], ["plot", str(path), "--out", str(tmp_path / "p.png")],
                 ["run", "--restart", str(path)]):
        code = cli.main(args)
        err = capsys.readouterr().err
        assert code == 2 and one_line(err) and words in err, (args, err)
    assert not (tmp_path / "p.png").exists()


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("run") / "s.h5"
    assert cli.main(["run", "single-sphere", "--t-end", "0.02", "--out", str(path), "--quiet"]) == 0
    return path


@pytest.mark.parametrize("row,args,words", [
    (125, ["--time", "-1"], "outside the file's frames"),
    (125, ["--time", "99"], "outside the file's frames"),
    (125, ["--time", "nan"], "expected a finite time"),
    (126, ["--color", "mass"], "color = 'mass': allowed values are 'radius', 'speed'"),
    (126, ["--background", "pressure"], "background = 'pressure': allowed values are 'eps', 'speed'"),
    (126, ["--movie", "m.avi"], "m.avi"),
])
def test_plot_option_edges(row, args, words, run_file, tmp_path, capsys):
    args = [a if a != "m.avi" else str(tmp_path / "m.avi") for a in args]
    code = cli.main(["plot", str(run_file), *args, "--out", str(tmp_path / "p.png")])
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and words in err, err
    assert not (tmp_path / "p.png").exists()


@pytest.mark.parametrize("row,args,words", [
    (137, ["--restart", "RUN", "--set", "fluid.mu=1"], "only --t-end, --json and --quiet may be given with it"),
    (137, ["--restart", "RUN", "--dem", "own"], "--restart continues a monolithic run only"),
    (138, ["--restart", "MISSING"], "no such file"),
])
def test_restart_option_edges(row, args, words, run_file, tmp_path, capsys):
    args = [str(run_file) if a == "RUN" else str(tmp_path / "none.h5") if a == "MISSING" else a for a in args]
    code = cli.main(["run", *args])
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and words in err, err


@pytest.mark.parametrize("row,args,words", [
    (140, ["sweep", "single-sphere", "--replicas", "0"], "--replicas 0: must be >= 1"),
    (144, ["sweep", "single-sphere", "--set", "fluid.mu=0.01,-1"], "fluid.mu = -1.0: must be a finite number > 0"),
    (144, ["sweep", "single-sphere", "--set", "drag.law=stokes,gidaspow"], "drag.law"),
    (144, ["sweep", "single-sphere", "--set", "domain.cells=2"], "domain.cells"),
    (147, ["validate", "--only", "foo"], "--only foo: unknown section"),
    (152, ["bench", "dem", "--particles", "0"], "--particles 0: must be >= 2"),
    (152, ["bench", "dem", "--particles", "100", "--steps", "0"], "--steps 0: must be >= 1"),
    (152, ["bench", "goldschmidt", "--t-end", "-1"], "--t-end -1: must be positive"),
    (153, ["bench", "dem", "--data", "MISSING"], "no such file"),
    (155, ["show", "nope"], "case = 'nope': unknown case"),
    (133, ["dem-serve", "--bind", "tcp://127.0.0.1:5999", "--timeout=-1"], "--timeout -1.0: must be > 0 seconds"),
])
def test_other_commands_option_edges(row, args, words, tmp_path, capsys):
    args = [str(tmp_path / "none.csv") if a == "MISSING" else a for a in args]
    out = tmp_path / "out"
    code = cli.main([*args, "--out", str(out)] if args[0] in ("sweep", "validate") else args)
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and words in err, err
    assert not out.exists() or not os.listdir(out)


def test_a_sweep_into_a_file_keeps_the_file(tmp_path, capsys):  # row 145
    path = tmp_path / "o"
    path.write_text("keep")
    assert cli.main(["sweep", "single-sphere", "--set", "fluid.mu=0.01,0.02", "--out", str(path)]) == 2
    assert "--out" in capsys.readouterr().err and path.read_text() == "keep"
