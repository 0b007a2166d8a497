"""Output paths, checked before any computing starts, so that finished work is never lost to a
path that cannot be written and no existing file is replaced without ``--force``; and the
package's cache folder."""

from __future__ import annotations

import itertools
import os
import stat
from pathlib import Path


def cache_root() -> Path:
    """The folder the package keeps built things in (contact kernels, compiled programs):
    ``$CFDDEM_CACHE``, else ``~/.cache/cfddem-jax``."""
    return Path(os.environ.get("CFDDEM_CACHE") or Path.home() / ".cache" / "cfddem-jax")


def writable_folder(path: Path) -> bool:
    """Whether the folder ``path`` exists or can be made, and this process can write in it."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(path, os.W_OK | os.X_OK)


class OutputError(RuntimeError):
    """An output path that cannot be used (exists without --force, not a result file, ...)."""


def _not_regular(path) -> str | None:
    """What is at ``path`` when it is a device, pipe or socket (or a symbolic link to one); None
    for a regular file, a folder, or nothing."""
    try:
        mode = os.stat(path).st_mode
    except OSError:  # nothing there, or a link to nothing
        return None
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return None
    return ("a character device" if stat.S_ISCHR(mode) else "a block device" if stat.S_ISBLK(mode)
            else "a named pipe" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode)
            else "not a regular file")


def check_output(path, force: bool = False, option: str = "--out") -> str:
    """``path`` as a string if a new file can be written there; else :class:`OutputError` naming
    ``option``, the path and the cause. ``force`` allows replacing a regular file, or a symbolic
    link (the link is replaced, the file it names is left as it is); a device, pipe or socket
    (``/dev/null``) is never replaced, even with ``force``."""
    path = os.fspath(path)
    if not path:
        raise OutputError(f"{option}: empty path")
    if os.path.isdir(path):
        raise OutputError(f"{option} {path}: is a folder, not a file")
    kind = _not_regular(path)
    if kind is not None:
        raise OutputError(f"{option} {path}: is {kind}, not a regular file; it is not replaced, even with --force")
    if os.path.lexists(path) and not force:
        raise OutputError(f"{option} {path}: already exists; pass --force to replace it")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise OutputError(f"{option} {path}: the folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {path}: the folder {parent} cannot be written")
    return path


def sidecar_path(h5_path) -> str:
    """The XDMF sidecar (for ParaView) of a run's HDF5 file: the same name with ``.xdmf``
    (``RUN.h5`` -> ``RUN.xdmf``)."""
    root, _ = os.path.splitext(os.fspath(h5_path))
    return root + ".xdmf"


def check_sidecar(path, force: bool = False, option: str = "--out") -> str:
    """The sidecar of the run file ``path`` if it can be written: not a folder, device, pipe or
    socket, and (without ``force``) not there yet; else :class:`OutputError` naming ``option``."""
    path = os.fspath(path)
    side = sidecar_path(path)
    if os.path.isdir(side):
        raise OutputError(f"{option} {path}: its ParaView sidecar {side} is a folder, not a file")
    kind = _not_regular(side)
    if kind is not None:
        raise OutputError(f"{option} {path}: its ParaView sidecar {side} is {kind}, not a regular file; it is not "
                          f"replaced, even with --force")
    if os.path.lexists(side) and not force:
        raise OutputError(f"{option} {path}: its ParaView sidecar {side} already exists; pass --force to replace "
                          f"it, or name another output")
    return side


def check_result(path, force: bool = False, option: str = "--out") -> str:
    """:func:`check_output` for a run's HDF5 file and its XDMF sidecar, which is part of the output
    (:func:`check_sidecar`): a name ending in ``.xdmf``, whose sidecar would be the file itself, is
    refused."""
    path = os.fspath(path)
    root, ext = os.path.splitext(path)
    if ext.lower() == ".xdmf":
        raise OutputError(f"{option} {path}: .xdmf is the name of the ParaView sidecar that is written beside "
                          f"the HDF5 file (RUN.h5 and RUN.xdmf); name the HDF5 file, e.g. {option} {root}.h5")
    check_output(path, force, option)
    check_sidecar(path, force, option)
    return path


# ---------------------------------------------------------------------------
# Files written whole: through a temporary name beside the target, renamed when complete, and
# replacing only the file that was there when the job began (the rule output.Writer follows).

_PARTIALS = itertools.count(1)
ANY = object()  # write_file's default ``found``: whatever is at the path when the file is complete


def identity(path):
    """What tells one file at ``path`` from another written there later (device, inode, size,
    mtime); None when there is none. Taken when a job begins, it is the ``found`` of
    :func:`write_file`."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def partial_name(path) -> str:
    """A temporary name beside ``path`` for this process alone, ``ROOT.PID-N.partial.EXT``: it keeps
    ``path``'s suffix, by which image and movie writers choose the format."""
    root, ext = os.path.splitext(os.fspath(path))
    return f"{root}.{os.getpid()}-{next(_PARTIALS)}.partial{ext}"


