"""Signals that end a command keep its work: SIGTERM and SIGHUP interrupt it as Ctrl-C does.

A batch system's SIGTERM or a closed terminal's SIGHUP would otherwise end the process at once,
before it says what it kept or writes the best constants of a fit. Under :func:`as_interrupt` they
raise :class:`Stopped`, a ``KeyboardInterrupt``, so every handler that keeps a run's frames on
Ctrl-C keeps them on these too; :func:`status` gives the exit status a shell expects (128 + the
signal's number: 130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP).
"""

from __future__ import annotations

import contextlib
import signal
import threading

SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name))


class Stopped(KeyboardInterrupt):
    """The command was stopped by signal ``signum`` (not Ctrl-C)."""

    def __init__(self, signum: int):
        self.signum = signum
        self.name = signal.Signals(signum).name
        super().__init__(self.name)


def status(err: BaseException) -> int:
    """The exit status for an interruption: 128 + the signal's number."""
    return 128 + (err.signum if isinstance(err, Stopped) else int(signal.SIGINT))


def describe(err: BaseException) -> str:
    """'interrupted' for Ctrl-C, 'stopped by SIGTERM' (...) for the others."""
    return f"stopped by {err.name}" if isinstance(err, Stopped) else "interrupted"


@contextlib.contextmanager
def as_interrupt(signums=SIGNALS):
    """Within the block, the first of ``signums`` to arrive raises :class:`Stopped`; later ones are
    ignored, so that a second signal cannot cut short the writing of what the first one kept."""
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may set handlers
        return
    fired = []

    def handler(signum, frame):
        if not fired:
            fired.append(signum)
            raise Stopped(signum)

    previous = {s: signal.signal(s, handler) for s in signums}
    try:
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)
