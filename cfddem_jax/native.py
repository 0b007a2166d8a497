"""The DEM contact forces and neighbour-list rebuild as compiled CPU kernels (``_native/contact.cc``).

XLA runs ``dem.pair_forces`` + ``dem.wall_forces`` as some 300 kernels per substep, each writing
(N, K) intermediates to memory (see docs/design.md, "Speed on the CPU"). The kernel does the same
arithmetic in one loop over the particles and their neighbour slots, each pair once, with blocks
of rows handed to the threads of XLA's own intra-op pool. jax-md's rebuild of the dense list is
replaced by a counting-sort cell list (``neighbour_list``).

When it is used: for the value of the contact forces on the CPU. Everything else runs the JAX
version in dem.py, which stays the definition of the laws:

* under differentiation: the kernel's JVP rule is the JAX version's, so forward- and reverse-mode
  derivatives (and the primal computed alongside them) are exactly those of dem.py;
* on other platforms (GPU), where ``lax.platform_dependent`` picks the JAX branch;
* when the kernel cannot be built, or ``CFDDEM_NATIVE=0``.

How it is built: on first use, with the system C++ compiler (``$CXX``, else ``c++``) against the
XLA FFI headers that ship with jaxlib, into ``$CFDDEM_CACHE`` (default ``~/.cache/cfddem-jax``)
under a name keyed by the source, the compiler, its flags and the jaxlib version. It takes a few
seconds once; nothing happens at install. If it fails there is one warning, and the JAX version
runs. ``CFDDEM_NATIVE_THREADS`` caps the contact kernel's threads (default: the cores this process
may use; XLA's pool size caps it too).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from importlib import metadata
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

SOURCE = Path(__file__).with_name("_native") / "contact.cc"
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno", "-pthread")
# (XLA target, symbol in the library) per kernel and precision
TARGETS = {(kernel, np.dtype(dtype)): (f"cfddem_{kernel}_{bits}", f"Cfddem{kernel.capitalize()}F{bits[1:]}")
           for kernel in ("contact", "neighbours") for dtype, bits in ((np.float32, "f32"), (np.float64, "f64"))}


def _cache_dir() -> Path:
    return Path(os.environ.get("CFDDEM_CACHE") or Path.home() / ".cache" / "cfddem-jax")


def build() -> Path:
    """Compile the kernel if it is not in the cache; returns the shared library's path.

    Raises RuntimeError (with the compiler's message) when there is no compiler or it fails.
    """
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if not cxx:
        raise RuntimeError("no C++ compiler found (set CXX)")
    key = hashlib.sha256()
    for part in (SOURCE.read_bytes(), cxx.encode(), " ".join(FLAGS).encode(), metadata.version("jaxlib").encode()):
        key.update(part)
    out = _cache_dir() / f"contact-{key.hexdigest()[:16]}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    # Compile beside the target and rename: concurrent processes (test workers) never see half a file.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = [cxx, *FLAGS, f"-I{jax.ffi.include_dir()}", str(SOURCE), "-o", tmp]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if res.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return out


@functools.lru_cache(maxsize=1)
def enabled() -> bool:
    """Whether the kernel is built and registered with XLA (builds it on the first call)."""
    if os.environ.get("CFDDEM_NATIVE", "1") == "0":
        return False
    try:
        lib = ctypes.cdll.LoadLibrary(str(build()))
        for name, symbol in TARGETS.values():
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    except (OSError, RuntimeError, subprocess.SubprocessError) as err:
        warnings.warn(f"cfddem-jax: the compiled contact kernel is not available, the DEM runs its JAX version "
                      f"(several times slower on the CPU). CFDDEM_NATIVE=0 silences this. Reason: {err}",
                      RuntimeWarning, stacklevel=2)
        return False
    return True


def threads() -> int:
    if os.environ.get("CFDDEM_NATIVE_THREADS"):
        return max(1, int(os.environ["CFDDEM_NATIVE_THREADS"]))
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _kernel(cm, damp: float, dt: float, position, velocity, omega, history, wall_history, radius, mass, idx):
    dtype = position.dtype
    target = TARGETS["contact", np.dtype(dtype)][0]
    like = lambda a: jax.ShapeDtypeStruct(a.shape, dtype)  # noqa: E731
    call = jax.ffi.ffi_call(target, (like(position), like(position), like(history), like(wall_history)),
                            vmap_method="sequential")
    size = [np.float64(s) for s in cm.size]
    return call(position, velocity, omega, radius, mass, history, wall_history, idx.astype(jnp.int32),
                hertz=np.int64(cm.model == "hertz"), k_n=np.float64(cm.k_n), k_t=np.float64(cm.k_t),
                damp=np.float64(damp), e_star=np.float64(cm.e_star), g_star=np.float64(cm.g_star),
                dt=np.float64(dt), friction=np.float64(cm.friction), wall_friction=np.float64(cm.wall_friction),
                size_x=size[0], size_y=size[1], size_z=size[2],
                periodic=periodic_mask(cm.periodic), threads=np.int64(threads()))


def usable(dtype, dt) -> bool:
    """Whether ``contact_forces`` can run the kernel for these inputs (else call the reference)."""
    return ("contact", np.dtype(dtype)) in TARGETS and not isinstance(dt, jax.core.Tracer) and enabled()


def contact_forces(cm, damp: float, dt: float, reference, position, velocity, omega, history, wall_history, radius,
                   mass, idx):
    """``reference(position, ..., idx)`` (dem's JAX contact forces), evaluated by the kernel on the CPU.

    ``damp`` is the damping factor of ``cm``'s law (dem.damping_factor); ``dt`` a Python float (s).
    Returns (force (N, 3) N, torque (N, 3) N m, history (N, K, 3) m, wall_history (N, A, 3) m).
    """

    @jax.custom_jvp
    def forces(*args):
        return jax.lax.platform_dependent(*args, cpu=functools.partial(_kernel, cm, damp, dt), default=reference)

    @forces.defjvp
    def forces_jvp(primals, tangents):
        *floats, idx_ = primals
        return jax.jvp(lambda *a: reference(*a, idx_), tuple(floats), tuple(tangents[:-1]))

    return forces(position, velocity, omega, history, wall_history, radius, mass, idx)


def periodic_mask(periodic) -> np.int64:
    return np.int64(sum(1 << a for a in range(3) if periodic[a]))


def neighbour_list(position, capacity: int, reach: float, size, periodic):
    """Every j != i within ``reach`` (m) of particle i, as jax-md's dense format on the CPU.

    Returns (idx (N, capacity) int32, empty slots N; occupancy: the largest row count, int32 scalar;
    rows longer than ``capacity`` are cut, so occupancy > capacity means overflow). The list is
    integer-valued: ``position`` is taken under stop_gradient.
    """
    position = jax.lax.stop_gradient(position)
    n = position.shape[0]
    target = TARGETS["neighbours", np.dtype(position.dtype)][0]
    call = jax.ffi.ffi_call(target, (jax.ShapeDtypeStruct((n, capacity), jnp.int32),
                                     jax.ShapeDtypeStruct((), jnp.int32)), vmap_method="sequential")
    return call(position, reach=np.float64(reach), size_x=np.float64(size[0]), size_y=np.float64(size[1]),
                size_z=np.float64(size[2]), periodic=periodic_mask(periodic))
