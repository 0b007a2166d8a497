"""The install step that compiles the DEM contact kernels into the package (everything else is
declared in pyproject.toml).

The kernels (``cfddem_jax/_native/*.cc``) are C++ against the XLA FFI headers of the jaxlib in the
build environment. Each library lands in ``cfddem_jax/_native/`` under the name
``cfddem_jax/_kernel_recipe.py`` gives it (its sources, flags and that jaxlib's version), where
``cfddem_jax/native.py`` looks first, so the first run does not wait for a compiler. Without a
compiler, or if it fails, the install goes on with a message: the kernels are then compiled at
first use where a compiler exists, else the JAX version of the laws runs.
"""

import importlib.util
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("_kernel_recipe", HERE / "cfddem_jax" / "_kernel_recipe.py")
recipe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recipe)


def _say(text):
    print(f"cfddem-jax: {text}", file=sys.stderr, flush=True)


def _jaxlib():
    """``(version, include folder)`` of the build environment's jaxlib, or None."""
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or spec.origin is None:
        return None
    return metadata.version("jaxlib"), Path(spec.origin).parent / "include"


class BuildKernels(build_ext):
    """Builds each library with the C++ compiler; a failure is said and the install goes on."""

    def build_extension(self, ext):
        stem, (sources, ffi) = ext.stem, recipe.LIBRARIES[ext.stem]
        out = Path(self.get_ext_fullpath(ext.name))
        cxx = recipe.compiler()
        if cxx is None:
            _say(f"no C++ compiler (set CXX): {stem} was not compiled; the contact kernels are then tried at "
                 "first use, and without a compiler the DEM runs the JAX version of the laws (several times "
                 "slower on the CPU)")
            return
        out.parent.mkdir(parents=True, exist_ok=True)
        cmd = recipe.command(cxx, sources, ext.include_dir if ffi else None, out)
        _say(f"compiling {out.name} from {', '.join(sources)}" + (" (about 15 s)" if stem == "contact" else ""))
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            out.unlink(missing_ok=True)
            _say(f"compiling {stem} failed; it is tried again at first use:\n"
                 f"{' '.join(cmd)}\n{res.stderr[-2000:]}")
            return
        _say(f"compiled {out.name} in {time.perf_counter() - t0:.0f} s")


def _extensions():
    jaxlib = _jaxlib()
    if jaxlib is None:
        _say("jaxlib is not in the build environment: the kernels are compiled at first use instead")
        return []
    version, include = jaxlib
    exts = []
    for stem, (sources, ffi) in recipe.LIBRARIES.items():
        name = "cfddem_jax._native." + recipe.installed_name(stem, recipe.key(sources, ffi, version))
        ext = Extension(name, sources=[])
        ext.stem, ext.include_dir = stem, include
        exts.append(ext)
    return exts


setup(ext_modules=_extensions(), cmdclass={"build_ext": BuildKernels})
