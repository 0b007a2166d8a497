"""Standard output that cannot be written (a reader that left, a full disk) and interruptions that a
callback swallowed: each ends a command in at most one line on stderr, with the files it wrote
complete (cfddem_jax.cli.STDOUT_CLOSED, cfddem_jax.interrupts)."""

import contextlib
import errno
import gc
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from calibrate import cli as calibrate_cli
from cfddem_jax import calibration as cal, cli, interrupts, output, simulation

ROOT = pathlib.Path(__file__).resolve().parents[1]
FULL_LINE = "cfddem: error: cannot write to standard output: No space left on device"


def closed():
    return BrokenPipeError(errno.EPIPE, os.strerror(errno.EPIPE))


def full():
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


class Unwritable:
    """A standard output whose writes fail with ``error()`` (``on="flush"``: the flushes of what
    they buffered, as a short output fails on a full disk when it goes). No file descriptor."""

    def __init__(self, error, on="write"):
        self.error, self.on, self.pending = error, on, ""

    def write(self, text):
        if self.on == "write":
            raise self.error()
        self.pending += text
        return len(text)

    def flush(self):
        if self.pending:
            raise self.error()


@contextlib.contextmanager
def stdout_as(stream):
    saved = sys.stdout
    sys.stdout = stream
    try:
        yield stream
    finally:
        sys.stdout = saved


def _main(main, argv, stream, capsys):
    capsys.readouterr()
    with stdout_as(stream):
        code = main(argv)
    out, err = capsys.readouterr()
    assert out == ""  # nothing went past the failing stream
    return code, err


def _run_args(path, *extra):
    return ["run", "single-sphere", "--t-end", "0.02", "--quiet", "--out", str(path), *extra]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A complete short run: (its file, its frame count)."""
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    assert cli.main(_run_args(path)) == 0
    return path, len(output.read(str(path))["time"])


# 1. A reader that left: status 141, nothing on stderr.

@pytest.mark.parametrize("on", ["write", "flush"])
@pytest.mark.parametrize("argv", [["cases"], ["show", "small-cloud"], ["reference"], ["info", "FILE"]])
def test_a_reader_that_left_ends_a_command_quietly(capsys, finished, argv, on):
    argv = [str(finished[0]) if a == "FILE" else a for a in argv]
    code, err = _main(cli.main, argv, Unwritable(closed, on), capsys)
    assert code == cli.STDOUT_CLOSED == 141 and err == "", err


@pytest.mark.parametrize("error,status", [(closed, 141), (full, 1)])
def test_a_run_whose_stdout_fails_keeps_its_file_complete(tmp_path, capsys, finished, error, status):
    path = tmp_path / "r.h5"
    code, err = _main(cli.main, _run_args(path, "--json"), Unwritable(error, "flush"), capsys)
    assert code == status
    if status == 141:
        assert err == "", err
    else:
        assert err.strip() == FULL_LINE + "; the run finished and its .h5 file is complete", err
    assert len(output.read(str(path))["time"]) == finished[1]
    assert sorted(os.listdir(tmp_path)) == ["r.h5", "r.xdmf"]  # no .partial, no .tmp


def test_a_sweep_whose_stdout_closed_keeps_its_summary(tmp_path, capsys):
    folder = tmp_path / "sweep"
    argv = ["sweep", "single-sphere", "--set", "fluid.mu=0.05,0.1", "--set", "time.t_end=0.02", "--out", str(folder),
            "--quiet", "--json"]
    code, err = _main(cli.main, argv, Unwritable(closed, "flush"), capsys)
    assert code == 141 and err == "", err
    result = json.loads((folder / "summary.json").read_text())
    assert result["complete"] is True and len(result["members"]) == 2


@pytest.mark.parametrize("error,status", [(closed, 141), (full, 1)])
def test_calibrate_synth_whose_stdout_fails_keeps_its_rows(tmp_path, capsys, error, status):
    out = tmp_path / "s.csv"
    argv = ["synth", "--voidage", "0.6,0.7", "--reference", "balance", "--out", str(out)]
    code, err = _main(calibrate_cli.main, argv, Unwritable(error, "flush"), capsys)
    assert code == status
    assert err.strip() == ("" if status == 141 else
                           "cfddem-calibrate: error: cannot write to standard output: No space left on device"), err
    assert len(cal.read_csv(str(out))) == 2


def _early_closed(args):
    """Run ``args`` with its stdout a pipe whose reading end is closed before it writes."""
    proc = subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    return proc.wait(timeout=120), err


@pytest.mark.parametrize("args", [["-m", "cfddem_jax.cli", "cases"],
                                  ["-m", "calibrate.cli", "synth", "--voidage", "0.7", "--reference", "balance"]])
def test_a_pipe_closed_early_in_a_real_process(tmp_path, args):
    code, err = _early_closed(args + (["--out", str(tmp_path / "s.csv")] if "synth" in args else []))
    assert code == 141, err
    assert "Traceback" not in err and "Exception ignored" not in err and "Broken pipe" not in err, err


# 2. A full disk: one line on stderr, status 1.

@pytest.mark.parametrize("on", ["write", "flush"])
@pytest.mark.parametrize("argv", [["cases"], ["show", "small-cloud"], ["reference"]])
def test_a_full_disk_on_stdout_is_one_line(capsys, argv, on):
    code, err = _main(cli.main, argv, Unwritable(full, on), capsys)
    assert code == 1 and err.strip() == FULL_LINE, err


def test_stdout_closed_from_the_start_is_one_line(capsys):
    with stdout_as(None):  # as Python sets it for `cfddem show small-cloud >&-`
        code = cli.main(["show", "small-cloud"])
    err = capsys.readouterr().err
    assert code == 1 and err.strip() == "cfddem: error: cannot write to standard output: Bad file descriptor", err


# 3. A signal whose exception a garbage-collection callback swallowed.

@contextlib.contextmanager
def gc_swallows(signum):
    """``kill()`` sends ``signum`` to this process from inside a garbage-collection callback,
    where Python swallows the exception its handler raises (as in JAX's _xla_gc_callback)."""
    state = {"armed": False, "sent": 0}

    def callback(phase, info):
        if state["armed"]:
            state["armed"] = False
            state["sent"] += 1
            os.kill(os.getpid(), signum)
            time.sleep(0.5)  # the handler runs here, in the main thread, at the latest

    def kill():
        state["armed"] = True
        gc.collect()
        assert state["sent"] == 1

    gc.callbacks.append(callback)
    try:
        yield kill
    finally:
        gc.callbacks.remove(callback)


@pytest.fixture
def unraisable(monkeypatch):
    """What reaches sys.unraisablehook (Python prints it as "Exception ignored in: ...")."""
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: seen.append(info.exc_value))
    return seen


