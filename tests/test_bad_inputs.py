"""Bad input, interruptions and failing disks: each gives one line naming the key, file, line or
path, exit status 2 (1 for a run stopped or unable to write, 130 for Ctrl-C), and no finished
work is lost and no existing file changed."""

import dataclasses
import json
import os
import signal
import time

import jax.numpy as jnp
import pytest

import cfddem_jax as cd
from calibrate import cli as calibrate_cli
from cfddem_jax import calibration as cal, cli, output, paths

MISSING = "/nonexistent-folder"


def one_line(err):
    lines = [line for line in err.strip().splitlines() if line.strip()]
    return len(lines) == 1 and "Traceback" not in err


def _cal(args, capsys):
    code = calibrate_cli.main(args)
    return code, capsys.readouterr().err


def _cfddem(args, capsys):
    code = cli.main(args)
    return code, capsys.readouterr().err


def _data(tmp_path, text, name="data.csv"):
    path = tmp_path / name
    path.write_text(text) if isinstance(text, str) else path.write_bytes(text)
    return str(path)


PROPS = ["--radius", "1e-3", "--rho-p", "2500", "--rho-f", "1000", "--mu", "0.02"]


@pytest.mark.parametrize("args,words", [
    (["fit", "--data", "DATA", *PROPS, "--out", f"{MISSING}/fit.json"], f"--out {MISSING}/fit.json"),
    (["fit", "--data", "DATA", *PROPS, "--plot", f"{MISSING}/fit.png"], f"--plot {MISSING}/fit.png"),
    (["synth", "--voidage", "0.7", "--out", f"{MISSING}/s.csv"], f"--out {MISSING}/s.csv"),
    (["synth", "--voidage", "", "--out", "OUT"], "--voidage ''"),
    (["synth", "--voidage", "0.7", "--radius", "-1", "--out", "OUT"], "--radius -1: must be a finite number > 0"),
    (["synth", "--voidage", "0.7", "--rho-p", "500", "--rho-f", "1000", "--out", "OUT"], "--rho-p 500: must exceed"),
    (["synth", "--voidage", "0.7", "--set", "drag.a=fast", "--out", "OUT"], "drag.a=fast"),
    (["fit", "--data", "BINARY", *PROPS], "BINARY: not a text file"),
    (["fit", "--data", "ZERO_WEIGHTS", *PROPS], "column 'weight': the weights add up to 0"),
    (["fit", "--data", "HUGE_WEIGHTS", *PROPS], "column 'weight': the weights add up to inf"),
    (["fit", "--data", "DATA", *PROPS, "--spheres", "12"], "--spheres = 12: must be a multiple of cells^3 = 8"),
    (["fit", "--data", "DATA", *PROPS, "--replicas", "0"], "--replicas = 0: must be an integer >= 1"),
    (["fit", "--data", "DATA", *PROPS, "--starts", "0"], "--starts 0: must be >= 1"),
    (["fit", "--data", "DATA", *PROPS, "--fit", ","], "--fit ',': name at least one constant"),
    (["synth", "--voidage", "0.7", "--spheres", "1", "--out", "OUT"], "--spheres = 1: must be an integer >= 2"),
])
def test_calibration_refuses_before_computing(tmp_path, capsys, monkeypatch, args, words):
    monkeypatch.chdir(tmp_path)
    files = {"DATA": _data(tmp_path, "voidage,settling_velocity\n0.7,0.03\n"),
             "BINARY": _data(tmp_path, bytes(range(256)) * 4, "binary.csv"),
             "ZERO_WEIGHTS": _data(tmp_path, "voidage,settling_velocity,weight\n0.7,0.03,0\n0.8,0.04,0\n", "z.csv"),
             "HUGE_WEIGHTS": _data(tmp_path, "voidage,settling_velocity,weight\n0.7,0.03,1e308\n0.8,0.04,1e308\n",
                                   "h.csv"),
             "OUT": str(tmp_path / "out.csv")}
    args = [files.get(a, a) for a in args]
    words = words.replace("BINARY", files["BINARY"])
    monkeypatch.setattr(cal, "problem", lambda *a, **k: pytest.fail("computing started"))
    code, err = _cal(args, capsys)
    assert code == 2 and one_line(err) and words in err, err
    assert not os.path.exists(files["OUT"]) and not os.path.exists("fit.json")


def _stub_fit(iterations_done, then=None):
    """cal.fit replaced by one that reports ``iterations_done`` iterations, then raises ``then``."""
    def fit(prob, iterations=200, method="lbfgs", lr=0.05, callback=None, **kw):
        for it in range(1, iterations_done + 1):
            callback(it, 1.0 / it, {**prob.fixed, "a": 3.7 - 0.1 * it})
        if then is not None:
            raise then
        return cal.FitResult(params={**prob.fixed, "a": 3.5}, loss=0.5, history=[1.0, 0.5], iterations=2,
                             converged=True, speeds=[0.03])
    return fit