def _claim(tmp: str, target: str) -> bool:
    """Move the finished ``tmp`` to ``target`` only if nothing is there (exclusively, by a hard
    link where the file system has them); False if something is."""
    try:
        os.link(tmp, target)
    except FileExistsError:
        return False
    except OSError:  # no hard links here (some network and FAT file systems)
        if os.path.lexists(target):
            return False
        os.replace(tmp, target)
        return True
    try:
        os.remove(tmp)
    except OSError:
        pass
    return True


def publish(tmp: str, path: str, found=ANY) -> str:
    """Put the finished file ``tmp`` at ``path`` and return where it is. ``found``: ``path``'s
    :func:`identity` when the job began (None: no file): ``path`` is replaced only while it is
    still that file, so that another job's result written there meanwhile is kept; this one then
    goes beside it under the first free name ``ROOT-2.EXT``, ``ROOT-3.EXT``, ..., which is returned."""
    path = os.fspath(path)
    if found is ANY or (found is not None and identity(path) == found):
        os.replace(tmp, path)
        return path
    if _claim(tmp, path):  # nothing there now (none was, or it was removed): no result is lost
        return path
    root, ext = os.path.splitext(path)
    k = 2
    while not _claim(tmp, f"{root}-{k}{ext}"):
        k += 1
    return f"{root}-{k}{ext}"


def write_file(path, write, found=ANY) -> str:
    """Write a whole file: ``write(tmp)`` writes it under a temporary name beside ``path``
    (:func:`partial_name`), which is then published there (:func:`publish`, with ``found``); on any
    failure or interruption the temporary is removed, so no partial file or stub is left, and the
    error is raised. Returns where the file is: ``path``, or the free name beside it."""
    path = os.fspath(path)
    tmp = partial_name(path)
    try:
        write(tmp)
        return publish(tmp, path, found)
    finally:
        if os.path.lexists(tmp):
            try:
                os.remove(tmp)
            except OSError:
                pass


def write_text(path, text: str, found=ANY) -> str:
    """Write ``text`` to ``path`` whole (:func:`write_file`, with ``found`` as there: by default
    whatever is at ``path`` then is replaced). Returns where the file is."""

    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)

    return write_file(path, write, found)


def check_folder(path, option: str = "--out", probe: int = 1 << 16) -> str:
    """``path`` as a string if a folder of results can be written there, checked before any
    computing: it is a folder or can be made one, this process may write in it (or in the folder
    that would hold it), and ``probe`` bytes can be written there (a full disk fails this). Else
    :class:`OutputError` naming ``option``, the path and the cause. Nothing is created."""
    import errno
    import tempfile

    path = os.fspath(path)
    if not path:
        raise OutputError(f"{option}: empty path")
    if os.path.lexists(path) and not os.path.isdir(path):
        raise OutputError(f"{option} {path}: is a file, not a folder")
    existing = os.path.abspath(path)
    while not os.path.lexists(existing):
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        raise OutputError(f"{option} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {path}: the folder {existing} cannot be written")
    if probe:
        try:
            with tempfile.TemporaryFile(dir=existing) as f:  # unnamed where it can be: nothing left behind
                f.write(b"\0" * probe)
                f.flush()
                os.fsync(f.fileno())
        except OSError as err:
            why = "the disk is full" if err.errno in (errno.ENOSPC, errno.EDQUOT) else (err.strerror or str(err))
            raise OutputError(f"{option} {path}: cannot write in {existing} ({why})") from None
    return path
