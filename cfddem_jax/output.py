"""HDF5 output (h5py), its XDMF sidecar for ParaView, checkpoint and restart.

Layout of a run's file ``RUN.h5``::

    /time                   (frames,)                s
    /particles/position     (frames, N, 3)           m
    /particles/velocity     (frames, N, 3)           m/s
    /particles/radius       (N,)                     m
    /particles/size_class   (N,)                     0..3: four equal-width radius bins
    /fluid/u_x, u_y, u_z    (frames, face shape)     m/s, staggered (see cfddem_jax.fluid)
    /fluid/p, /fluid/eps    (frames, nx, ny, nz)     Pa, -
    /display/u              (frames, nz, ny, nx, 3)  m/s, cell-centred, z-y-x order for XDMF
    /display/p, /display/eps (frames, nz, ny, nx)
    /checkpoint/...         the full state after the last frame (for --restart)
    attributes: case, config (JSON), cfddem_version, format_version, created

``RUN.xdmf`` beside it describes every frame as a spatial collection of two
grids, ``particles`` (poly-vertices with radius, velocity and size_class) and
``fluid`` (a 3DCoRectMesh with cell data u, p, eps), in one temporal
collection: ParaView opens it as one time series. It is rewritten after each
frame, so it only ever names complete frames.

Frames are appended and flushed one by one, ``/time`` last, so the length of
``/time`` is the number of complete frames even in a file whose run was
killed. A file that exists is never overwritten unless ``force`` is given;
then the new run writes beside it (``PATH.PID-N.partial``, its own name, so two
runs on one output never write one file) and replaces it only when it closes
complete, so a failed forced run leaves the old file intact. It replaces only
the file it found: when another run has written ``PATH`` meanwhile, both results
are kept and ``displaced`` says so. A new file is created exclusively, so of two
runs that start on one free name the second writes beside it. A restart
(``append=True``) grows a copy of the file it continues and puts it in place
when it closes, complete or interrupted; a write that fails (a full disk) leaves
the file as it was.

The sidecar is part of the output: an existing ``RUN.xdmf`` needs ``force`` like
``RUN.h5``, and an output named ``*.xdmf`` (its own sidecar) is refused. ``force``
replaces regular files and symbolic links (the link, not the file it names);
a folder, device, pipe or socket (``/dev/null``) is never replaced. A writer
that fails while creating its file (a full disk) removes what it created, and
only that (:meth:`Writer.discard` too, for a run that stops before its first
frame). When the file a forced run or a restart found cannot be replaced at the
end (``chattr +i``), it is left as it was and ``close`` raises
:class:`OutputError` naming the partial file that keeps the frames (a restart
that added none leaves nothing beside it).
"""

from __future__ import annotations

import dataclasses
import datetime
import errno
import itertools
import json
import os
import shutil
import xml.etree.ElementTree as ET

import h5py
import jax
import numpy as np

from . import __version__
from .config import from_dict
from .fluid import face_to_cell
from .paths import OutputError  # noqa: F401  (part of this module's interface)
from .paths import check_result, check_sidecar, identity, sidecar_path, write_text
from .simulation import init

FORMAT_VERSION = 1
_WRITERS = itertools.count(1)  # with the process id, a partial file's name no other writer uses
SERIES = ("particles/position", "particles/velocity", "fluid/u_x", "fluid/u_y", "fluid/u_z", "fluid/p",
          "fluid/eps", "display/u", "display/p", "display/eps")


def config_json(cfg) -> str:
    return json.dumps(dataclasses.asdict(cfg), sort_keys=True)


def size_classes(radius) -> np.ndarray:
    """Four equal-width radius bins between the smallest and largest radius (all 0 if equal)."""
    r = np.asarray(radius, float)
    if r.size == 0 or np.ptp(r) == 0:
        return np.zeros(r.shape, np.int32)
    edges = np.linspace(r.min(), r.max(), 5)[1:-1]
    return np.digitize(r, edges).astype(np.int32)