def test_interrupted_fit_writes_the_best_constants(tmp_path, capsys, monkeypatch):
    data = _data(tmp_path, "voidage,settling_velocity\n0.7,0.03\n")
    out = tmp_path / "fit.json"
    monkeypatch.setattr(cal, "fit", _stub_fit(3, KeyboardInterrupt()))
    code, err = _cal(["fit", "--data", data, *PROPS, "--out", str(out), "--quiet"], capsys)
    assert code == 130 and one_line(err) and "interrupted after 3 iterations" in err and str(out) in err
    saved = json.loads(out.read_text())
    assert saved["interrupted"] and saved["iterations"] == 3
    assert saved["loss"] == pytest.approx(1.0 / 3) and saved["params"]["a"] == pytest.approx(3.4)


def test_fit_that_cannot_write_its_result_keeps_it(tmp_path, capsys, monkeypatch):
    data = _data(tmp_path, "voidage,settling_velocity\n0.7,0.03\n")
    out = tmp_path / "fit.json"
    monkeypatch.setattr(cal, "fit", _stub_fit(2))

    def full_disk(path, text, found=None):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(paths, "write_text", full_disk)
    code, err = _cal(["fit", "--data", data, *PROPS, "--out", str(out), "--quiet"], capsys)
    assert code == 1 and one_line(err) and f"cannot write {out}" in err
    fallback = err.strip().rsplit(" ", 1)[1]
    assert json.loads(open(fallback).read())["params"]["a"] == 3.5
    os.remove(fallback)


def _short(*sets):
    args = ["run", "single-sphere", "--set", "time.t_end=0.02", "--quiet"]
    for s in sets:
        args += ["--set", s]
    return args


@pytest.mark.parametrize("sets,key", [
    (["particles.count=0"], "particles.count"),
    (["particles.radius=0.06", "particles.count=5"], "domain.cells"),
])
def test_run_refuses_by_name_and_writes_nothing(tmp_path, capsys, sets, key):
    out = tmp_path / "r.h5"
    args = ["run", "small-cloud", "--out", str(out), "--quiet"] + [x for s in sets for x in ("--set", s)]
    code, err = _cfddem(args, capsys)
    assert code == 2 and one_line(err) and err.startswith(f"cfddem: error: {key}"), err
    assert not out.exists()


def test_too_many_particles_message_has_plain_numbers(tmp_path, capsys):
    code, err = _cfddem(["run", "small-cloud", "--set", "particles.count=10000000", "--quiet",
                         "--out", str(tmp_path / "r.h5")], capsys)
    assert code == 2 and one_line(err) and "np.float64" not in err and "particles.count" in err


def test_unwritable_folder_is_refused_before_the_run(tmp_path, capsys, monkeypatch):
    # (CI runs as root, for whom every folder is writable: the check itself is what is tested.)
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) == str(tmp_path) else real(p, mode))
    monkeypatch.setattr(cd, "init", lambda *a, **k: pytest.fail("computing started"))
    code, err = _cfddem(["run", "single-sphere", "--out", str(tmp_path / "r.h5"), "--quiet"], capsys)
    assert code == 2 and one_line(err) and "cannot be written" in err
    code, err = _cfddem(["run", "single-sphere", "--out", f"{MISSING}/r.h5", "--quiet"], capsys)
    assert code == 2 and one_line(err) and "does not exist" in err


def test_full_disk_keeps_the_frames_written(tmp_path, capsys, monkeypatch):
    out = tmp_path / "r.h5"
    real, calls = output.Writer.append, []

    def append(self, state):
        calls.append(1)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        real(self, state)

    monkeypatch.setattr(output.Writer, "append", append)
    code, err = _cfddem(_short("output.interval=0.004") + ["--out", str(out)], capsys)
    assert code == 1 and one_line(err) and "No space left on device" in err and "2 frames kept" in err
    assert len(output.read(str(out))["time"]) == 2
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp") or ".partial" in f]


def test_interrupt_while_starting_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "cmd_run", interrupted)
    code, err = _cfddem(["run"], capsys)
    assert code == 130 and one_line(err) and "interrupted" in err
    monkeypatch.setattr(calibrate_cli, "cmd_fit", interrupted)
    code, err = _cal(["fit", "--data", "x.csv"], capsys)
    assert code == 130 and one_line(err)


@pytest.fixture(scope="module")
def nan_file(tmp_path_factory):
    """A result file whose second frame holds a NaN (as older versions wrote them)."""
    path = str(tmp_path_factory.mktemp("nan") / "nan.h5")
    cfg = cd.with_updates(cd.cases.get("single-sphere"), {"output.path": path})
    state, _ = cd.init(cfg)
    bad = dataclasses.replace(state, time=state.time + 0.01, particles=dataclasses.replace(
        state.particles, velocity=state.particles.velocity.at[0, 2].set(jnp.nan)))
    with output.Writer(path, cfg, state) as w:
        w.append(state)
        w.append(bad)
    return path


