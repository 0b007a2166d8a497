"""HDF5 output (h5py).

Layout of a run's file::

    /time                 (frames,)            s
    /particles/position   (frames, N, 3)       m
    /particles/velocity   (frames, N, 3)       m/s
    /particles/radius     (N,)                 m
    /fluid/u_x, u_y, u_z  (frames, face shape) m/s   staggered, see cfddem_jax.fluid
    /fluid/p              (frames, nx, ny, nz) Pa
    /fluid/eps            (frames, nx, ny, nz) -
    attributes: case, config (JSON), cfddem_version, format_version, created

Frames are appended and flushed one by one, ``/time`` last, so the length
of ``/time`` is the number of complete frames even in a file whose run was
killed. A file that exists is never overwritten unless ``force`` is given;
then the new run writes beside it (``PATH.partial``) and replaces it only
when it closes, so a failed forced run leaves the old file intact.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os

import h5py
import numpy as np

FORMAT_VERSION = 1


class OutputError(RuntimeError):
    """An output path that cannot be used (exists without --force, not writable)."""


def config_json(cfg) -> str:
    return json.dumps(dataclasses.asdict(cfg), sort_keys=True)


class Writer:
    """Append frames of a run to an HDF5 file."""

    def __init__(self, path: str, cfg, state, force: bool = False):
        from . import __version__

        self.path = os.fspath(path)
        exists = os.path.exists(self.path)
        if exists and not force:
            raise OutputError(f"output file {self.path} already exists; pass --force to replace it "
                              f"or --out to write elsewhere")
        if exists and os.path.isdir(self.path):
            raise OutputError(f"output path {self.path} is a directory")
        self._write_path = self.path + ".partial" if exists else self.path
        parent = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(parent):
            raise OutputError(f"output directory {parent} does not exist")
        self.frames = 0
        # The default (earliest) file format: no "open for write" flag that would make a killed
        # run's file unreadable without h5clear.
        self._file = h5py.File(self._write_path, "w")
        f = self._file
        f.attrs["case"] = cfg.name
        f.attrs["config"] = config_json(cfg)
        f.attrs["cfddem_version"] = __version__
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        ps = state.particles
        n = int(ps.position.shape[0])
        dtype = np.asarray(state.fluid.p).dtype

        def series(name, shape):
            return f.create_dataset(name, shape=(0,) + tuple(shape), maxshape=(None,) + tuple(shape),
                                    dtype=dtype, chunks=(1,) + tuple(max(1, s) for s in shape))

        self._series = {
            "particles/position": series("particles/position", (n, 3)),
            "particles/velocity": series("particles/velocity", (n, 3)),
            "fluid/u_x": series("fluid/u_x", state.fluid.u[0].shape),
            "fluid/u_y": series("fluid/u_y", state.fluid.u[1].shape),
            "fluid/u_z": series("fluid/u_z", state.fluid.u[2].shape),
            "fluid/p": series("fluid/p", state.fluid.p.shape),
            "fluid/eps": series("fluid/eps", state.fluid.eps.shape),
        }
        f.create_dataset("particles/radius", data=np.asarray(ps.radius))
        self._time = f.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(256,))
        f.flush()

    def append(self, state) -> None:
        values = {
            "particles/position": state.particles.position,
            "particles/velocity": state.particles.velocity,
            "fluid/u_x": state.fluid.u[0],
            "fluid/u_y": state.fluid.u[1],
            "fluid/u_z": state.fluid.u[2],
            "fluid/p": state.fluid.p,
            "fluid/eps": state.fluid.eps,
        }
        k = self.frames
        for name, ds in self._series.items():
            ds.resize(k + 1, axis=0)
            ds[k] = np.asarray(values[name])
        self._file.flush()
        self._time.resize(k + 1, axis=0)
        self._time[k] = float(state.time)
        self._file.flush()
        self.frames = k + 1

    def close(self, complete: bool = True) -> None:
        if self._file is None:
            return
        self._file.close()
        self._file = None
        if complete and self._write_path != self.path:
            os.replace(self._write_path, self.path)  # an incomplete forced run leaves the old file alone
            self._write_path = self.path

    @property
    def written_path(self) -> str:
        """Where the frames are: PATH, or PATH.partial for a forced run that did not complete."""
        return self._write_path

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(complete=exc_type is None)


def read(path: str) -> dict:
    """The complete frames of a file as numpy arrays, plus its attributes."""
    if not os.path.exists(path):
        raise OutputError(f"no such file: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise OutputError(f"{path} is not a readable HDF5 file ({err})") from None
    with f:
        if "time" not in f or "format_version" not in f.attrs:
            raise OutputError(f"{path} is not a cfddem output file")
        n = f["time"].shape[0]
        out = {"time": f["time"][:n], "attrs": dict(f.attrs), "radius": f["particles/radius"][:]}
        for group in ("particles", "fluid"):
            for name, ds in f[group].items():
                if name != "radius":
                    out[f"{group}/{name}"] = ds[:n]
    return out