def _display_fields(state, periodic):
    """Cell-centred u (z, y, x, 3), p and eps (z, y, x) of a state, for viewers."""
    u = np.stack([np.asarray(face_to_cell(state.fluid.u[d], d, periodic[d])) for d in range(3)], axis=-1)
    return {"display/u": u.transpose(2, 1, 0, 3), "display/p": np.asarray(state.fluid.p).T,
            "display/eps": np.asarray(state.fluid.eps).T}


def _frame_values(state, periodic):
    values = {
        "particles/position": np.asarray(state.particles.position),
        "particles/velocity": np.asarray(state.particles.velocity),
        "fluid/u_x": np.asarray(state.fluid.u[0]),
        "fluid/u_y": np.asarray(state.fluid.u[1]),
        "fluid/u_z": np.asarray(state.fluid.u[2]),
        "fluid/p": np.asarray(state.fluid.p),
        "fluid/eps": np.asarray(state.fluid.eps),
    }
    values.update(_display_fields(state, periodic))
    return values


class Writer:
    """Append frames of a run to an HDF5 file (and keep its XDMF sidecar current)."""

    def __init__(self, path: str, cfg, state, force: bool = False, append: bool = False):
        self.path = os.fspath(path)
        self.cfg = cfg
        self._periodic = cfg.domain.periodic
        exists = os.path.lexists(self.path)  # a link to nothing too: it is not replaced without force
        self.displaced = False  # another run wrote PATH while this one ran: this one's frames stay beside it
        self._failed = False  # a write failed: what this writer wrote may be incomplete
        self._appending = append
        self._file = None
        self._made = None  # (path, device, inode) of the file this writer created
        self._wrote_sidecar = False  # whether this writer has written the sidecar of _write_path
        if append:
            # A restart grows a copy and puts it in place when it closes: a write that fails (a full
            # disk) then leaves the frames the file had, not a file HDF5 cannot read.
            _open(self.path, "r").close()  # the file's own errors first (version, not HDF5)
            check_sidecar(self.path, force=True, option="--restart")  # a folder there: before computing
            self._found = identity(self.path)
            self._write_path = self._partial_path()
            try:
                shutil.copyfile(self.path, self._write_path)
                self._file = _open(self._write_path, "a")
            except (OSError, OutputError) as err:
                if os.path.exists(self._write_path):
                    os.remove(self._write_path)
                why = err.strerror or err if isinstance(err, OSError) else err
                raise OutputError(f"cannot continue {self.path}: copying it to grow the copy failed "
                                  f"({why}); the file is as it was") from None
            self._series = {name: self._file[name] for name in SERIES}
            self._time = self._file["time"]
            self.frames = self._found_frames = int(self._time.shape[0])
            return
        if exists and not force:
            raise OutputError(f"output file {self.path} already exists; pass --force to replace it "
                              f"or --out to write elsewhere")
        # The sidecar too (it is part of the output), and never a device, pipe or socket.
        check_result(self.path, force=force, option="output.path")
        self.frames = 0
        self._found = identity(self.path)
        self._write_path = self.path
        try:
            if self._found is None:
                try:
                    self._file = self._new_file(self.path)
                except FileExistsError:  # another run created it since the check above
                    if not force:
                        raise OutputError(f"output file {self.path} was just created by another run; pass "
                                          f"--force to replace it or --out to write elsewhere") from None
            if self._file is None:
                self._write_path = self._partial_path()
                self._file = self._new_file(self._write_path)
            self._create(cfg, state)
        except BaseException as err:
            self._discard_files()  # no stub file that would block the next run
            if isinstance(err, (OSError, RuntimeError)) and not isinstance(err, OutputError):
                raise _write_error(err, self.path) from None  # one line (h5py's text spans lines)
            raise

    def _partial_path(self) -> str:
        """``PATH.PID-N.partial``: where this writer grows its frames when PATH is not its own yet."""
        return f"{self.path}.{os.getpid()}-{next(_WRITERS)}.partial"

    def _new_file(self, path: str) -> h5py.File:
        """Create ``path`` exclusively (FileExistsError if it is there) and open it for HDF5, noting
        it as this writer's own, which is all that :meth:`discard` removes."""
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        try:
            st = os.fstat(fd)
        finally:
            os.close(fd)
        self._made = (path, st.st_dev, st.st_ino)
        # The default (earliest) file format: no "open for write" flag that would make a killed
        # run's file unreadable without h5clear.
        return h5py.File(path, "w")

    def _discard_files(self) -> None:
        """Close the file and remove what this writer created: its file (while it is the one it
        created) and the sidecar it wrote; nothing else."""
        if self._file is not None:
            try:
                self._file.close()
            except (OSError, RuntimeError):
                pass
            self._file = None
        if self._made is not None:
            path, dev, ino = self._made
            try:
                st = os.lstat(path)
                if (st.st_dev, st.st_ino) == (dev, ino):
                    os.remove(path)
            except OSError:
                pass
            self._made = None
        if self._wrote_sidecar:
            try:
                os.remove(self._sidecar(self._write_path))
            except OSError:
                pass
            self._wrote_sidecar = False

    def discard(self) -> None:
        """Close and remove what this writer created, for a run that stops before its first frame
        is written (a full disk): no file without a frame is left to block the next run. A
        restart's file is left as it was."""
        if self._appending:
            self._failed = True
            self.close(complete=False)
            return
        self._discard_files()
        self.frames = 0

    def _create(self, cfg, state) -> None:
        f = self._file
        f.attrs["case"] = cfg.name
        f.attrs["config"] = config_json(cfg)
        f.attrs["cfddem_version"] = __version__
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        dtype = np.asarray(state.fluid.p).dtype
        self._series = {}
        for name, value in _frame_values(state, self._periodic).items():
            shape = value.shape
            self._series[name] = f.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
                                                  chunks=(1,) + tuple(max(1, s) for s in shape))
        f.create_dataset("particles/radius", data=np.asarray(state.particles.radius))
        f.create_dataset("particles/size_class", data=size_classes(state.particles.radius))
        self._time = f.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(256,))
        f.flush()

    def append(self, state) -> None:
        try:
            self._append(state)
        except (OSError, RuntimeError) as err:  # h5py reports a failed write (a full disk) as RuntimeError
            self._failed = True
            raise _write_error(err, self.path) from None

    def _append(self, state) -> None:
        values = _frame_values(state, self._periodic)
        k = self.frames
        for name, ds in self._series.items():
            ds.resize(k + 1, axis=0)
            ds[k] = values[name]
        _write_checkpoint(self._file, state)
        self._file.flush()
        self._time.resize(k + 1, axis=0)
        self._time[k] = float(state.time)
        self._file.flush()
        self.frames = k + 1
        # The sidecar follows the file being written (PATH.partial.xdmf during a forced rerun).
        write_xdmf(self._file, self._sidecar(self._write_path), h5_name=os.path.basename(self._write_path))
        self._wrote_sidecar = True

    def _sidecar(self, h5_path):
        return sidecar_path(h5_path) if h5_path == self.path else h5_path + ".xdmf"

    def update_config(self, cfg) -> None:
        """Record the configuration a restart continues with (its t_end may differ)."""
        self.cfg = cfg
        self._file.attrs["config"] = config_json(cfg)

    def close(self, complete: bool = True) -> None:
        """Close the file; a forced run that is ``complete`` (and a restart, complete or not, whose
        writes did not fail) puts its file in place of the one it found. When that file cannot be
        replaced (``chattr +i``, a read-only folder) it is left as it was and :class:`OutputError`
        says so and where this run's frames are kept; a restart that added no frame leaves nothing
        beside it."""
        if self._file is None:
            return
        try:
            self._file.close()
        except (OSError, RuntimeError):
            self._failed = True
        self._file = None
        if self._appending and (self._failed or self.frames == self._found_frames):
            # the file it continues keeps the frames it had (all of them, when none was added)
            for leftover in (self._write_path, self._sidecar(self._write_path)):
                if os.path.exists(leftover):
                    os.remove(leftover)
            self._write_path, self.frames = self.path, self._found_frames
            return
        if not (complete or self._appending) or self._write_path == self.path:
            return  # an incomplete forced run leaves the old file alone
        if identity(self.path) != self._found:
            # Another run replaced or created PATH since this one began: replacing it now would
            # destroy that run's result, so this one's stays where it is.
            self.displaced = True
            return
        partial_sidecar = self._sidecar(self._write_path)
        try:
            os.replace(self._write_path, self.path)
        except OSError as err:
            frames = (f"{self.frames} frames, {self.frames - self._found_frames} of them this restart's,"
                      if self._appending else f"this run's {self.frames} frames")
            raise OutputError(f"cannot put {self._write_path} in place of {self.path} ({err.strerror or err}): "
                              f"{self.path} is as it was; {frames} are kept in {self._write_path} (ParaView: "
                              f"{partial_sidecar})") from None
        self._write_path = self.path
        side = self._sidecar(self.path)
        try:
            with h5py.File(self.path, "r") as f:
                write_xdmf(f, side, h5_name=os.path.basename(self.path))
        except (OSError, RuntimeError) as err:
            why = _write_error(err).strerror
            raise OutputError(f"{self.path} holds this run's {self.frames} frames, but its ParaView sidecar {side} "
                              f"could not be written ({why})") from None
        finally:
            if os.path.exists(partial_sidecar):
                os.remove(partial_sidecar)

    @property
    def written_path(self) -> str:
        """Where the frames are: PATH, or PATH.PID-N.partial for a forced run that did not complete or
        was ``displaced``."""
        return self._write_path

    @property
    def sidecar(self) -> str:
        """The XDMF file that describes :attr:`written_path`'s frames."""
        return self._sidecar(self._write_path)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(complete=exc_type is None)


