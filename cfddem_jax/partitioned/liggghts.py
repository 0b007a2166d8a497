"""LIGGGHTS 3.8 as the DEM side of a partitioned run, through its C library (ctypes).

Install it with ``apt-get install liggghts libliggghts3`` (Debian, Ubuntu). The library is opened
without MPI (one rank) in this process; ``cfddem run CASE --dem liggghts --dem-process`` puts it in
a process of its own, which also turns a LIGGGHTS error (LIGGGHTS ends its process on one) into a
message naming the DEM side instead of the end of the run.

**The input.** By default :func:`input_commands` writes one from the configuration: the box
with its periodic and walled sides, the particles (a data file: ids, diameters, density,
positions, velocities), the contact law and the walls (atom type 1 the particles, type 2 the
walls' material, so the wall friction is its own), gravity, ``nve/sphere`` and the DEM step
``time.dt / coupling.substeps``. ``contact.model = hertz`` is LIGGGHTS' ``hertz`` with Young's
modulus, Poisson's ratio, restitution and friction (our Hertz law is LIGGGHTS'); ``linear`` is
``hooke/stiffness`` with k_n, k_t and the damping per effective mass that gives the restitution
for the spheres' mean mass (exact for equal spheres; a wall pair's effective mass is the
sphere's). A user's input file (``--dem liggghts:IN_FILE``) replaces it: it must set up the whole
system (atom_style granular, units si, particles, contacts, walls, gravity, an nve/sphere
integration and a timestep) and run nothing; its particles are the run's.

**The fluid forces.** Three per-particle properties (``fix property/atom``) hold the forcing of
the interval: the fluid force other than drag F (N), the drag coefficient beta (kg/s) and the
fluid velocity u (m/s); ``fix addforce`` applies F + beta (u - v) every DEM step with the
particle's velocity at that step, so the drag relaxes the slip within the interval as ours does,
with beta frozen at the interval's start. ``fix ave/atom`` averages v over the interval's steps,
and the drag impulse the fluid receives is dt beta (u - <v>).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import math
import os
import sys
import tempfile

import numpy as np

from .. import native
from ..simulation import initial_particles, neighbour_settings
from .dem_side import check_interval
from .messages import PartitionError

FIXES = ("cfd_force", "cfd_beta", "cfd_u")


def _library():
    name = ctypes.util.find_library("liggghts") or "libliggghts.so.3"
    try:
        lib = ctypes.CDLL(name)
    except OSError:
        raise PartitionError("LIGGGHTS is not installed (no libliggghts): apt-get install liggghts libliggghts3, "
                             "or use --dem own") from None
    vp, cp = ctypes.c_void_p, ctypes.c_char_p
    lib.lammps_open_no_mpi.argtypes = [ctypes.c_int, ctypes.POINTER(cp), ctypes.POINTER(vp)]
    lib.lammps_close.argtypes = [vp]
    lib.lammps_command.argtypes = [vp, cp]
    lib.lammps_command.restype = cp
    lib.lammps_file.argtypes = [vp, cp]
    lib.lammps_extract_atom.argtypes = [vp, cp]
    lib.lammps_extract_atom.restype = vp
    lib.lammps_extract_global.argtypes = [vp, cp]
    lib.lammps_extract_global.restype = vp
    lib.lammps_extract_fix.argtypes = [vp, cp, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int]
    lib.lammps_extract_fix.restype = vp
    lib.lammps_get_natoms.argtypes = [vp]
    lib.lammps_get_natoms.restype = ctypes.c_int
    return lib


@contextlib.contextmanager
def _stdout_to(path):
    """File descriptor 1 (which the C library writes to) redirected to ``path`` for a while."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(path, "w") as f:
        os.dup2(f.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def _materials(cfg, masses):
    """The contact law's ``fix property/global`` and ``pair_style`` / wall model lines."""
    c = cfg.contact
    fr, wf = c.friction, c.wall_friction
    lines = [f"fix m_friction all property/global coefficientFriction peratomtypepair 2 {fr!r} {wf!r} {wf!r} {wf!r}"]
    if c.model == "hertz":
        e = c.restitution
        lines += [f"fix m_E all property/global youngsModulus peratomtype {c.youngs_modulus!r} {c.youngs_modulus!r}",
                  f"fix m_nu all property/global poissonsRatio peratomtype {c.poisson!r} {c.poisson!r}",
                  f"fix m_e all property/global coefficientRestitution peratomtypepair 2 {e!r} {e!r} {e!r} {e!r}"]
        return lines, "hertz"
    ln_e = math.log(c.restitution)
    zeta = -ln_e / math.sqrt(math.pi**2 + ln_e**2)  # our linear law's damping ratio (dem.damping_ratio)
    k_n, k_t = c.stiffness, c.stiffness * c.tangential_ratio
    m = float(np.mean(masses))
    k_n, k_t = float(k_n), float(k_t)
    # LIGGGHTS' hooke/stiffness damps with gamma m_eff v_n: gamma = 2 zeta sqrt(k / m_eff).
    pair_n, wall_n = 2 * zeta * math.sqrt(k_n / (0.5 * m)), 2 * zeta * math.sqrt(k_n / m)
    pair_t, wall_t = 2 * zeta * math.sqrt(k_t / (0.5 * m)), 2 * zeta * math.sqrt(k_t / m)
    lines += [f"fix m_kn all property/global kn peratomtypepair 2 {k_n!r} {k_n!r} {k_n!r} {k_n!r}",
              f"fix m_kt all property/global kt peratomtypepair 2 {k_t!r} {k_t!r} {k_t!r} {k_t!r}",
              f"fix m_gn all property/global gamman peratomtypepair 2 {pair_n!r} {wall_n!r} {wall_n!r} {wall_n!r}",
              f"fix m_gt all property/global gammat peratomtypepair 2 {pair_t!r} {wall_t!r} {wall_t!r} {wall_t!r}"]
    return lines, "hooke/stiffness"


def write_data(path, cfg, position, velocity, radius):
    """A LIGGGHTS data file (atom_style granular) of the particles, ids 1..N in the given order."""
    lx, ly, lz = cfg.domain.size
    rho = float(cfg.particles.rho)
    with open(path, "w") as f:
        f.write(f"cfddem-jax particles\n\n{len(position)} atoms\n2 atom types\n\n0 {lx!r} xlo xhi\n0 {ly!r} ylo yhi\n"
                f"0 {lz!r} zlo zhi\n\nAtoms\n\n")
        for i, (x, r) in enumerate(zip(np.asarray(position, float).tolist(), np.asarray(radius, float).tolist()), 1):
            f.write(f"{i} 1 {2 * r!r} {rho!r} {x[0]!r} {x[1]!r} {x[2]!r}\n")
        f.write("\nVelocities\n\n")
        for i, v in enumerate(np.asarray(velocity, float).tolist(), 1):
            f.write(f"{i} {v[0]!r} {v[1]!r} {v[2]!r} 0 0 0\n")


def input_commands(cfg, data_path):
    """The LIGGGHTS input for ``cfg`` whose particles are in ``data_path`` (:func:`write_data`): the
    plane walls of the bounded faces, or around a cylindrical column its wall (a ``zcylinder``
    primitive) and the z faces' planes, as our DEM has them (``dem.Box.plane_axes``)."""
    _, _, radius = initial_particles(cfg)
    masses = cfg.particles.rho * 4.0 / 3.0 * math.pi * np.asarray(radius) ** 3
    _, skin = neighbour_settings(cfg)
    periodic = cfg.domain.periodic
    lines = ["atom_style granular", "atom_modify map array sort 0 0",
             "boundary " + " ".join("p" if p else "f" for p in periodic), "newton off",
             "communicate single vel yes", "units si", f"read_data {data_path}",
             f"neighbor {skin!r} bin", "neigh_modify delay 0"]
    materials, model = _materials(cfg, masses)
    lines += materials + [f"pair_style gran model {model} tangential history", "pair_coeff * *",
                          f"timestep {cfg.time.dt / cfg.coupling.substeps!r}"]
    cylinder = cfg.domain.shape == "cylinder"
    for axis, name in enumerate("xyz"):
        if not periodic[axis] and not (cylinder and axis < 2):
            for side, at in (("lo", 0.0), ("hi", cfg.domain.size[axis])):
                lines.append(f"fix wall_{name}{side} all wall/gran model {model} tangential history primitive "
                             f"type 2 {name}plane {at!r}")
    if cylinder:
        size = cfg.domain.size
        lines.append(f"fix wall_cylinder all wall/gran model {model} tangential history primitive type 2 zcylinder "
                     f"{0.5 * cfg.domain.diameter!r} {0.5 * size[0]!r} {0.5 * size[1]!r}")
    g = [float(x) for x in cfg.gravity]
    size = math.sqrt(sum(x * x for x in g))
    if size > 0:
        lines.append(f"fix gravity all gravity {size!r} vector {g[0] / size!r} {g[1] / size!r} {g[2] / size!r}")
    return lines + ["fix integrate all nve/sphere"]


def _units_of(path) -> str:
    """``"SI"`` for an input whose ``units`` command is ``si``; otherwise the style it names (or
    "none given"), which the fluid side refuses."""
    style = None
    with open(path) as f:
        for line in f:
            words = line.split("#", 1)[0].split()
            if len(words) >= 2 and words[0] == "units":
                style = words[1]
    return "SI" if style == "si" else f"LIGGGHTS units {style or 'none given'}"


def last_error(log) -> str:
    """``": ERROR ..."``, the last error line of the DEM's log file (LIGGGHTS writes one before it
    exits), or ``""``."""
    try:
        with open(log, errors="replace") as f:  # LIGGGHTS' log may hold bytes of no encoding
            lines = [line.strip() for line in f if line.startswith("ERROR")]
    except (OSError, TypeError):
        return ""
    return f": {lines[-1]}" if lines else ""


class LiggghtsDem:
    """LIGGGHTS driven through ``libliggghts`` for the validated configuration ``cfg``, from the
    input :func:`input_commands` writes for it or from ``input_file``."""

    def __init__(self, cfg, input_file=None, log=None):
        self.lib = lib = _library()
        self.cfg = cfg
        self._tmp = tempfile.TemporaryDirectory(prefix="cfddem-liggghts-")
        # The log outlives the run only where LIGGGHTS ends the process on an error (then it holds why).
        log = log or os.path.join(self._tmp.name, "log.liggghts")
        args = [b"liggghts", b"-log", log.encode(), b"-screen", b"none"]
        argv = (ctypes.c_char_p * len(args))(*args)
        self.handle = ctypes.c_void_p()
        # The library prints warnings of its own (its style table) past -screen none: to a file.
        with _stdout_to(log + ".stdout"):
            lib.lammps_open_no_mpi(len(args), argv, ctypes.byref(self.handle))
            self._setup(cfg, input_file, log)

    def _setup(self, cfg, input_file, log):
        self.log = log
        self.units = "SI"
        if input_file is not None:
            if not os.path.isfile(input_file):
                raise PartitionError(f"--dem liggghts:{input_file}: no such input file")
            self.name = f"LIGGGHTS 3.8 ({os.path.basename(input_file)})"
            self.units = _units_of(input_file)
            self._file(input_file)
        else:
            self.name = "LIGGGHTS 3.8"
            data = os.path.join(self._tmp.name, "particles.data")
            write_data(data, cfg, *initial_particles(cfg))
            for line in input_commands(cfg, data):
                self._command(line)
        self.substeps = int(cfg.coupling.substeps)
        self.dt_dem = self._global("dt", ctypes.c_double)
        for line in ("fix cfd_force all property/atom cfd_force vector yes no no 0 0 0",
                     "fix cfd_beta all property/atom cfd_beta scalar yes no no 0",
                     "fix cfd_u all property/atom cfd_u vector yes no no 0 0 0",
                     *(f"variable cfd_f{a} atom f_cfd_force[{k}]+f_cfd_beta*(f_cfd_u[{k}]-v{a})"
                       for k, a in enumerate("xyz", 1)),
                     "fix cfd_addforce all addforce v_cfd_fx v_cfd_fy v_cfd_fz",
                     f"fix cfd_vmean all ave/atom 1 {self.substeps} {self.substeps} vx vy vz",
                     "thermo_modify lost ignore norm no", "run 0"):
            self._command(line)
        self.count = self.lib.lammps_get_natoms(self.handle)
        self.start_step = self._global("ntimestep", ctypes.c_int64)
        if self.start_step % self.substeps:
            # fix ave/atom averages over the steps ending at multiples of the substep count.
            raise PartitionError(f"{self.name}: its step count starts at {self.start_step}, not a multiple of "
                                 f"coupling.substeps = {self.substeps} (reset_timestep 0 in the input)")
        self.impulse = np.zeros((self.count, 3))
        self._order()  # refuse ids that are not 1..N before anything runs

    # -- the library

    def _command(self, line):
        self._library_call(self.lib.lammps_command, line)

    def _file(self, path):
        self._library_call(self.lib.lammps_file, path)

    def _library_call(self, fn, text):
        # LIGGGHTS ends the whole process on an input error (exit(1) from C, past Python's handlers):
        # the armed exit note says so on stderr with its log's last ERROR line, even under --quiet.
        note = native.exit_note()
        if note is not None:
            note[0](self.log)
        try:
            fn(self.handle, text.encode())
        finally:
            if note is not None:
                note[1]()

    def _global(self, name, ctype):
        ptr = self.lib.lammps_extract_global(self.handle, name.encode())
        if not ptr:
            raise PartitionError(f"LIGGGHTS has no global {name!r}")
        return ctypes.cast(ptr, ctypes.POINTER(ctype))[0]

    def _nlocal(self):
        return self._global("nlocal", ctypes.c_int)

    def _per_atom(self, name, cols):
        """A view of the per-atom array ``name`` (N x cols doubles; cols = 0: a vector)."""
        ptr = self.lib.lammps_extract_atom(self.handle, name.encode())
        return self._view(ptr, cols, name)

    def _fix(self, fix_id, cols):
        ptr = self.lib.lammps_extract_fix(self.handle, fix_id.encode(), 1, 2 if cols else 1, 0, 0)
        return self._view(ptr, cols, fix_id)

    def _view(self, ptr, cols, what):
        if not ptr:
            raise PartitionError(f"LIGGGHTS gave no per-atom {what!r}")
        n = self._nlocal()
        if cols:  # double **, the rows one contiguous block
            first = ctypes.cast(ptr, ctypes.POINTER(ctypes.POINTER(ctypes.c_double)))[0]
            return np.ctypeslib.as_array(first, shape=(n, cols))
        return np.ctypeslib.as_array(ctypes.cast(ptr, ctypes.POINTER(ctypes.c_double)), shape=(n,))

    def _order(self):
        """Local index of each particle id 1..N."""
        ptr = self.lib.lammps_extract_atom(self.handle, b"id")
        ids = np.ctypeslib.as_array(ctypes.cast(ptr, ctypes.POINTER(ctypes.c_int)), shape=(self._nlocal(),)).copy()
        if len(ids) != self.count:
            raise PartitionError(f"LIGGGHTS holds {len(ids)} of the {self.count} particles: some left the box")
        if ids.min() != 1 or ids.max() != self.count or len(np.unique(ids)) != self.count:
            raise PartitionError(f"LIGGGHTS' atom ids are not 1..{self.count}: number the particles 1..N")
        order = np.empty(self.count, int)
        order[ids - 1] = np.arange(self.count)
        return order

    # -- the DEM side

    @property
    def time(self) -> float:
        return (self._global("ntimestep", ctypes.c_int64) - self.start_step) * self.dt_dem

    def hello(self) -> dict:
        return dict(name=self.name, count=int(self.count), dt_dem=float(self.dt_dem), time=self.time, units=self.units,
                    log=self.log)

    def particles(self):
        o = self._order()
        return self.time, dict(position=self._per_atom("x", 3)[o].copy(), velocity=self._per_atom("v", 3)[o].copy(),
                               radius=self._per_atom("radius", 0)[o].copy(), mass=self._per_atom("rmass", 0)[o].copy(),
                               impulse=self.impulse.copy())

    def advance(self, to_time: float, forcing: dict):
        dt = self.substeps * self.dt_dem
        check_interval(self.name, self.time, to_time, dt)
        o = self._order()
        v = self._per_atom("v", 3)
        v[o] += np.asarray(forcing["kick"]) / self._per_atom("rmass", 0)[o][:, None]
        f, b, u = self._fix("cfd_force", 3), self._fix("cfd_beta", 0), self._fix("cfd_u", 3)
        f[o], b[o], u[o] = forcing["force"], forcing["beta"], forcing["u"]
        self._command(f"run {self.substeps} pre no post no")
        o = self._order()
        v_mean = self._fix("cfd_vmean", 3)[o]
        beta, u = self._fix("cfd_beta", 0)[o], self._fix("cfd_u", 3)[o]
        self.impulse = dt * beta[:, None] * (u - v_mean)
        return self.particles()

    def close(self) -> None:
        if self.handle:
            self.lib.lammps_close(self.handle)
            self.handle = ctypes.c_void_p()
        self._tmp.cleanup()