def test_plot_refuses_nan_frames_and_times_outside_the_file(nan_file, tmp_path, capsys):
    code, err = _cfddem(["plot", nan_file, "--out", str(tmp_path / "a.png")], capsys)
    assert code == 2 and one_line(err) and "non-finite" in err and not (tmp_path / "a.png").exists()
    code, err = _cfddem(["plot", nan_file, "--time", "99", "--out", str(tmp_path / "b.png")], capsys)
    assert code == 2 and one_line(err) and "--time 99: outside the file's frames" in err
    (tmp_path / "b.png").write_bytes(b"an earlier picture")  # the bad time is named even then
    code, err = _cfddem(["plot", nan_file, "--time", "99", "--out", str(tmp_path / "b.png")], capsys)
    assert code == 2 and "--time 99: outside" in err and (tmp_path / "b.png").read_bytes() == b"an earlier picture"
    code, err = _cfddem(["plot", nan_file, "--time", "0", "--out", f"{MISSING}/c.png"], capsys)
    assert code == 2 and one_line(err) and f"{MISSING}/c.png" in err
    code, _ = _cfddem(["plot", nan_file, "--time", "0", "--out", str(tmp_path / "d.png")], capsys)
    assert code == 0 and (tmp_path / "d.png").exists()
    before = (tmp_path / "d.png").stat().st_mtime_ns
    code, err = _cfddem(["plot", nan_file, "--time", "0", "--out", str(tmp_path / "d.png")], capsys)
    assert code == 2 and "--force" in err and (tmp_path / "d.png").stat().st_mtime_ns == before


def test_restart_from_a_nan_frame_is_refused(nan_file, capsys):
    size = os.path.getsize(nan_file)
    code, err = _cfddem(["run", "--restart", nan_file, "--t-end", "0.1", "--quiet"], capsys)
    assert code == 2 and one_line(err) and "non-finite" in err and os.path.getsize(nan_file) == size


def test_nan_message_says_where():
    cfg = cd.with_updates(cd.cases.get("small-cloud"), {"particles.count": 20})
    state, params = cd.init(cfg)
    bad = dataclasses.replace(state, particles=dataclasses.replace(
        state.particles, velocity=state.particles.velocity.at[7, 2].set(jnp.nan)))
    with pytest.raises(cd.SimulationError, match=r"NaN detected .* first in particle 7's (velocity|force) "):
        cd.rollout(cd.make_step(cfg), bad, params, n_steps=1)


def test_a_frame_that_fails_a_check_is_not_written(tmp_path, capsys, monkeypatch):
    from cfddem_jax import step

    real, calls = step.check, []

    def failing(state, cfg=None):
        calls.append(1)
        if len(calls) == 2:
            raise cd.SimulationError("NaN detected by t = 0.008 s, first in particle 0's velocity")
        real(state, cfg)

    monkeypatch.setattr(step, "check", failing)
    out = tmp_path / "r.h5"
    code, err = _cfddem(_short("output.interval=0.004") + ["--out", str(out)], capsys)
    assert code == 1 and one_line(err) and "2 frames kept" in err
    assert len(output.read(str(out))["time"]) == 2  # the initial frame and the one that passed


def _signal_on_frame(monkeypatch, n, signum):
    """Writer.append sends ``signum`` to this process once the ``n``-th frame is written, as a batch
    system's SIGTERM or a closed terminal's SIGHUP would arrive."""
    real, calls = output.Writer.append, []

    def append(self, state):
        real(self, state)
        calls.append(1)
        if len(calls) == n:
            os.kill(os.getpid(), signum)
            time.sleep(1.0)  # the handler runs here, in the main thread

    monkeypatch.setattr(output.Writer, "append", append)


@pytest.mark.parametrize("signum,status", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_signal_during_a_run_keeps_its_frames_and_says_so(tmp_path, capsys, monkeypatch, signum, status):
    out = tmp_path / "r.h5"
    _signal_on_frame(monkeypatch, 3, signum)
    code, err = _cfddem(_short("output.interval=0.004") + ["--out", str(out)], capsys)
    name = signal.Signals(signum).name
    assert code == status and one_line(err) and f"stopped by {name}; 3 frames kept in {out}" in err, err
    assert len(output.read(str(out))["time"]) == 3


def test_sigterm_during_a_sweep_writes_the_members_summaries_so_far(tmp_path, capsys, monkeypatch):
    folder = tmp_path / "sweep"
    _signal_on_frame(monkeypatch, 2 * 3, signal.SIGTERM)  # two members: the third frame of each
    code = cli.main(["sweep", "single-sphere", "--set", "fluid.mu=0.05,0.1", "--set", "time.t_end=0.05",
                     "--set", "output.interval=0.01", "--out", str(folder), "--quiet"])
    err = capsys.readouterr().err
    assert code == 143 and one_line(err) and "stopped by SIGTERM" in err and "summary.json" in err, err
    result = json.loads((folder / "summary.json").read_text())
    assert result["complete"] is False and result["stopped"] == "stopped by SIGTERM"
    assert len(result["members"]) == 2
    for m in range(2):
        assert len(output.read(str(folder / f"member-{m:03d}.h5"))["time"]) == 3
    # the summaries are of the frames kept: the last one's time
    assert result["time"] == pytest.approx(0.02, rel=1e-6)
    assert [m["summary"]["time"] for m in result["members"]] == [pytest.approx(0.02, rel=1e-6)] * 2


def test_sigterm_during_a_fit_writes_the_best_constants(tmp_path, capsys, monkeypatch):
    data = _data(tmp_path, "voidage,settling_velocity\n0.7,0.03\n")
    out = tmp_path / "fit.json"

    def fit(prob, iterations=200, method="lbfgs", lr=0.05, callback=None, **kw):
        for it in range(1, 100):
            callback(it, 1.0 / it, {**prob.fixed, "a": 3.7 - 0.01 * it})
            if it == 4:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1.0)
        pytest.fail("the signal did not stop the fit")

    monkeypatch.setattr(cal, "fit", fit)
    code, err = _cal(["fit", "--data", data, *PROPS, "--out", str(out), "--quiet"], capsys)
    assert code == 143 and one_line(err) and "stopped by SIGTERM after 4 iterations" in err and str(out) in err
    saved = json.loads(out.read_text())
    assert saved["interrupted"] and saved["iterations"] == 4 and saved["reason"] == "stopped by SIGTERM"
    assert saved["params"]["a"] == pytest.approx(3.66)


