"""How the fluid reaches the DEM: in the same process, or over ZeroMQ to another process.

Both transports carry the same messages (:mod:`cfddem_jax.partitioned.messages`) to the same
:class:`Endpoint`, which builds the DEM side from the fluid's ``hello`` and answers each request.
The fluid side holds a link (:class:`InProcess` or :class:`ZmqLink`) with

* ``start(hello_fields) -> dict``: the handshake (the DEM's ``hello`` fields);
* ``particles() -> (time, arrays)``;
* ``submit(to_time, forcing) -> Pending``: the DEM starts the interval; ``Pending.wait()``
  returns ``(time, arrays)`` when it is done, so the fluid may compute meanwhile (the parallel
  scheme);
* ``close()``.

Every wait has a timeout (s): a DEM that dies or stops answering becomes a
:class:`~cfddem_jax.partitioned.messages.PartitionError` naming it, and a DEM process whose fluid
stops asking exits with one too (:func:`serve`).
"""

from __future__ import annotations

import concurrent.futures
import os
import subprocess
import sys
import time
from typing import Callable, Optional

from . import messages
from .messages import PartitionError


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
            messages.check_hello(fields, "fluid side")
            from ..config import from_dict, validate
            import json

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
            t, out = self.dem.advance(float(fields["to_time"]), arrays)
            return "particles", dict(time=t), out
        if kind == "close":
            self.dem.close()
            return "closed", {}, {}
        raise PartitionError(f"unknown message kind {kind!r}")


def _one_line(err) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}" if not isinstance(err, PartitionError) else text[0]


def _answer(kind, fields, arrays, side):
    if kind == "error":
        raise PartitionError(f"the {side} refused: {fields.get('message', '?')}")
    if kind != "particles":
        raise PartitionError(f"the {side} answered {kind!r} where particles were expected")
    return float(fields["time"]), arrays


class Pending:
    def __init__(self, wait):
        self._wait = wait

    def wait(self):
        return self._wait()


class InProcess:
    """The DEM in this process; an interval runs on a worker thread (XLA and LIGGGHTS release the
    GIL), so the parallel scheme's two halves overlap."""

    side = "DEM (in-process)"

    def __init__(self, make_dem: Callable, timeout: float = 600.0):
        self.endpoint = Endpoint(make_dem)
        self.timeout = timeout
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="dem")

    def _call(self, kind, fields, arrays):
        return self.endpoint.handle(kind, fields, arrays)

    def start(self, hello_fields):
        kind, fields, _ = self._call(*messages.hello(**hello_fields))
        if kind == "error":
            raise PartitionError(f"the {self.side} refused: {fields['message']}")
        messages.check_hello(fields, self.side)
        return fields

    def particles(self):
        return _answer(*self._call("state", {}, {}), self.side)

    def submit(self, to_time, forcing):
        future = self._pool.submit(self._call, "advance", dict(to_time=to_time), forcing)

        def wait():
            try:
                return _answer(*future.result(timeout=self.timeout), self.side)
            except concurrent.futures.TimeoutError:
                raise PartitionError(f"the {self.side} did not finish an interval within {self.timeout:g} s") from None

        return Pending(wait)

    def close(self):
        if self.endpoint.dem is not None:
            self._call("close", {}, {})
        self._pool.shutdown(wait=False)


class ZmqLink:
    """The DEM in another process, reached at ``address`` (``tcp://host:port``, ``ipc://path``) over a
    ZeroMQ REQ socket; ``process``: the DEM process if this side started it (its exit is then
    reported with its code)."""

    def __init__(self, address: str, timeout: float = 60.0, process: Optional[subprocess.Popen] = None):
        zmq = _zmq()
        self.address, self.timeout, self.process = address, timeout, process
        self.side = f"DEM process at {address}"
        self._ctx = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.REQ)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.connect(address)

    def _send(self, kind, fields, arrays):
        self._sock.send_multipart(messages.encode(kind, fields, arrays), copy=False)

    def _recv(self, what):
        zmq = _zmq()
        deadline = time.monotonic() + self.timeout
        while True:
            if self._sock.poll(200, zmq.POLLIN):
                return messages.decode(self._sock.recv_multipart())
            if self.process is not None and self.process.poll() is not None:
                raise PartitionError(f"the {self.side} exited (code {self.process.returncode}) during {what}")
            if time.monotonic() > deadline:
                raise PartitionError(f"the {self.side} did not answer {what} within {self.timeout:g} s")

    def _call(self, kind, fields, arrays, what):
        self._send(kind, fields, arrays)
        return self._recv(what)

    def start(self, hello_fields):
        kind, fields, _ = self._call(*messages.hello(**hello_fields), "the hello")
        if kind == "error":
            raise PartitionError(f"the {self.side} refused: {fields.get('message', '?')}")
        messages.check_hello(fields, self.side)
        return fields

    def particles(self):
        return _answer(*self._call("state", {}, {}, "a state request"), self.side)

    def submit(self, to_time, forcing):
        self._send("advance", dict(to_time=to_time), forcing)
        return Pending(lambda: _answer(*self._recv(f"the interval to t = {to_time:.6g} s"), self.side))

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


def _zmq():
    try:
        import zmq
    except ImportError:
        raise PartitionError("a DEM in another process needs pyzmq: pip install 'cfddem-jax[partitioned]'") from None
    return zmq


def serve(make_dem: Callable, address: str, timeout: float = 60.0, log=sys.stderr) -> int:
    """Answer one fluid side at ``address`` (bound) until it closes; 0 on a clean close, 1 when the
    fluid stops asking for ``timeout`` s after the hello (the message names it)."""
    zmq = _zmq()
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.REP)
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind(address)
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


def spawn(dem: str, timeout: float, address: Optional[str] = None):
    """Start ``cfddem dem-serve`` for ``dem`` (``own``, ``liggghts[:FILE]``) as a child process and
    return a :class:`ZmqLink` to it (``address``: default a fresh ``ipc://`` path)."""
    if address is None:
        import tempfile

        address = "ipc://" + os.path.join(tempfile.mkdtemp(prefix="cfddem-dem-"), "socket")
    cmd = [sys.executable, "-m", "cfddem_jax.cli", "dem-serve", "--bind", address, "--dem", dem,
           "--timeout", f"{timeout:g}"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
    return ZmqLink(address, timeout=timeout, process=proc)