def _write_error(err: BaseException, path=None) -> OSError:
    """An OSError for a failed write of ``path``, its text one line: h5py's text carries the
    system's errno (28: a full disk) and spans lines."""
    if isinstance(err, OSError) and err.errno:
        return OSError(err.errno, os.strerror(err.errno), err.filename or path)
    text = str(err)
    code = errno.ENOSPC if "errno = 28" in text else errno.EIO
    return OSError(code, os.strerror(code) if code == errno.ENOSPC else (text.splitlines() or ["write failed"])[0],
                   path)


def _open(path: str, mode: str = "r") -> h5py.File:
    if not os.path.exists(path):
        raise OutputError(f"no such file: {path}")
    try:
        f = h5py.File(path, mode)
    except OSError as err:
        if isinstance(err, BlockingIOError) or "unable to lock file" in str(err):
            # HDF5 locks a file while it is written: a run is writing it (or was killed mid-write).
            raise OutputError(f"{path} is being written by another process (HDF5 has it locked): wait until that "
                              f"run ends, or set HDF5_USE_FILE_LOCKING=FALSE to read it as it is now") from None
        raise OutputError(f"{path} is not a readable HDF5 file ({err})") from None
    if "time" not in f or "format_version" not in f.attrs:
        f.close()
        raise OutputError(f"{path} is not a cfddem output file")
    if int(f.attrs["format_version"]) != FORMAT_VERSION:
        version = int(f.attrs["format_version"])
        f.close()
        raise OutputError(f"{path} has output format {version}; this cfddem reads format {FORMAT_VERSION}")
    try:
        _config_of(f, path)
    except OutputError:
        f.close()
        raise
    return f