def test_a_spreadsheets_csv_with_a_byte_order_mark_reads_as_written(tmp_path):
    plain = _data(tmp_path, "voidage,settling_velocity\n0.7,0.03\n0.8,0.05\n", "plain.csv")
    marked = tmp_path / "marked.csv"
    marked.write_bytes(b"\xef\xbb\xbf" + open(plain, "rb").read())
    rows = cal.read_csv(str(marked), defaults=dict(zip(("radius", "rho_p", "rho_f", "mu"), (1e-3, 2500.0, 1000.0, 1e-3))))
    assert [(r.voidage, r.settling_velocity) for r in rows] == [(0.7, 0.03), (0.8, 0.05)]


def test_with_params_names_the_key_of_a_value_of_the_wrong_shape():
    cfg = cd.cases.get("single-sphere")
    _, params = cd.init(cfg)
    with pytest.raises(cd.ConfigError, match=r"^fluid.mu = \[0.1, 0.2\]: must be one number"):
        cd.with_params(params, {"fluid.mu": [0.1, 0.2]})
    with pytest.raises(cd.ConfigError, match=r"^gravity = \(0.0, -9.81\): must be 3 numbers"):
        cd.with_params(params, {"gravity": (0.0, -9.81)})
    _, members = cd.ensemble(cfg, [{"fluid.mu": 0.02}, {"fluid.mu": 0.03}])
    assert float(cd.with_params(members, {"fluid.mu": [0.1, 0.2]}).fluid.mu[1]) == pytest.approx(0.2)
    with pytest.raises(cd.ConfigError, match=r"^fluid.mu = .*: must be one number, or 2 of them \(one per member\)"):
        cd.with_params(members, {"fluid.mu": [0.1, 0.2, 0.3]})


def test_restart_on_a_full_disk_leaves_the_file_as_it_was(tmp_path, capsys, monkeypatch):
    out = tmp_path / "r.h5"
    assert cli.main(_short("output.interval=0.01") + ["--out", str(out)]) == 0
    capsys.readouterr()
    before = output.read(str(out))["time"]
    real, calls = output.Writer._append, []

    def append(self, state):  # the second frame of the restart meets a full disk, as h5py reports it
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("Can't flush cache (file write failed: errno = 28, error message = 'No space left "
                               "on device')")
        real(self, state)

    monkeypatch.setattr(output.Writer, "_append", append)
    code, err = _cfddem(["run", "--restart", str(out), "--t-end", "0.1", "--quiet"], capsys)
    assert code == 1 and one_line(err) and "No space left on device" in err
    assert f"{len(before)} frames kept in {out}" in err and "Traceback" not in err
    assert list(output.read(str(out))["time"]) == list(before)
    assert sorted(os.listdir(tmp_path)) == ["r.h5", "r.xdmf"]
    # and a disk too full for the copy the restart grows: refused before anything runs
    monkeypatch.setattr(output.shutil, "copyfile", lambda *a: (_ for _ in ()).throw(OSError(28, "No space left "
                                                                                          "on device")))
    code, err = _cfddem(["run", "--restart", str(out), "--t-end", "0.1", "--quiet"], capsys)
    assert code == 2 and one_line(err) and "cannot continue" in err and "No space left on device" in err
    assert list(output.read(str(out))["time"]) == list(before)
    assert sorted(os.listdir(tmp_path)) == ["r.h5", "r.xdmf"]


