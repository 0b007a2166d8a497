"""The ``cfddem`` console script's entry point, outside the package on purpose.

Importing any module of cfddem_jax runs cfddem_jax/__init__.py, which imports JAX: seconds, in
which a Ctrl-C would end in a KeyboardInterrupt traceback from the console-script wrapper, before
cfddem_jax.cli.main could say anything, or be swallowed by a garbage-collection callback of JAX's
("Exception ignored in: <function _xla_gc_callback ...>") and the command go on. Here the import
is inside a handler that remembers the Ctrl-C either way; this module imports nothing of the
project at the top (tests/test_streams.py checks it).
"""

import contextlib
import signal
import sys


@contextlib.contextmanager
def loading(stopped: list):
    """Within the block Ctrl-C raises KeyboardInterrupt, as ever, and is remembered in ``stopped``
    even where a callback swallows it (whose "Exception ignored" report is then not printed). Left
    alone where SIGINT is ignored (a background job) or handled by someone else. cfddem-calibrate's
    main uses it too."""
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return

    def handler(signum, frame):
        stopped.append(signum)
        raise KeyboardInterrupt

    hook = sys.unraisablehook

    def unraisable(info):
        if not (stopped and isinstance(info.exc_value, KeyboardInterrupt)):
            hook(info)

    signal.signal(signal.SIGINT, handler)
    sys.unraisablehook = unraisable
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.unraisablehook = hook


def cfddem() -> int:
    """``cfddem``: cfddem_jax.cli.main, with a Ctrl-C while it loads ending in one line, status 130."""
    stopped = []
    try:
        with loading(stopped):
            from cfddem_jax.cli import main
    except KeyboardInterrupt:
        stopped.append(signal.SIGINT)
    if stopped:  # raised, or swallowed on the way
        print("cfddem: interrupted", file=sys.stderr)
        return 130
    return main()


if __name__ == "__main__":
    sys.exit(cfddem())
