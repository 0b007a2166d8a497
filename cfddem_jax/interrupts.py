"""Signals that end a command keep its work: Ctrl-C, SIGTERM and SIGHUP all interrupt it as Ctrl-C does.

A batch system's SIGTERM or a closed terminal's SIGHUP would otherwise end the process at once,
before it says what it kept or writes the best constants of a fit. Under :func:`as_interrupt` they
raise :class:`Stopped`, a ``KeyboardInterrupt``, so every handler that keeps a run's frames on
Ctrl-C keeps them on these too; :func:`status` gives the exit status a shell expects (128 + the
signal's number: 130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP). A signal the process was told to
ignore (``nohup``'s SIGHUP, a background job's SIGINT) stays ignored.

A signal's exception is raised wherever Python happens to be, and that can be a garbage-collection
callback or a ``__del__`` (JAX's ``_xla_gc_callback`` while it starts up), where Python prints
"Exception ignored in: ..." and goes on as if nothing happened. Under :func:`as_interrupt` such a
swallowed interruption is remembered (silently) and :func:`check`, which the commands call once per
chunk of work, raises it again there, where the usual handlers keep what was done.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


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


class _Block:
    """What one :func:`as_interrupt` block has seen: the exception its first signal raised, and
    whether that exception was swallowed (reported to ``sys.unraisablehook``) instead of raised."""

    def __init__(self):
        self.signum = None
        self.error = None
        self.swallowed = False

    def raise_(self, signum: int):
        self.signum, self.swallowed = signum, False
        self.error = KeyboardInterrupt() if signum == signal.SIGINT else Stopped(signum)
        raise self.error


_block = None  # the innermost as_interrupt block of the main thread


def check() -> None:
    """Raise, here, the interruption whose exception a callback swallowed (see the module's
    docstring): a ``KeyboardInterrupt`` for Ctrl-C, :class:`Stopped` for the others. Nothing
    otherwise, and nothing outside :func:`as_interrupt`. Cheap: call it once per chunk of work."""
    block = _block
    if block is not None and block.swallowed:
        block.raise_(block.signum)


@contextlib.contextmanager
def as_interrupt(signums=SIGNALS):
    """Within the block, the first of ``signums`` to arrive raises ``KeyboardInterrupt`` (Ctrl-C) or
    :class:`Stopped`; later ones are ignored, so that a second signal cannot cut short the writing of
    what the first one kept, unless the first one's exception was swallowed (then :func:`check`
    raises it again, and so does the next signal). Signals set to be ignored stay ignored."""
    global _block
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may set handlers
        return
    block = _Block()

    def handler(signum, frame):
        if block.error is None or block.swallowed:
            block.raise_(signum)

    previous_hook = sys.unraisablehook

    def unraisable(info):
        if block.error is not None and info.exc_value is block.error:
            block.swallowed = True  # raised again by check(), or by the next signal; not printed
            return
        previous_hook(info)

    previous = {}
    for s in signums:
        if signal.getsignal(s) is not signal.SIG_IGN:
            previous[s] = signal.signal(s, handler)
    outer, _block = _block, block
    sys.unraisablehook = unraisable
    try:
        yield
    finally:
        sys.unraisablehook = previous_hook
        _block = outer
        for s, old in previous.items():
            signal.signal(s, signal.SIG_DFL if old is None else old)  # None: set outside Python
