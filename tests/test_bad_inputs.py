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

    def full_disk(path, text):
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
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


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
