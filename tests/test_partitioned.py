"""Partitioned coupling: our fluid beside our own DEM, serial and parallel, in one process and over
ZeroMQ; refusals and faults (LIGGGHTS as the DEM: test_partitioned_liggghts.py).

The reference is the monolithic step, which the serial scheme with our own DEM must reproduce to
round-off: both call the same two halves of the step.
"""

import subprocess
import sys
import os
import time

import numpy as np
import pytest
from util import monolithic, partitioned

import cfddem_jax as cd
from cfddem_jax import cases, output, partitioned as pt
from cfddem_jax.partitioned import messages, transport


def f64(name, **updates):
    return cd.with_updates(cases.get(name), {"precision": "float64", **updates})


LAG_TOLERANCE = 6e-4


def assert_same_run(a, b, tol=1e-11):
    for name in ("position", "velocity"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert np.abs(x - y).max() <= tol * max(np.abs(x).max(), 1e-30), name
    p, q = np.asarray(a.fluid.p), np.asarray(b.fluid.p)
    assert np.abs(p - q).max() <= tol * np.abs(p).max()
    # The fluid's velocity against the run's velocity scale, the particles' speed included: around
    # a single sphere in cells of 40 radii the fluid stays at rest to round-off (1e-15 m/s).
    scale = np.abs(np.asarray(a.velocity)).max()
    for d in range(3):
        u, w = np.asarray(a.fluid.u[d]), np.asarray(b.fluid.u[d])
        assert np.abs(u - w).max() <= tol * max(np.abs(u).max(), scale)


# ---------------------------------------------------------------------------
# our own DEM: the monolithic run to round-off


@pytest.mark.parametrize("name, steps, formulation", [("single-sphere", 40, "A"), ("small-cloud", 30, "A"),
                                                     ("small-cloud", 30, "B")])
def test_serial_own_dem_in_process_is_the_monolithic_run(name, steps, formulation):
    cfg = f64(name, **{"coupling.formulation": formulation})
    mono, _ = monolithic(cfg, steps)
    part, _ = partitioned(cfg, pt.InProcess(pt.OwnDem), n_steps=steps)
    assert_same_run(mono, part)
    assert float(part.time) == pytest.approx(float(mono.time), rel=1e-12)


@pytest.mark.parametrize("name, steps", [("single-sphere", 20), ("small-cloud", 30)])
def test_serial_own_dem_over_zeromq_is_the_monolithic_run(name, steps):
    cfg = f64(name)
    mono, _ = monolithic(cfg, steps)
    part, _ = partitioned(cfg, transport.spawn("own", timeout=120.0), n_steps=steps)
    assert_same_run(mono, part)


def test_parallel_scheme_is_the_lagged_sequence_of_the_two_halves():
    """Parallel, written out by hand: at each sync point the forcing of F^k at x^k goes to the DEM,
    and the fluid steps from F^k with eps(x^k) and the impulse of interval k-1 deposited at x^{k-1}."""
    import jax.numpy as jnp

    from cfddem_jax.partitioned import coordinator

    cfg = f64("small-cloud", **{"coupling.scheme": "parallel"})
    n = 20
    parallel, _ = partitioned(cfg, pt.InProcess(pt.OwnDem), "parallel", n_steps=n)
    dem = pt.OwnDem(cfg)
    s, params = dem.static, dem.params
    _, p = dem.particles()
    fl = cd.init(cfg)[0].fluid
    kick, x_prev, impulse_prev = np.zeros_like(p["velocity"]), p["position"], np.zeros_like(p["velocity"])
    for k in range(n):
        fc = coordinator._forcing(s, params, fl, *(jnp.asarray(p[q]) for q in ("position", "velocity", "radius",
                                                                               "mass")), jnp.asarray(kick))
        fl, _, kick = coordinator._fluid(s, params, fl, jnp.asarray(x_prev), jnp.asarray(p["position"]),
                                         jnp.asarray(p["radius"]), jnp.asarray(impulse_prev))
        kick = np.asarray(kick)
        x_prev = p["position"]
        _, p = dem.advance((k + 1) * s.dt, {q: np.asarray(getattr(fc, q)) for q in messages.FORCING})
        impulse_prev = p["impulse"]
    np.testing.assert_allclose(np.asarray(parallel.position), p["position"], rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(parallel.velocity), p["velocity"] + kick / p["mass"][:, None], rtol=1e-12,
                               atol=1e-14)
    np.testing.assert_allclose(np.asarray(parallel.fluid.p), np.asarray(fl.p), rtol=1e-12)


def test_parallel_scheme_lag_error_is_small():
    """The lag error against the serial run: 3.3e-4 of the small cloud's mean velocity after 0.2 s
    (measured); the test allows 6e-4."""
    cfg = f64("small-cloud")
    serial, _ = partitioned(cfg, pt.InProcess(pt.OwnDem), n_steps=100)
    parallel, _ = partitioned(cfg, pt.InProcess(pt.OwnDem), "parallel", n_steps=100)
    vs, vp = (float(np.asarray(s.velocity)[:, 2].mean()) for s in (serial, parallel))
    assert 1e-7 < abs(vp / vs - 1) < LAG_TOLERANCE


def test_parallel_over_zeromq_is_the_parallel_run_in_process():
    cfg = f64("single-sphere")
    here, _ = partitioned(cfg, pt.InProcess(pt.OwnDem), "parallel", n_steps=30)
    there, _ = partitioned(cfg, transport.spawn("own", timeout=120.0), "parallel", n_steps=30)
    assert_same_run(here, there)


# ---------------------------------------------------------------------------
# refusals and faults


def test_missing_liggghts_says_what_to_install(monkeypatch):
    import ctypes

    from cfddem_jax.partitioned import liggghts

    monkeypatch.setattr(liggghts.ctypes.util, "find_library", lambda name: None)

    def no_library(name):
        raise OSError(f"{name}: cannot open shared object file")

    monkeypatch.setattr(ctypes, "CDLL", no_library)
    with pytest.raises(pt.PartitionError, match="apt-get install liggghts libliggghts3"):
        liggghts._library()


def test_hello_of_another_protocol_or_units_is_refused():
    endpoint = transport.Endpoint(pt.OwnDem)
    cfg_json = output.config_json(cases.get("single-sphere"))
    kind, fields, _ = endpoint.handle("hello", dict(protocol=pt.PROTOCOL + 1, units="SI", config=cfg_json), {})
    assert kind == "error" and "protocol" in fields["message"] and endpoint.dem is None
    kind, fields, _ = endpoint.handle("hello", dict(protocol=pt.PROTOCOL, units="cgs", config=cfg_json), {})
    assert kind == "error" and "units 'cgs'" in fields["message"]
    with pytest.raises(pt.PartitionError, match="units 'cgs'"):
        messages.check_hello(dict(protocol=pt.PROTOCOL, units="cgs"), "DEM")


def test_a_second_hello_is_refused():
    endpoint = transport.Endpoint(pt.OwnDem)
    hello = messages.hello(config=output.config_json(cases.get("single-sphere")), dt=0.005)
    assert endpoint.handle(*hello)[0] == "hello"
    kind, fields, _ = endpoint.handle(*hello)
    assert kind == "error" and "second hello" in fields["message"]


def test_a_dem_sending_the_wrong_count_is_refused():
    class Short(pt.OwnDem):
        def particles(self):
            t, arrays = super().particles()
            return t, {k: v[:-1] for k, v in arrays.items()}

    with pytest.raises(pt.PartitionError, match=r"position of shape \(149, 3\), not \(150, 3\)"):
        pt.Coupled(f64("small-cloud"), pt.InProcess(Short))


def test_a_dem_child_that_exits_is_named_with_its_code():
    link = transport.spawn("own", timeout=120.0)
    try:
        link.start(dict(config=output.config_json(f64("single-sphere")), dt=0.005))
        link.process.kill()
        link.process.wait()
        with pytest.raises(pt.PartitionError, match=r"DEM process at ipc://.* exited \(code -9\)"):
            link.particles()
    finally:
        link.close()


def test_a_dem_on_another_clock_is_refused():
    class Late(pt.OwnDem):
        def particles(self):
            t, arrays = super().particles()
            return t + 1e-3, arrays

    with pytest.raises(pt.PartitionError, match="clock"):
        pt.Coupled(f64("single-sphere"), pt.InProcess(Late))


def test_dem_serve_refuses_a_bad_hello_then_stops_when_the_fluid_goes_quiet(tmp_path):
    address = f"ipc://{tmp_path}/dem"
    server = subprocess.Popen([sys.executable, "-m", "cfddem_jax.cli", "dem-serve", "--bind", address, "--timeout",
                               "3"], stderr=subprocess.PIPE, text=True)
    try:
        link = pt.ZmqLink(address, timeout=120.0, process=server)
        cfg_json = output.config_json(cases.get("single-sphere"))
        kind, fields, _ = link._call("hello", dict(protocol=99, units="SI", config=cfg_json), {}, "the hello")
        assert kind == "error" and "protocol 99" in fields["message"]
        link.start(dict(config=cfg_json, dt=0.005))  # a good hello: the DEM starts, then nothing more
        t0 = time.monotonic()
        code = server.wait(timeout=60)
        assert code == 1 and time.monotonic() - t0 < 30
        assert "the fluid side sent nothing for 3 s" in server.stderr.read()
    finally:
        server.kill()


def test_killed_dem_process_stops_the_fluid_with_a_message_and_a_readable_file(tmp_path):
    import re
    import threading

    address = f"ipc://{tmp_path}/dem"
    out = tmp_path / "run.h5"
    server = subprocess.Popen([sys.executable, "-m", "cfddem_jax.cli", "dem-serve", "--bind", address],
                              stderr=subprocess.DEVNULL)
    bound = time.monotonic() + 120
    while not os.path.exists(address[len("ipc://"):]) and time.monotonic() < bound:
        time.sleep(0.2)  # the fluid looks for a listener for at most its --dem-timeout
    fluid = subprocess.Popen([sys.executable, "-m", "cfddem_jax.cli", "run", "single-sphere", "--dem-connect", address,
                              "--dem-timeout", "5", "--t-end", "50", "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = []
    reader = threading.Thread(target=lambda: err.extend(iter(lambda: fluid.stderr.read(1), "")), daemon=True)
    reader.start()
    try:
        # Past the first output interval (both sides compiled): the progress bar has counted steps.
        deadline = time.monotonic() + 300
        while not re.search(r"\s[1-9]\d*/\d+", "".join(err)) and time.monotonic() < deadline:
            assert fluid.poll() is None, "".join(err)
            time.sleep(0.2)
        server.kill()
        killed = time.monotonic()
        fluid.wait(timeout=60)
        reader.join(timeout=10)
        text = "".join(err)
        assert fluid.returncode == 1, text
        assert time.monotonic() - killed < 5 + 15
        assert f"the DEM at {address} did not answer" in text and "within 5 s" in text
        assert "Traceback" not in text
        data = output.read(str(out))
        assert len(data["time"]) >= 2 and np.all(np.isfinite(data["particles/position"]))
    finally:
        server.kill()
        fluid.kill()


def test_cli_partitioned_run_writes_the_summary_with_its_timing(tmp_path, capsys):
    import json

    from cfddem_jax import cli

    out = tmp_path / "p.h5"
    code = cli.main(["run", "single-sphere", "--dem", "own", "--t-end", "0.05", "--out", str(out), "--quiet", "--json"])
    stdout, err = capsys.readouterr()
    assert code == 0, err
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["scheme"] == "serial" and summary["dem"] == "cfddem-jax DEM"
    assert summary["fluid_s"] > 0 and summary["dem_wait_s"] > 0 and summary["exchange_s"] > 0
    assert output.read_config(str(out)).coupling.scheme == "serial"
    assert output.read(str(out))["time"][-1] == pytest.approx(0.05, rel=1e-6)
    # A partitioned file does not restart: the DEM's state is not in it.
    code = cli.main(["run", "--restart", str(out), "--t-end", "0.1"])
    assert code == 2 and "partitioned run's DEM state" in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    (["--dem", "bogus"], "--dem bogus: own or liggghts[:IN_FILE]"),
    (["--dem", "own", "--dem-process", "--dem-connect", "tcp://127.0.0.1:1"], "give one of them"),
    (["--dem", "own", "--dem-timeout", "0"], "--dem-timeout 0.0: must be > 0"),
    (["--dem", "own", "--dem-connect", "tcp://127.0.0.1:1"], "leave out --dem"),
    (["--dem-connect", "nonsense"], "cannot reach a DEM at 'nonsense'"),
    # nothing listens: said within the --dem-timeout, not after the hello's startup wait (300 s)
    (["--dem-connect", "tcp://127.0.0.1:1", "--dem-timeout", "1"], "nothing listens at tcp://127.0.0.1:1"),
    (["--dem-connect", "ipc:///nonexistent/dem", "--dem-timeout", "1"], "no socket file /nonexistent/dem"),
    (["--set", "coupling.scheme=staggered"], "coupling.scheme = 'staggered': must be one of monolithic, serial, parallel"),
    (["--set", "coupling.scheme=parallel", "--set", "coupling.two_way=false"], "couples moving particles both ways"),
])
def test_cli_partitioned_bad_input_is_one_line(args, message, tmp_path, capsys):
    from cfddem_jax import cli

    code = cli.main(["run", "single-sphere", "--out", str(tmp_path / "x.h5"), "--quiet", *args])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x.h5").exists()