@pytest.mark.parametrize("second,words", [
    ((0.04, 0.04, 0.30), "coincide"),
    ((0.04, 0.04, 0.30016), "overlap by 92% of the smaller diameter"),  # r = 1 mm: 0.16 mm apart
])
def test_given_positions_that_coincide_or_overlap_are_refused(second, words):
    with pytest.raises(cd.ConfigError, match=rf"^particles.positions = 'particles 0 and 1 at .*': {words}; at most 5%"):
        cd.with_updates(cd.cases.get("single-sphere"), {"particles.positions": ((0.04, 0.04, 0.30), second)})
    # touching, and 0.5 % into each other (a settled packing's contacts), are accepted
    for gap in (0.00201, 0.00199):
        cd.with_updates(cd.cases.get("single-sphere"), {"particles.positions": ((0.04, 0.04, 0.30),
                                                                                 (0.04, 0.04, 0.30 + gap))})


def test_case_file_keys_that_would_be_ignored_are_refused(tmp_path):
    from cfddem_jax import casefile

    both = tmp_path / "both.toml"
    both.write_text("[particles]\nradius = 0.002\nradius_range = [0.005, 0.01]\n")
    with pytest.raises(cd.ConfigError, match=r"line 2: particles.radius = 0.002: not used while particles.radius_range"):
        casefile.read_toml(both)
    empty = tmp_path / "empty.toml"
    empty.write_text("# nothing yet\n")
    with pytest.raises(cd.ConfigError, match=r"empty.toml: no keys in it \(cfddem show CASE > FILE"):
        casefile.read_toml(empty)
    bed = cd.cases.get("packed-bed")  # a relaxed packing: its count follows from region and solid fraction
    with pytest.raises(cd.ConfigError, match=r"^particles.count = 5: not used by the relaxed packing"):
        cd.with_updates(bed, {"particles.count": 5})
    with pytest.raises(cd.ConfigError, match=r"^particles.radius_range = .*: the relaxed packing is of equal spheres"):
        cd.with_updates(bed, {"particles.radius_range": (0.001, 0.0012)})


def test_an_end_time_of_more_than_a_billion_steps_is_refused_before_any_file(tmp_path, capsys):
    out = tmp_path / "a.h5"
    code, err = _cfddem(["run", "single-sphere", "--t-end", "1e308", "--out", str(out), "--quiet"], capsys)
    assert code == 2 and one_line(err) and "time.t_end = 1e+308: must be at most 1e+09 fluid steps" in err, err
    assert not out.exists()


@pytest.mark.parametrize("key,value,words", [
    ("fluid.mu", "1e308", "fluid.mu = 1e+308: must be a finite number > 0 Pa s (at most 1e8)"),
    ("particles.rho", "1e308", "particles.rho = 1e+308: must be a finite number > 0 kg/m^3 (at most 100000)"),
    ("fluid.rho", "1e300", "fluid.rho = 1e+300: must be a finite number > 0 kg/m^3 (at most 100000)"),
])
def test_an_absurd_property_names_its_own_key(key, value, words, tmp_path, capsys):
    code, err = _cfddem(["run", "single-sphere", "--set", f"{key}={value}", "--out", str(tmp_path / "x.h5"),
                         "--quiet"], capsys)
    assert code == 2 and one_line(err) and words in err, err


def test_show_writes_a_cases_own_parameters_and_they_rescale_the_case(tmp_path, capsys):
    from cfddem_jax import casefile

    assert cli.main(["show", "fluidized-bed", "--set", "time.t_end=0.5"]) == 0
    text = capsys.readouterr().out
    assert "\n[fluidized_bed]\n" in text and "\ndiameter = 0.002  # case parameter" in text
    assert "\n# count = " in text and "\ncount = " not in text  # the packing sets the count, not this key
    assert "\nt_end = 0.5" in text  # what --set gave stays set
    path = tmp_path / "bed.toml"
    path.write_text(text.replace("diameter = 0.002", "diameter = 0.003"))
    cfg = casefile.read_toml(path)
    bigger = cd.cases.get("fluidized-bed", {"diameter": 0.003})
    assert cfg.particles.radius == 0.0015 and cfg.time.t_end == 0.5
    assert (cfg.domain.size, cfg.contact.stiffness, cfg.time.dt) == (bigger.domain.size, bigger.contact.stiffness,
                                                                    bigger.time.dt)


@pytest.mark.parametrize("kwargs,words", [
    (dict(n_steps=4, save_every=0), "save_every = 0: must be an integer >= 1"),
    (dict(n_steps=0), "n_steps = 0: must be an integer >= 1"),
    (dict(n_steps=4.0), "n_steps = 4.0: must be an integer"),
    (dict(n_steps=4, save_every=3), "positive multiple of save_every = 3"),
])
def test_rollout_refuses_step_counts_it_cannot_honour(kwargs, words):
    cfg = cd.cases.get("single-sphere")
    state, params = cd.init(cfg)
    with pytest.raises(ValueError, match=words):
        cd.rollout(cd.make_step(cfg), state, params, **kwargs)