def _config_of(f: h5py.File, path: str) -> dict:
    """The file's ``config`` attribute as a dict; :class:`OutputError` naming the file if it is not one."""
    if "config" not in f.attrs:
        raise OutputError(f"{path}: has no config attribute; it is not a complete cfddem output file")
    try:
        cfg = json.loads(f.attrs["config"])
    except (ValueError, TypeError) as err:
        raise OutputError(f"{path}: its config attribute is not valid JSON ({err})") from None
    if not isinstance(cfg, dict):
        raise OutputError(f"{path}: its config attribute is JSON but not an object (the configuration's keys)")
    return cfg


def read(path: str) -> dict:
    """The complete frames of a file as numpy arrays, plus its attributes."""
    with _open(path) as f:
        missing = [name for name in SERIES + ("particles/radius", "particles/size_class") if name not in f]
        if missing:
            raise OutputError(f"{path} lacks the dataset /{missing[0]}; it is not a complete cfddem output file")
        n = f["time"].shape[0]
        out = {"time": f["time"][:n], "attrs": dict(f.attrs), "radius": f["particles/radius"][:],
               "size_class": f["particles/size_class"][:]}
        for name in SERIES:
            out[name] = f[name][:n]
    return out


def read_times(path: str) -> np.ndarray:
    """The times (s) of a file's complete frames."""
    with _open(path) as f:
        return f["time"][:]


