"""The DEM contact forces, their reverse-mode derivative and the neighbour-list update as compiled
CPU kernels (``_native/``: ``contact.cc``, ``law.h``, ``neighbours.cc``).

XLA runs ``dem.pair_forces`` + ``dem.wall_forces`` as some 300 kernels per substep, each writing
(N, K) intermediates to memory (see docs/design.md, "Speed on the CPU"). The kernel does the same
arithmetic in one loop over the particles and their neighbour slots, each pair once, with blocks
of rows handed to the threads of XLA's own intra-op pool; its backward pass (``contact_vjp``)
recomputes each contact and runs its derivative by hand (``law.h``). jax-md's rebuild of the dense
list is replaced by a counting-sort cell list, built inside one call that also does the substep's
skin check and history remap (``update_neighbours``). Both the contact kernel and the
update work in place on the histories and the list (XLA aliases their outputs to their inputs),
so a substep copies none of the (N, K) arrays.

The JAX version in dem.py stays the definition of the laws, and runs instead:

* on other platforms (GPU), where ``lax.platform_dependent`` picks the JAX branch;
* when the kernels cannot be built, or ``CFDDEM_NATIVE=0`` (needed for forward-mode derivatives,
  see ``contact_forces``);
* when ``dt`` is traced.

How it is built (``_kernel_recipe.py`` holds the sources, flags and names): at install, by
``setup.py``, with the system C++ compiler against the XLA FFI headers of the build environment's
jaxlib, into ``_native/`` under a name keyed by the sources, the flags and that jaxlib's version;
``installed`` finds it when the running jaxlib and sources are the same. Otherwise (no compiler at
install, another jaxlib, an edited source) on first use, with ``$CXX`` (else ``c++``) against the
running jaxlib's headers, into ``$CFDDEM_CACHE`` (default ``~/.cache/cfddem-jax``; if that cannot
be written, a private folder under the temporary directory, used only if it is this user's alone)
under a name keyed by the same and the compiler, so it is built once per change of any of them
(its time is in docs/user-guide.md). If that fails there is one warning, and the JAX version
runs. ``CFDDEM_NATIVE_THREADS`` caps the contact kernel's threads
(default: the cores this process may use; XLA's pool size caps it too).
"""

from __future__ import annotations

import ctypes
import functools
import os
import subprocess
import sys
import tempfile
import warnings
from importlib import metadata
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._kernel_recipe import FOLDER, LIBRARIES, command, compiler, installed_name, key
from .paths import cache_root, writable_folder

# (XLA target, symbol in the library) per kernel and precision
TARGETS = {(kernel, np.dtype(dtype)): (f"cfddem_{kernel}_{bits}", f"Cfddem{symbol}F{bits[1:]}")
           for kernel, symbol in (("contact", "Contact"), ("contact_vjp", "ContactVjp"), ("update", "Update"))
           for dtype, bits in ((np.float32, "f32"), (np.float64, "f64"))}


def _private(folder: Path) -> bool:
    """Whether ``folder`` belongs to this user and no one else may write it. A library is loaded
    into the process from the folder, so a folder in the shared temporary directory that another
    user made, or may write, is not used."""
    if not hasattr(os, "getuid"):
        return True
    try:
        st = folder.stat()
    except OSError:
        return False
    return st.st_uid == os.getuid() and not st.st_mode & 0o022


def _build_folder() -> Path:
    """Where a new library is built: ``cache_root()`` if it can be made and written, else
    ``cfddem-jax-<uid>`` under the temporary directory (made private), for a home that cannot be
    written. RuntimeError if neither can be used."""
    root = cache_root()
    if writable_folder(root):
        return root
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    folder = Path(tempfile.gettempdir()) / f"cfddem-jax-{uid}"
    try:
        folder.mkdir(mode=0o700, exist_ok=True)
    except OSError as err:
        raise RuntimeError(f"the cache {root} cannot be written and {folder} cannot be made ({err}); "
                           "set CFDDEM_CACHE to a folder you can write") from None
    if not _private(folder):
        raise RuntimeError(f"the cache {root} cannot be written, and {folder} belongs to another user or "
                           "others may write it; set CFDDEM_CACHE to a folder you can write")
    return folder


def installed(stem: str = "contact"):
    """The library ``stem`` compiled at install for this jaxlib and these sources (``setup.py``), or
    None (not compiled then, or compiled for another jaxlib, or its sources edited since)."""
    sources, ffi = LIBRARIES[stem]
    name = installed_name(stem, key(sources, ffi, metadata.version("jaxlib")))
    found = sorted(FOLDER.glob(f"{name}.*so")) + sorted(FOLDER.glob(f"{name}.so"))
    return found[0] if found else None