def _disk_full_on_create(monkeypatch):
    """h5py.File as it behaves on a full disk: the file is created, its first write fails (as on a
    tmpfs filled with dd, message and all)."""
    real = output.h5py.File

    def File(name, mode="r", *args, **kwargs):
        if mode in ("w", "x", "w-"):
            flags = os.O_WRONLY | os.O_CREAT | (os.O_EXCL if mode in ("x", "w-") else os.O_TRUNC)
            os.close(os.open(name, flags, 0o644))
            raise OSError(28, f"Unable to synchronously create file (file write failed: time = Fri Dec 25 "
                              f"02:19:25 2026\n, filename = '{name}', file descriptor = 3, errno = 28, error message "
                              f"= 'No space left on device', buf = 0x55a95f502888, total write size = 96, bytes this "
                              f"sub-write = 96, offset = 0)")
        return real(name, mode, *args, **kwargs)

    monkeypatch.setattr(output.h5py, "File", File)


def test_a_full_disk_while_creating_the_output_leaves_no_file(tmp_path, capsys, monkeypatch):
    kept = tmp_path / "kept.h5"
    cfg = cd.with_updates(cd.cases.get("single-sphere"), {"output.path": str(kept)})
    state = cd.init(cfg)[0]
    with output.Writer(str(kept), cfg, state) as w:
        w.append(state)
    kept_bytes = kept.read_bytes()
    _disk_full_on_create(monkeypatch)
    out = tmp_path / "r.h5"
    code, err = _cfddem(_short() + ["--out", str(out)], capsys)
    assert code == 2 and one_line(err) and "No space left on device" in err and "errno" not in err, err
    assert sorted(os.listdir(tmp_path)) == ["kept.h5", "kept.xdmf"]  # no stub that blocks the next run
    # a forced run removes its own partial file and nothing else
    code, err = _cfddem(_short() + ["--out", str(kept), "--force"], capsys)
    assert code == 2 and one_line(err) and "No space left on device" in err, err
    assert sorted(os.listdir(tmp_path)) == ["kept.h5", "kept.xdmf"] and kept.read_bytes() == kept_bytes
    # a sweep's members
    folder = tmp_path / "sw"
    code, err = _cfddem(["sweep", "single-sphere", "--set", "time.t_end=0.02", "--quiet", "--out", str(folder)],
                        capsys)
    assert code == 2 and one_line(err) and "No space left on device" in err, err
    assert os.listdir(folder) == []
    monkeypatch.undo()
    # A disk that fills with the first frame: the file that holds no frame is removed too, in a run
    # and in a sweep (whose members written so far hold only their first frame: all are removed).
    real, calls = output.Writer._append, []

    def append(self, state):
        calls.append(1)
        if len(calls) in (1, 3):
            raise RuntimeError("Can't flush cache (file write failed: errno = 28, error message = 'No space left "
                               "on device')")
        real(self, state)

    monkeypatch.setattr(output.Writer, "_append", append)
    code, err = _cfddem(_short() + ["--out", str(out)], capsys)
    assert code == 2 and one_line(err) and "No space left on device" in err, err
    assert sorted(os.listdir(tmp_path)) == ["kept.h5", "kept.xdmf", "sw"]
    code, err = _cfddem(["sweep", "single-sphere", "--set", "drag.a=3.5,3.7", "--set", "time.t_end=0.02",
                         "--quiet", "--out", str(folder)], capsys)
    assert code == 2 and one_line(err) and "No space left on device" in err, err
    assert os.listdir(folder) == []


def test_a_restart_that_cannot_replace_its_file_says_so_in_one_line(tmp_path, capsys, monkeypatch):
    # As with `chattr +i r.h5`: the grown copy cannot be put in place. Decided: the file is left as
    # it was, and the copy, which holds the frames this restart added, is kept beside it and named.
    out = tmp_path / "r.h5"
    assert cli.main(_short("output.interval=0.01") + ["--out", str(out)]) == 0
    capsys.readouterr()
    before, before_bytes = output.read(str(out))["time"], out.read_bytes()
    real = os.replace

    def replace(src, dst, *args, **kwargs):
        if os.fspath(dst) == str(out):
            raise PermissionError(1, "Operation not permitted", os.fspath(dst))
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", replace)
    code, err = _cfddem(["run", "--restart", str(out), "--t-end", "0.04", "--quiet"], capsys)
    assert code == 1 and one_line(err) and "Operation not permitted" in err and f"{out} is as it was" in err, err
    assert out.read_bytes() == before_bytes and list(output.read(str(out))["time"]) == list(before)
    partial = [f for f in os.listdir(tmp_path) if f.endswith(".partial")]
    assert len(partial) == 1 and str(tmp_path / partial[0]) in err
    assert len(output.read(str(tmp_path / partial[0]))["time"]) == len(before) + 2
    assert sorted(os.listdir(tmp_path)) == sorted(["r.h5", "r.xdmf", partial[0], partial[0] + ".xdmf"])
    # A restart that stops before it adds a frame (an interrupt) leaves nothing beside the file.
    os.remove(tmp_path / partial[0])
    os.remove(tmp_path / (partial[0] + ".xdmf"))
    cfg = output.read_config(str(out))
    state = output.restore_state(str(out), cfg)[0]
    w = output.Writer(str(out), cfg, state, append=True)
    w.close(complete=False)
    assert sorted(os.listdir(tmp_path)) == ["r.h5", "r.xdmf"] and out.read_bytes() == before_bytes
    # A forced run whose finished file cannot be put in place keeps it beside and says so.
    code, err = _cfddem(_short() + ["--out", str(out), "--force"], capsys)
    assert code == 1 and one_line(err) and "Operation not permitted" in err and f"{out} is as it was" in err, err
    partial = [f for f in os.listdir(tmp_path) if f.endswith(".partial")]
    assert len(partial) == 1 and str(tmp_path / partial[0]) in err and out.read_bytes() == before_bytes