@pytest.mark.parametrize("signum,status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_check_raises_a_signal_that_was_swallowed(unraisable, signum, status):
    with gc_swallows(signum) as kill, interrupts.as_interrupt():
        interrupts.check()  # nothing yet
        kill()  # no exception here: swallowed
        with pytest.raises(KeyboardInterrupt) as caught:
            interrupts.check()
        assert interrupts.status(caught.value) == status
        assert isinstance(caught.value, interrupts.Stopped) == (signum != signal.SIGINT)
        interrupts.check()  # raised once
        os.kill(os.getpid(), signal.SIGINT)  # a second signal, once the first was raised: ignored
        time.sleep(0.2)
    assert unraisable == []
    interrupts.check()  # nothing outside the block


def test_a_second_signal_raises_when_the_first_was_swallowed(unraisable):
    with gc_swallows(signal.SIGINT) as kill, interrupts.as_interrupt():
        kill()
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)
    assert unraisable == []


def test_ignored_signals_stay_ignored():
    saved = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as nohup leaves it
    try:
        with interrupts.as_interrupt():
            try:
                os.kill(os.getpid(), signal.SIGHUP)
                time.sleep(0.2)
            except KeyboardInterrupt:  # not left to end the test session
                pytest.fail("an ignored SIGHUP interrupted the block")
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, saved)


def _swallowed_while_making_the_step(monkeypatch, kill):
    real = simulation.make_step

    def make_step(*args, **kwargs):
        kill()
        return real(*args, **kwargs)

    monkeypatch.setattr(simulation, "make_step", make_step)


def test_a_ctrl_c_that_gc_swallowed_stops_the_run_at_the_next_chunk(tmp_path, capsys, monkeypatch, unraisable):
    path = tmp_path / "r.h5"
    with gc_swallows(signal.SIGINT) as kill:
        _swallowed_while_making_the_step(monkeypatch, kill)
        code = cli.main(["run", "single-sphere", "--t-end", "0.05", "--quiet", "--out", str(path)])
    err = capsys.readouterr().err
    assert code == 130, err
    assert err.strip() == f"cfddem: interrupted; 1 frames kept in {path}", err
    assert unraisable == []  # nor "Exception ignored in: ..."
    assert len(output.read(str(path))["time"]) == 1


