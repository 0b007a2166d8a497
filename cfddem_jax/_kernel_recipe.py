"""How the compiled kernels of ``_native/`` are built: their sources, flags, the key a built library
is known by, and the compiler's command line.

Imports nothing but the standard library, so the install step (``setup.py``, which loads this file
by its path, with no JAX and no package import) and ``native.py`` (at first use) build the same
libraries under the same names.
"""

import hashlib
import os
import shutil
from pathlib import Path

FOLDER = Path(__file__).with_name("_native")
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno", "-pthread")
# stem -> (sources, whether it is compiled against jaxlib's XLA FFI headers)
LIBRARIES = {"contact": (("contact.cc", "neighbours.cc"), True), "exit-note": (("exit_note.cc",), False)}


def key(sources, ffi: bool, jaxlib_version: str, *extra: str) -> str:
    """16 hex digits naming a library built from ``sources`` (and, with ``ffi``, every header of
    ``_native/``) with ``FLAGS`` against jaxlib ``jaxlib_version``; ``extra``: anything else it
    depends on (the compiler, for a build at first use)."""
    digest = hashlib.sha256()
    headers = [path for path in sorted(FOLDER.iterdir()) if path.suffix == ".h"] if ffi else []
    for path in [*headers, *(FOLDER / source for source in sources)]:
        digest.update(path.read_bytes())
    for part in (" ".join(FLAGS), jaxlib_version, *extra):
        digest.update(part.encode())
    return digest.hexdigest()[:16]


def installed_name(stem: str, digest: str) -> str:
    """The module name (a Python identifier) of a library compiled at install, inside ``_native``."""
    return f"{stem.replace('-', '_')}_{digest}"


def compiler():
    """The C++ compiler: ``$CXX``, else ``c++`` or ``g++`` on the path; None if there is none."""
    return os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")


def command(cxx: str, sources, include_dir, out) -> list:
    """The compiler's command line building ``sources`` into the shared library ``out``."""
    include = [f"-I{include_dir}"] if include_dir else []
    return [cxx, *FLAGS, *include, *(str(FOLDER / source) for source in sources), "-o", str(out)]