# ---------------------------------------------------------------------------
# The calibration's result files and the validation report: written whole, never over another
# job's, a full disk said in one line; the report's folder checked before any simulation.


def _full_disk_under(monkeypatch, folder):
    """PIL's save (every PNG and GIF) as on a full disk for files in ``folder``: it creates the
    file, then its final flush fails."""
    import errno

    from PIL import Image

    save = Image.Image.save

    def full(self, fp, *args, **kwargs):
        if not os.path.abspath(os.fspath(fp)).startswith(os.path.abspath(folder) + os.sep):
            return save(self, fp, *args, **kwargs)
        open(fp, "wb").close()
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Image.Image, "save", full)


def test_fit_plot_on_a_full_disk_is_one_line_and_leaves_no_stub(tmp_path, capsys, monkeypatch):
    data = _data(tmp_path, "voidage,settling_velocity\n0.7,0.03\n")
    full = tmp_path / "full"
    full.mkdir()
    monkeypatch.setattr(cal, "fit", _stub_fit(2))
    _full_disk_under(monkeypatch, full)
    out = tmp_path / "fit.json"
    code, err = _cal(["fit", "--data", data, *PROPS, "--out", str(out), "--plot", str(full / "fit.png"),
                      "--quiet"], capsys)
    assert code == 1 and one_line(err) and f"cannot write --plot {full / 'fit.png'} (No space left on device)" in err
    assert f"the result is in {out}" in err and json.loads(out.read_text())["params"]["a"] == 3.5
    assert os.listdir(full) == []  # no fit.png, no fit.png.tmp.png
    monkeypatch.undo()  # room again: the same --plot is not refused by a stub
    monkeypatch.setattr(cal, "fit", _stub_fit(2))
    code, err = _cal(["fit", "--data", data, *PROPS, "--out", str(tmp_path / "again.json"),
                      "--plot", str(full / "fit.png"), "--quiet"], capsys)
    assert code == 0 and os.listdir(full) == ["fit.png"]


def test_two_fits_at_once_keep_both_results(tmp_path, capsys, monkeypatch):
    data = _data(tmp_path, "voidage,settling_velocity\n0.7,0.03\n")
    out, png = tmp_path / "fit.json", tmp_path / "fit.png"
    stub = _stub_fit(2)

    def fit_while_another_finishes(prob, callback=None, **kw):
        def callback_and_other_job(it, loss, values):
            callback(it, loss, values)
            if it == 1:  # the other fit, started on the same free names, finishes first
                out.write_text('{"other": true}')
                png.write_bytes(b"the other fit's picture")
        return stub(prob, callback=callback_and_other_job, **kw)

    monkeypatch.setattr(cal, "fit", fit_while_another_finishes)
    code, err = _cal(["fit", "--data", data, *PROPS, "--out", str(out), "--plot", str(png), "--quiet"], capsys)
    assert code == 0, err
    assert json.loads(out.read_text()) == {"other": True} and png.read_bytes() == b"the other fit's picture"
    assert json.loads((tmp_path / "fit-2.json").read_text())["params"]["a"] == 3.5
    assert (tmp_path / "fit-2.png").read_bytes()[:4] == b"\x89PNG"
    assert f"another job wrote {out} while this fit ran; left it as it is, this result is in " \
           f"{tmp_path / 'fit-2.json'}" in err and f"this picture is in {tmp_path / 'fit-2.png'}" in err
    assert f"wrote {tmp_path / 'fit-2.json'}" in err
    assert sorted(os.listdir(tmp_path)) == ["data.csv", "fit-2.json", "fit-2.png", "fit.json", "fit.png"]
    # Forced, it replaces the file it found when it began (no third name).
    monkeypatch.setattr(cal, "fit", _stub_fit(2))
    code, err = _cal(["fit", "--data", data, *PROPS, "--out", str(out), "--plot", str(png), "--quiet", "--force"],
                     capsys)
    assert code == 0 and json.loads(out.read_text())["params"]["a"] == 3.5 and png.read_bytes()[:4] == b"\x89PNG"
    assert len(os.listdir(tmp_path)) == 5