def build(stem: str = "contact") -> Path:
    """The shared library ``stem`` of ``_kernel_recipe.LIBRARIES``: the one compiled at install if it
    fits (``installed``), else one in the cache, compiled there first if need be.

    The cache is ``cache_root()``; where that cannot be written, the private folder of
    ``_build_folder``. A library already in ``cache_root()`` is used even if the folder is
    read-only (a prepared image); the temporary folder is looked in only when it is the one
    builds go to. Raises RuntimeError (with the compiler's message) when there is no compiler or
    it fails, or no folder can be used.
    """
    ready = installed(stem)
    if ready is not None:
        return ready
    sources, ffi = LIBRARIES[stem]
    cxx = compiler()
    if not cxx:
        raise RuntimeError("no C++ compiler found (set CXX)")
    name = f"{stem}-{key(sources, ffi, metadata.version('jaxlib'), cxx)}.so"
    if (cache_root() / name).exists():
        return cache_root() / name
    folder = _build_folder()
    out = folder / name
    if out.exists():
        return out
    if stem == "contact":  # the only long one: a first run would otherwise sit silent for its ~14 s
        print(f"cfddem-jax: compiling the contact kernels for this machine (about 15 s, once; kept in {folder})",
              file=sys.stderr, flush=True)
    # Compile beside the target and rename: concurrent processes never see half a file.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
    os.close(fd)
    cmd = command(cxx, sources, jax.ffi.include_dir() if ffi else None, tmp)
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
    """Whether the kernels are built and registered with XLA (builds them on the first call)."""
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


@functools.lru_cache(maxsize=1)
def exit_note():
    """``(arm(log_path), disarm())`` of ``_native/exit_note.cc``: armed, a process that a library
    ends from C (LIGGGHTS' exit on an input error) says so on stderr, with the last ERROR line of
    ``log_path``. None where it cannot be built (no compiler): the process then ends silently."""
    try:
        lib = ctypes.cdll.LoadLibrary(str(build("exit-note")))
    except (OSError, RuntimeError, subprocess.SubprocessError):
        return None
    lib.cfddem_exit_note_arm.argtypes = [ctypes.c_char_p]
    return (lambda log: lib.cfddem_exit_note_arm(os.fsencode(log))), lib.cfddem_exit_note_disarm


def threads() -> int:
    """The contact kernel's thread cap: $CFDDEM_NATIVE_THREADS, else the cores this process may use."""
    value = os.environ.get("CFDDEM_NATIVE_THREADS")
    if value:
        if not value.isdigit() or int(value) < 1:
            raise ValueError(f"CFDDEM_NATIVE_THREADS = {value!r}: must be a whole number >= 1")
        return int(value)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _attributes(box, hertz: bool, dt: float) -> dict:
    """The kernels' static settings as attributes (64-bit: XLA passes them as typed scalars). The
    law's constants are an input array, so that new constants reuse the compiled program."""
    return dict(hertz=np.int64(hertz), dt=np.float64(dt), size_x=np.float64(box.size[0]),
                size_y=np.float64(box.size[1]), size_z=np.float64(box.size[2]), periodic=periodic_mask(box.periodic),
                walls=axis_mask(box.plane_axes))


def _like(*arrays):
    return tuple(jax.ShapeDtypeStruct(a.shape, a.dtype) for a in arrays)


# Under jax.vmap (ensembles) each member's call runs in turn, on the member's own constants.
def _kernel(attrs, position, velocity, omega, history, wall_history, radius, mass, idx, constants):
    call = jax.ffi.ffi_call(TARGETS["contact", np.dtype(position.dtype)][0],
                            _like(position, position, history, wall_history), vmap_method="sequential",
                            input_output_aliases={5: 2, 6: 3})  # the histories, updated in place
    return call(position, velocity, omega, radius, mass, history, wall_history, idx.astype(jnp.int32), constants,
                threads=np.int64(threads()), **attrs)


def _kernel_vjp(attrs, position, velocity, omega, history, wall_history, radius, mass, idx, constants, *cotangents):
    call = jax.ffi.ffi_call(TARGETS["contact_vjp", np.dtype(position.dtype)][0],
                            _like(position, velocity, omega, history, wall_history, radius, mass),
                            vmap_method="sequential")
    return call(position, velocity, omega, radius, mass, history, wall_history, idx.astype(jnp.int32), constants,
                *cotangents, **attrs)


