"""How the fluid reaches the DEM: in the same process, or over ZeroMQ to another process.

Both transports carry the same messages (:mod:`cfddem_jax.partitioned.messages`) to the same
:class:`Endpoint`, which builds the DEM side from the fluid's ``hello`` and answers each request.
The fluid side holds a link (:class:`InProcess` or :class:`ZmqLink`) with

* ``start(hello_fields) -> dict``: the handshake (the DEM's ``hello`` fields);
* ``particles() -> (time, arrays)``;
* ``submit(to_time, forcing) -> Pending``: the DEM starts the interval; ``Pending.wait()``
  returns ``(time, arrays)`` when it is done (``arrays["dem_s"]``: the DEM's own seconds on it),
  so the fluid may compute meanwhile (the parallel scheme);
* ``close()``.

Every wait has a timeout (s): a DEM that dies or stops answering becomes a
:class:`~cfddem_jax.partitioned.messages.PartitionError` naming it, and a DEM process whose fluid
stops asking exits with one too (:func:`serve`). The hello and the first interval, which start
the DEM and compile both sides, wait at least :data:`STARTUP` seconds.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from typing import Callable, Optional

from ..config import from_dict, validate
from . import messages
from .liggghts import last_error
from .messages import PartitionError

STARTUP = 300.0  # s: the least a link waits for the hello and the first interval (imports, compilation)


class Endpoint:
    """The DEM's end of a link: ``make_dem(cfg) -> DEM side`` is called on the fluid's ``hello``."""

    def __init__(self, make_dem: Callable):
        self.make_dem = make_dem
        self.dem = None

    def handle(self, kind, fields, arrays):
        try:
            return self._handle(kind, fields, arrays)
        except Exception as err:  # every failure goes back to the fluid as one line
            return "error", dict(message=_one_line(err)), {}

    def _handle(self, kind, fields, arrays):
        if kind == "hello":
            if self.dem is not None:
                raise PartitionError("a second hello: this DEM already serves a run")
            messages.check_hello(fields, "fluid side")
            self.dem = self.make_dem(validate(from_dict(json.loads(fields["config"]))))
            return messages.hello(**self.dem.hello())
        if self.dem is None:
            raise PartitionError(f"{kind!r} before hello")
        if kind == "state":
            t, out = self.dem.particles()
            return "particles", dict(time=t), out
        if kind == "advance":
            missing = [k for k in messages.FORCING if k not in arrays]
            if missing:
                raise PartitionError(f"advance without {', '.join(missing)}")
            t0 = time.perf_counter()
            t, out = self.dem.advance(float(fields["to_time"]), arrays)
            return "particles", dict(time=t, dem_s=time.perf_counter() - t0), out
        if kind == "close":
            self.dem.close()
            return "closed", {}, {}
        raise PartitionError(f"unknown message kind {kind!r}")


def _one_line(err) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}" if not isinstance(err, PartitionError) else text[0]


def _hello_answer(kind, fields, arrays, side):
    """The DEM's hello fields, checked (protocol, units); its error as a :class:`PartitionError`."""
    if kind == "error":
        raise PartitionError(f"the {side} could not start: {fields.get('message', '?')}")
    messages.check_hello(fields, side)
    return fields


def _answer(kind, fields, arrays, side):
    if kind == "error":
        raise PartitionError(f"the {side} failed: {fields.get('message', '?')}")
    if kind != "particles":
        raise PartitionError(f"the {side} answered {kind!r} where particles were expected")
    if "dem_s" in fields:  # the DEM's own compute time of the interval (s), for the timing split
        arrays = dict(arrays, dem_s=fields["dem_s"])
    return float(fields["time"]), arrays


class Pending:
    def __init__(self, wait):
        self._wait = wait

    def wait(self):
        return self._wait()