def read_frame(path: str, k: int) -> dict:
    """Frame ``k`` of a file: its ``time`` and the arrays of ``SERIES`` at that frame."""
    with _open(path) as f:
        return {"time": f["time"][k], **{name: f[name][k] for name in SERIES}}


# ---------------------------------------------------------------------------
# XDMF


def _item(parent, text, dims, fmt="XML", number="Float", precision=None):
    el = ET.SubElement(parent, "DataItem", Dimensions=" ".join(map(str, dims)), Format=fmt, NumberType=number)
    if precision is not None:
        el.set("Precision", str(precision))
    el.text = text
    return el


def _slab(parent, h5_name, dataset, k, frames, shape, precision):
    """DataItem for frame k of a (frames,) + shape dataset."""
    rank = 1 + len(shape)
    slab = ET.SubElement(parent, "DataItem", ItemType="HyperSlab", Dimensions=" ".join(map(str, shape)),
                         Type="HyperSlab")
    start = [k] + [0] * len(shape)
    stride = [1] * rank
    count = [1] + list(shape)
    _item(slab, " ".join(map(str, start + stride + count)), (3, rank), number="Int")
    _item(slab, f"{h5_name}:/{dataset}", (frames,) + tuple(shape), fmt="HDF", precision=precision)


def write_xdmf(f: h5py.File, xdmf_path: str, h5_name: str) -> None:
    """Describe the complete frames of an open result file in an XDMF 2 file."""
    frames = int(f["time"].shape[0])
    cfg = json.loads(f.attrs["config"])
    nx, ny, nz = cfg["domain"]["cells"]
    dx, dy, dz = (s / n for s, n in zip(cfg["domain"]["size"], cfg["domain"]["cells"]))
    n = int(f["particles/radius"].shape[0])
    prec = f["fluid/p"].dtype.itemsize
    root = ET.Element("Xdmf", Version="2.0")
    domain = ET.SubElement(root, "Domain")
    series = ET.SubElement(domain, "Grid", Name="run", GridType="Collection", CollectionType="Temporal")
    for k, t in enumerate(f["time"][:frames]):
        frame = ET.SubElement(series, "Grid", Name=f"frame_{k}", GridType="Collection", CollectionType="Spatial")
        ET.SubElement(frame, "Time", Value=repr(float(t)))
        part = ET.SubElement(frame, "Grid", Name="particles", GridType="Uniform")
        ET.SubElement(part, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n), NodesPerElement="1")
        geo = ET.SubElement(part, "Geometry", GeometryType="XYZ")
        _slab(geo, h5_name, "particles/position", k, frames, (n, 3), prec)
        vel = ET.SubElement(part, "Attribute", Name="velocity", AttributeType="Vector", Center="Node")
        _slab(vel, h5_name, "particles/velocity", k, frames, (n, 3), prec)
        for name, number in (("radius", "Float"), ("size_class", "Int")):
            att = ET.SubElement(part, "Attribute", Name=name, AttributeType="Scalar", Center="Node")
            _item(att, f"{h5_name}:/particles/{name}", (n,), fmt="HDF", number=number,
                  precision=f[f"particles/{name}"].dtype.itemsize)
        grid = ET.SubElement(frame, "Grid", Name="fluid", GridType="Uniform")
        # 3DCoRectMesh lists dimensions, origin and spacing slowest axis first: z, y, x.
        ET.SubElement(grid, "Topology", TopologyType="3DCoRectMesh", Dimensions=f"{nz + 1} {ny + 1} {nx + 1}")
        geo = ET.SubElement(grid, "Geometry", GeometryType="ORIGIN_DXDYDZ")
        _item(geo, "0 0 0", (3,))
        _item(geo, f"{dz!r} {dy!r} {dx!r}", (3,))
        for name, kind, shape in (("u", "Vector", (nz, ny, nx, 3)), ("p", "Scalar", (nz, ny, nx)),
                                  ("eps", "Scalar", (nz, ny, nx))):
            att = ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind, Center="Cell")
            _slab(att, h5_name, f"display/{name}", k, frames, shape, prec)
    ET.indent(root)
    # Through a temporary file: never a half-written sidecar, and none left behind on a full disk.
    write_text(xdmf_path, '<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n'
               + ET.tostring(root, encoding="unicode") + "\n")