def test_a_ctrl_c_that_gc_swallowed_stops_a_sweep(tmp_path, capsys, monkeypatch, unraisable):
    folder = tmp_path / "sweep"
    with gc_swallows(signal.SIGINT) as kill:
        _swallowed_while_making_the_step(monkeypatch, kill)
        code = cli.main(["sweep", "single-sphere", "--set", "fluid.mu=0.05,0.1", "--set", "time.t_end=0.05",
                         "--out", str(folder), "--quiet"])
    err = capsys.readouterr().err
    assert code == 130 and len(err.strip().splitlines()) == 1 and "interrupted; 1 frames of each member" in err, err
    assert json.loads((folder / "summary.json").read_text())["stopped"] == "interrupted"
    assert unraisable == []


def test_a_ctrl_c_that_gc_swallowed_stops_a_fit_at_the_next_iteration(tmp_path, capsys, monkeypatch, unraisable):
    data = tmp_path / "data.csv"
    data.write_text("voidage,settling_velocity\n0.7,0.03\n")
    out = tmp_path / "fit.json"

    with gc_swallows(signal.SIGINT) as kill:
        def fit(prob, iterations=200, method="lbfgs", lr=0.05, callback=None, **kw):
            for it in range(1, 100):
                callback(it, 1.0 / it, {**prob.fixed, "a": 3.7 - 0.01 * it})
                if it == 4:
                    kill()
            pytest.fail("the signal did not stop the fit")

        monkeypatch.setattr(cal, "fit", fit)
        code = calibrate_cli.main(["fit", "--data", str(data), "--radius", "1e-3", "--rho-p", "2500", "--rho-f",
                                   "1000", "--mu", "0.02", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 130 and len(err.strip().splitlines()) == 1 and "interrupted after 5 iterations" in err, err
    saved = json.loads(out.read_text())
    assert saved["interrupted"] and saved["iterations"] == 5
    assert unraisable == []


# 4. Ctrl-C while the package loads, before main: the console script's entry point.

def test_the_console_script_enters_outside_the_package():
    import ast
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert project["project"]["scripts"]["cfddem"] == "cfddem_entry:cfddem"
    assert "cfddem_entry" in project["tool"]["setuptools"]["py-modules"]
    tree = ast.parse((ROOT / "cfddem_entry.py").read_text())
    top = [a.name for node in tree.body if isinstance(node, ast.Import) for a in node.names]
    assert top == ["contextlib", "signal", "sys"]  # the project is imported inside the handler
    assert not [node for node in tree.body if isinstance(node, ast.ImportFrom)]


# The child's import of cfddem_jax.cli (cfddem_jax for cfddem-calibrate) stops in a finder that
# says so and waits for the Ctrl-C, or that has the Ctrl-C swallowed by a gc callback and goes on.
CHILD = """
import gc, os, signal, sys, time
sys.path.insert(0, {root!r})
class Slow:
    def find_spec(self, name, path=None, target=None):
        if name == {module!r} and not getattr(self, "done", False):
            self.done = True
            if {swallowed!r}:
                gc.callbacks.append(lambda phase, info: os.kill(os.getpid(), signal.SIGINT) if phase == "start" else None)
                gc.collect()
                gc.callbacks.clear()
            else:
                print("importing", file=sys.stderr, flush=True)
                time.sleep(60)
sys.meta_path.insert(0, Slow())
sys.argv = ["prog", *{argv!r}]
{run}
"""
ENTRIES = {"cfddem": ("cfddem_jax.cli", ["cases"], "import cfddem_entry; sys.exit(cfddem_entry.cfddem())"),
           "cfddem-calibrate": ("cfddem_jax", ["synth", "--voidage", "0.7", "--reference", "balance", "--out", "OUT"],
                                "from calibrate import cli; sys.exit(cli.main())")}


@pytest.mark.parametrize("swallowed", [False, True])
@pytest.mark.parametrize("prog", ["cfddem", "cfddem-calibrate"])
def test_ctrl_c_while_the_package_loads_is_one_line(tmp_path, prog, swallowed):
    module, argv, run = ENTRIES[prog]
    argv = [str(tmp_path / "s.csv") if a == "OUT" else a for a in argv]
    script = CHILD.format(root=str(ROOT), module=module, swallowed=swallowed, argv=argv, run=run)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if not swallowed:
            assert proc.stderr.readline() == "importing\n"
            proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130 and err == f"{prog}: interrupted\n" and out == "", err
    assert not (tmp_path / "s.csv").exists()