def test_an_interrupted_fit_keeps_another_jobs_result(tmp_path, capsys, monkeypatch):
    data = _data(tmp_path, "voidage,settling_velocity\n0.7,0.03\n")
    out = tmp_path / "fit.json"

    def fit(prob, iterations=200, method="lbfgs", lr=0.05, callback=None, **kw):
        callback(1, 0.5, {**prob.fixed, "a": 3.6})
        out.write_text('{"other": true}')
        raise KeyboardInterrupt

    monkeypatch.setattr(cal, "fit", fit)
    code, err = _cal(["fit", "--data", data, *PROPS, "--out", str(out), "--quiet"], capsys)
    assert code == 130 and one_line(err) and json.loads(out.read_text()) == {"other": True}
    assert err.strip().endswith(f"they are in {tmp_path / 'fit-2.json'}"), err
    assert json.loads((tmp_path / "fit-2.json").read_text())["interrupted"]


def _no_simulations(monkeypatch):
    from cfddem_jax.lab import validation

    monkeypatch.setattr(validation, "run_all", lambda *a, **k: pytest.fail("the simulations started"))


@pytest.mark.parametrize("problem", ["file", "read-only", "full", "under-a-file", "empty-only"])
def test_validate_refuses_an_unusable_out_before_simulating(tmp_path, capsys, monkeypatch, problem):
    import errno
    import tempfile

    _no_simulations(monkeypatch)
    out = tmp_path / "report"
    only = "single-sphere"
    if problem == "file":
        out.write_text("a file")
        words = f"--out {out}: is a file, not a folder"
    elif problem == "under-a-file":
        (tmp_path / "f").write_text("a file")
        out = tmp_path / "f" / "report"
        words = f"--out {out}: {tmp_path / 'f'} is a file, not a folder"
    elif problem == "read-only":
        out.mkdir()
        os.chmod(out, 0o555)
        access = os.access  # root may write anywhere: report what the folder's mode says
        monkeypatch.setattr(os, "access", lambda p, mode, **k: os.fspath(p) != str(out) and access(p, mode, **k))
        words = f"--out {out}: the folder {out} cannot be written"
    elif problem == "full":
        out.mkdir()

        class Full:
            def __init__(self, *a, **k):
                pass

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                return False

            def write(self, data):
                raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(tempfile, "TemporaryFile", Full)
        words = f"--out {out}: cannot write in {out} (the disk is full)"
    else:
        only = ""
        words = "--only '': name at least one section"
    code, err = _cfddem(["validate", "--quick", "--only", only, "--out", str(out)], capsys)
    if out.is_dir():
        os.chmod(out, 0o755)
    assert code == 2 and one_line(err) and words in err, err
    assert not out.is_dir() or os.listdir(out) == []


def _sphere_section():
    from cfddem_jax.lab.validation import VALIDATION, Row, Section

    re = [1.0, 10.0, 100.0]
    data = {"reynolds": re, "analytic": [0.01, 0.05, 0.2], "simulated": [0.0101, 0.0505, 0.201],
            "standard": [0.0102, 0.051, 0.199], "schiller_naumann": [0.0099, 0.049, 0.198]}
    row = Row("v_t", 0.0101, 0.01, "rel <= 0.03", True, 0.01, kind=VALIDATION)
    return Section("single-sphere", "Single sphere", [row], data)


@pytest.mark.parametrize("failing", ["figure", "results.json", "figure in a new folder"])
def test_validate_that_cannot_write_its_report_keeps_it_and_leaves_no_stub(tmp_path, capsys, monkeypatch, failing):
    import errno
    import shutil

    from cfddem_jax.lab import report, validation

    out = tmp_path / "report"
    if failing != "figure in a new folder":
        (out / "old").mkdir(parents=True)
    monkeypatch.setattr(validation, "run_all", lambda *a, **k: [_sphere_section()])
    if failing.startswith("figure"):
        _full_disk_under(monkeypatch, out)  # the disk fills while the simulations run
    else:
        atomic = report._atomic_text

        def full(path, text):
            if path.startswith(str(out)) and path.endswith("results.json"):
                open(path + ".tmp", "w").close()
                raise OSError(errno.ENOSPC, "No space left on device")
            atomic(path, text)

        monkeypatch.setattr(report, "_atomic_text", full)
    code, err = _cfddem(["validate", "--quick", "--only", "single-sphere", "--out", str(out)], capsys)
    assert code == 1 and one_line(err), err
    assert f"--out {out}: cannot write the report there (No space left on device); nothing written there" in err
    # No single_sphere.png(.tmp.png), no report.md, no staging folder, no empty folder this command made.
    assert os.listdir(out) == ["old"] if out.exists() else failing == "figure in a new folder"
    kept = err.strip().rsplit(" ", 1)[1]
    assert sorted(os.listdir(kept)) == ["report.md", "results.json", "single_sphere.png"]
    shutil.rmtree(kept)
    monkeypatch.undo()  # room again: the report is written, and only when complete
    monkeypatch.setattr(validation, "run_all", lambda *a, **k: [_sphere_section()])
    code, err = _cfddem(["validate", "--quick", "--only", "single-sphere", "--out", str(out)], capsys)
    assert code == 0, err
    assert set(os.listdir(out)) - {"old"} == {"report.md", "results.json", "single_sphere.png"}