# ---------------------------------------------------------------------------
# checkpoint and restart


def _leaf_names(state):
    paths, _ = jax.tree_util.tree_flatten_with_path(state)
    return [jax.tree_util.keystr(p).replace("/", "_") or "root" for p, _ in paths]


def _write_checkpoint(f: h5py.File, state) -> None:
    # Overwritten in place: HDF5 does not reclaim the space of deleted datasets, so they are
    # only recreated when a shape changes (a regrown neighbour list).
    g = f.require_group("checkpoint")
    for name, leaf in zip(_leaf_names(state), jax.tree_util.tree_leaves(state)):
        value = np.asarray(leaf)
        if name in g and (g[name].shape != value.shape or g[name].dtype != value.dtype):
            del g[name]
        if name in g:
            g[name][...] = value
        else:
            g.create_dataset(name, data=value)
    nbrs = state.neighbors
    if nbrs is not None:
        g.attrs["max_occupancy"] = int(nbrs.max_occupancy)
        g.attrs["cell_list_capacity"] = -1 if nbrs.cell_list_capacity is None else int(nbrs.cell_list_capacity)


def read_config(path: str):
    """The configuration a result file was written with."""
    with _open(path) as f:
        return from_dict(_config_of(f, path))


def restore_state(path: str, cfg):
    """``(state, params)`` exactly as they were after the file's last frame."""
    import jax.numpy as jnp

    with _open(path) as f:
        if "checkpoint" not in f:
            raise OutputError(f"{path} holds no checkpoint to restart from")
        g = f["checkpoint"]
        template, params = init(cfg)
        names = _leaf_names(template)
        missing = [n for n in names if n not in g]
        if missing:
            raise OutputError(f"{path}: checkpoint lacks {missing[0]} (written by another version?)")
        leaves = [jnp.asarray(g[n][()]) for n in names]
        attrs = dict(g.attrs)
        t_last = float(f["time"][-1]) if f["time"].shape[0] else 0.0
    bad = [n for n, leaf in zip(names, leaves) if jnp.issubdtype(leaf.dtype, jnp.floating)
           and not bool(jnp.all(jnp.isfinite(leaf)))]
    if bad:
        raise OutputError(f"{path}: its last frame (t = {t_last:.6g} s) holds non-finite values ({bad[0]}): the run "
                          f"stopped with a NaN, so there is nothing to continue from")
    treedef = jax.tree_util.tree_structure(template)
    state = jax.tree_util.tree_unflatten(treedef, leaves)
    if state.neighbors is not None:
        cap = int(attrs["cell_list_capacity"])
        nbrs = dataclasses.replace(state.neighbors, max_occupancy=int(attrs["max_occupancy"]),
                                   cell_list_capacity=None if cap < 0 else cap)
        state = dataclasses.replace(state, neighbors=nbrs)
    return state, params