class InProcess:
    """The DEM in this process. Every call runs on one worker thread (a daemon: a DEM that hangs
    cannot hold the process at exit); XLA and LIGGGHTS release the GIL, so the parallel scheme's two
    halves overlap. ``timeout`` (s) bounds each wait."""

    side = "DEM (in this process)"

    def __init__(self, make_dem: Callable, timeout: float = 60.0):
        self.endpoint = Endpoint(make_dem)
        self.timeout = timeout
        self._jobs = queue.Queue()
        self._hung = False
        self._answered = 0  # intervals answered: the timeout applies from the second on
        threading.Thread(target=self._work, name="cfddem-dem", daemon=True).start()

    def _work(self):
        while True:
            job = self._jobs.get()
            if job is None:
                return
            call, box, done = job
            box.append(self.endpoint.handle(*call))
            done.set()

    def _submit(self, kind, fields, arrays, what):
        box, done = [], threading.Event()
        self._jobs.put(((kind, fields, arrays), box, done))
        timeout = self.timeout if self._answered >= 1 else max(self.timeout, STARTUP)

        def wait():
            if not done.wait(timeout):
                self._hung = True
                raise PartitionError(f"the {self.side} did not finish {what} within {timeout:g} s")
            self._answered += kind == "advance"
            return box[0]

        return wait

    def start(self, hello_fields):
        return _hello_answer(*self._submit(*messages.hello(**hello_fields), "the hello")(), self.side)

    def particles(self):
        return _answer(*self._submit("state", {}, {}, "a state request")(), self.side)

    def submit(self, to_time, forcing):
        wait = self._submit("advance", dict(to_time=to_time), forcing, f"the interval to t = {to_time:.6g} s")
        return Pending(lambda: _answer(*wait(), self.side))

    def close(self):
        if not self._hung and self.endpoint.dem is not None:
            try:
                self._submit("close", {}, {}, "closing")()
            except PartitionError:
                pass
        self._jobs.put(None)


class ZmqLink:
    """The DEM in another process, reached at ``address`` (``tcp://host:port``, ``ipc://path``) over a
    ZeroMQ REQ socket; ``process``: the DEM process if this side started it (its exit is then
    reported with its code)."""

    def __init__(self, address: str, timeout: float = 60.0, process: Optional[subprocess.Popen] = None,
                 folder: Optional[str] = None):
        zmq = _zmq()
        self._folder = folder  # the ipc socket's folder, removed on close
        self.address, self.timeout, self.process = address, timeout, process
        self.side = f"DEM process at {address}" if process is not None else f"DEM at {address}"
        self._ctx = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.REQ)
        self._sock.setsockopt(zmq.LINGER, 0)
        # After a timeout the socket may send again (close), and a late answer is not taken for the next.
        self._sock.setsockopt(zmq.REQ_RELAXED, 1)
        self._sock.setsockopt(zmq.REQ_CORRELATE, 1)
        try:
            check_port(address)
            self._sock.connect(address)
        except PartitionError:
            self._sock.close(0)
            raise
        except zmq.ZMQError as err:
            self._sock.close(0)
            raise PartitionError(f"cannot reach a DEM at {address!r}: {err} (tcp://HOST:PORT or ipc://PATH)") from None
        if process is None:
            # ZeroMQ queues a request for a peer that may come later, so a wrong address would only
            # show when the hello's long startup wait ran out: look for a listener now.
            problem = _nothing_listens(address, min(timeout, 10.0))  # a server started with us may bind late
            if problem:
                self._sock.close(0)
                raise PartitionError(f"nothing listens at {address} ({problem}); start `cfddem dem-serve --bind "
                                     f"{address}` there first")
        self.log = None  # the DEM's log file, if its hello names one
        self._started = False  # an interval was asked for

    def _send(self, kind, fields, arrays):
        self._sock.send_multipart(messages.encode(kind, fields, arrays), copy=False)

    def _recv(self, what, startup=False):
        zmq = _zmq()
        timeout = max(self.timeout, STARTUP) if startup else self.timeout
        deadline = time.monotonic() + timeout
        while True:
            if self._sock.poll(200, zmq.POLLIN):
                return messages.decode(self._sock.recv_multipart())
            if self.process is not None and self.process.poll() is not None:
                raise PartitionError(f"the {self.side} exited (code {self.process.returncode}) during {what}"
                                     + last_error(self.log))
            if time.monotonic() > deadline:
                raise PartitionError(f"the {self.side} did not answer {what} within {timeout:g} s")

    def _call(self, kind, fields, arrays, what, startup=False):
        self._send(kind, fields, arrays)
        return self._recv(what, startup)

    def start(self, hello_fields):
        fields = _hello_answer(*self._call(*messages.hello(**hello_fields), "the hello", startup=True), self.side)
        self.log = fields.get("log") or self.log
        return fields

    def particles(self):
        return _answer(*self._call("state", {}, {}, "a state request"), self.side)

    def submit(self, to_time, forcing):
        self._send("advance", dict(to_time=to_time), forcing)
        first, self._started = not self._started, True

        def wait():
            return _answer(*self._recv(f"the interval to t = {to_time:.6g} s", startup=first), self.side)

        return Pending(wait)

    def close(self):
        try:
            self._send("close", {}, {})
            if self._sock.poll(int(min(self.timeout, 5.0) * 1000)):
                self._sock.recv_multipart()
        except Exception:
            pass
        self._sock.close(0)
        if self.process is not None:
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)