def usable(dtype, dt) -> bool:
    """Whether ``contact_forces`` can run the kernel for these inputs (else call the reference)."""
    return ("contact", np.dtype(dtype)) in TARGETS and not isinstance(dt, jax.core.Tracer) and enabled()


def contact_forces(box, hertz: bool, dt: float, reference, position, velocity, omega, history, wall_history,
                   radius, mass, idx, constants):
    """``reference(position, ..., idx, constants)`` (dem's JAX contact forces), evaluated by the
    kernels on the CPU.

    ``constants``: the law's (k_n, k_t, damping factor, E*, G*, friction, wall friction), an array
    of 7 (dem.LawConstants); ``hertz`` picks the law; ``dt`` a Python float (s).
    Returns (force (N, 3) N, torque (N, 3) N m, history (N, K, 3) m, wall_history (N, A, 3) m).

    Reverse mode (``jax.grad``, ``jax.vjp``) runs the compiled backward pass (``contact_vjp``) for
    the particles' arrays; it is checked against the JAX version's. Each pair is evaluated once,
    from the history in the slot of its smaller index, so that slot is where the history's
    cotangent goes (the JAX version splits it between the two slots, which hold -xi and xi);
    derivatives of anything the simulation computes are the same. The cotangent of the law's
    constants comes from the JAX version's reverse mode: it costs a JAX evaluation of the law per
    call, and only where a derivative with respect to a contact constant is asked for (otherwise
    XLA drops it as unused). Forward mode (``jax.jvp``, ``jax.jacfwd``) is not defined for it:
    set ``CFDDEM_NATIVE=0`` for that.
    """
    attrs = _attributes(box, hertz, dt)

    @jax.custom_vjp
    def forces(*args):
        return jax.lax.platform_dependent(*args, cpu=functools.partial(_kernel, attrs), default=reference)

    def forces_fwd(*args):
        return forces(*args), args

    def forces_bwd(args, cotangents):
        *floats, idx_, constants_ = args

        def kernel_vjp(*a):
            # The particles' arrays from the compiled backward pass, the law's constants from JAX's.
            constants_bar = jax.vjp(lambda k: reference(*floats, idx_, k), constants_)[1](cotangents)[0]
            return (*_kernel_vjp(attrs, *a), constants_bar)

        def jax_vjp(*a):
            return jax.vjp(lambda *f: reference(*f[:7], idx_, f[7]), *floats, constants_)[1](cotangents)

        *grads, constants_bar = jax.lax.platform_dependent(*args, *cotangents, cpu=kernel_vjp, default=jax_vjp)
        return (*grads, None, constants_bar)

    forces.defvjp(forces_fwd, forces_bwd)
    return forces(position, velocity, omega, history, wall_history, radius, mass, idx, constants)


def periodic_mask(periodic) -> np.int64:
    return axis_mask([a for a in range(3) if periodic[a]])


def axis_mask(axes) -> np.int64:
    return np.int64(sum(1 << a for a in axes))


def update_neighbours(position, reference, idx, history, reach: float, skin: float, size, periodic):
    """dem.update_neighbours on the CPU, in place: the list rebuilt for ``position`` (and each
    pair's history carried to its new slot) when a particle has moved more than ``skin`` / 2 (m)
    since ``reference``, the positions of the last build; otherwise the inputs unchanged.

    Returns (reference, idx, history, rebuilt, occupancy), the last two int32 scalars: rebuilt 0
    or 1; occupancy the largest row count of the rebuilt list (0 without a rebuild; more than
    the list's slots: its rows were cut, an overflow). Empty slots hold N. The outputs
    share the inputs' buffers, so a substep without a rebuild copies none of the arrays (XLA's
    conditional would copy the list and the histories every substep).
    The call has no derivative rule: ``dem._in_place_update`` gives it one (the history's
    cotangent back through the remap; the list and the positions carry none).
    """
    position = jax.lax.stop_gradient(position)
    scalar = jax.ShapeDtypeStruct((), jnp.int32)
    call = jax.ffi.ffi_call(TARGETS["update", np.dtype(position.dtype)][0],
                            (*_like(reference, idx, history), scalar, scalar), vmap_method="sequential",
                            input_output_aliases={1: 0, 2: 1, 3: 2})
    return call(position, reference, idx, history, reach=np.float64(reach), moved2=np.float64((0.5 * skin) ** 2),
                size_x=np.float64(size[0]), size_y=np.float64(size[1]), size_z=np.float64(size[2]),
                periodic=periodic_mask(periodic))