def check_port(address: str) -> None:
    """A PartitionError for a tcp:// port outside 1..65535 (ZeroMQ takes 99999 as 99999 mod 65536)."""
    scheme, _, rest = address.partition("://")
    port = rest.rpartition(":")[2]
    if scheme == "tcp" and port.isdigit() and not 1 <= int(port) <= 65535:
        raise PartitionError(f"{address}: port {port} is not in 1..65535")


def _nothing_listens(address: str, wait: float) -> str:
    """Why no DEM server is at ``address`` after looking for ``wait`` s ('' when something accepts
    connections there, or the transport is one this cannot look at)."""
    scheme, _, rest = address.partition("://")
    host, _, port = rest.rpartition(":")
    if scheme not in ("ipc", "tcp") or (scheme == "tcp" and not port.isdigit()):
        return ""  # the hello's wait decides
    deadline = time.monotonic() + wait
    while True:
        if scheme == "ipc":
            problem = "" if os.path.exists(rest) else f"no socket file {rest}"
        else:
            try:
                with socket.create_connection((host.strip("[]") or "localhost", int(port)), timeout=wait):
                    problem = ""
            except OSError as err:
                problem = err.strerror or str(err)
        if not problem or time.monotonic() > deadline:
            return problem
        time.sleep(0.2)


def _zmq():
    try:
        import zmq
    except ImportError:
        raise PartitionError("a DEM in another process needs pyzmq: pip install pyzmq") from None
    return zmq


def serve(make_dem: Callable, address: str, timeout: float = 60.0, log=sys.stderr, quiet: bool = False) -> int:
    """Answer one fluid side at ``address`` (bound) until it closes, then return: one run per
    ``serve``. Waits for the hello as long as it takes; 0 on a clean close, 1 when the fluid stops
    asking for ``timeout`` s after the hello (the message names it)."""
    zmq = _zmq()
    ctx = zmq.Context.instance()
    check_port(address)
    sock = ctx.socket(zmq.REP)
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind(address)
    if not quiet:
        print(f"cfddem dem-serve: listening at {address}", file=log, flush=True)
    endpoint = Endpoint(make_dem)
    started = False
    try:
        while True:
            if not sock.poll(int(timeout * 1000) if started else -1, zmq.POLLIN):
                print(f"cfddem dem-serve: the fluid side sent nothing for {timeout:g} s; stopping", file=log)
                return 1
            try:
                kind, fields, arrays = messages.decode(sock.recv_multipart())
            except PartitionError as err:
                sock.send_multipart(messages.encode("error", dict(message=str(err)), {}))
                continue
            reply = endpoint.handle(kind, fields, arrays)
            sock.send_multipart(messages.encode(*reply), copy=False)
            started = started or (kind == "hello" and reply[0] == "hello")
            if reply[0] == "error" and kind == "hello":
                print(f"cfddem dem-serve: refused the fluid side: {reply[1]['message']}", file=log)
            if kind == "close":
                return 0
    finally:
        sock.close(0)
        if address.startswith("ipc://"):  # the socket file, so that the address can serve again
            try:
                os.remove(address[len("ipc://"):])
            except OSError:
                pass


def spawn(dem: str, timeout: float, address: Optional[str] = None):
    """Start ``cfddem dem-serve`` for ``dem`` (``own``, ``liggghts[:FILE]``) as a child process and
    return a :class:`ZmqLink` to it (``address``: default a fresh ``ipc://`` path)."""
    folder = None
    if address is None:
        folder = tempfile.mkdtemp(prefix="cfddem-dem-")
        address = "ipc://" + os.path.join(folder, "socket")
    log = os.path.join(folder or tempfile.mkdtemp(prefix="cfddem-dem-"), "dem.log")
    name, sep, path = dem.partition(":")
    if path:
        dem = f"{name}{sep}{os.path.abspath(path)}"  # the child starts elsewhere (below)
    cmd = [sys.executable, "-m", "cfddem_jax.cli", "dem-serve", "--bind", address, "--dem", dem,
           "--timeout", f"{timeout:g}", "--quiet", "--log", log]
    # Started in this package's parent folder: ``-m`` puts the working folder first on the import
    # path, where another checkout of cfddem_jax may lie.
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, cwd=os.path.dirname(here))
    link = ZmqLink(address, timeout=timeout, process=proc, folder=folder)
    link.log = log
    return link
