"""Side-view figures and movies of a run's HDF5 output.

The figure is the particle distribution in a side view, in the style of the
reference paper's Fig. 10: the box seen along +y (x horizontal, z vertical,
y projected away), every particle drawn as a circle of its true radius in
data units (nearer particles, smaller y, drawn on top), coloured by radius
(mm) or speed |v| (m/s), over a fluid field averaged over y: the voidage
eps (-) or the fluid speed |u| (m/s, face velocities averaged to cell
centres, then the magnitude averaged over y).

matplotlib is imported inside the functions, so ``import cfddem_jax`` stays
fast; figures are built with ``matplotlib.figure.Figure`` (Agg rendering),
so no display is needed and pyplot's state is left alone.
"""

from __future__ import annotations

import json
import os

import numpy as np

from .output import OutputError, read, read_frame, read_times
from .paths import ANY, write_file

COLORS = ("radius", "speed")
BACKGROUNDS = ("eps", "speed")
DPI = 120

_COLOR_LABEL = {"radius": "particle radius (mm)", "speed": "particle speed |v| (m/s)"}
_BACKGROUND_LABEL = {"eps": "voidage eps (-), mean over y", "speed": "fluid speed |u| (m/s), mean over y"}
_BACKGROUND_CMAP = {"eps": "Greys_r", "speed": "Blues"}


def _check(name, value, allowed):
    if value not in allowed:
        raise ValueError(f"{name} = {value!r}: allowed values are " + ", ".join(repr(a) for a in allowed))


def _load(path):
    data = read(os.fspath(path))
    if len(data["time"]) == 0:
        raise OutputError(f"{path} has no complete frames to plot")
    _check_radii(path, data["radius"])
    cfg = json.loads(data["attrs"]["config"])
    data["size"] = tuple(float(s) for s in cfg["domain"]["size"])
    data["cells"] = tuple(int(n) for n in cfg["domain"]["cells"])
    data["name"] = cfg.get("name", data["attrs"].get("case", "?"))
    return data


def _frame_index(times, time):
    """The frame nearest ``time`` (s; None: the last). A time more than half a frame interval
    outside the frames is an error naming their range, not silently the first or last frame."""
    times = np.asarray(times, np.float64)
    if time is None:
        return len(times) - 1
    time = float(time)
    if not np.isfinite(time):
        raise ValueError(f"--time {time!r}: expected a finite time in s")
    half = 0.5 * (float(np.min(np.diff(times))) if len(times) > 1 else 0.0)
    if not times[0] - half <= time <= times[-1] + half:
        raise ValueError(f"--time {time:g}: outside the file's frames, t = {times[0]:.6g} to {times[-1]:.6g} s")
    return int(np.argmin(np.abs(times - time)))


def check_time(path, time) -> None:
    """Raise ValueError if ``time`` (s) is outside the frames of the result file ``path`` or its frame
    holds NaN (what ``side_view`` would refuse), without drawing: it reads the times and that frame."""
    path = os.fspath(path)
    times = read_times(path)
    if len(times) == 0:
        raise OutputError(f"{path} has no complete frames to plot")
    import h5py

    with h5py.File(path, "r") as f:  # read_times has checked that it is a result file
        if "particles/radius" not in f:
            raise OutputError(f"{path} lacks the dataset /particles/radius; it is not a complete cfddem output file")
        radius = f["particles/radius"][:]
    _check_radii(path, radius)
    _finite_frame(path, read_frame(path, _frame_index(times, time)))


def _check_radii(path, radius) -> None:
    """Refuse particle radii that are not finite numbers > 0 (a damaged or hand-edited file):
    the circles could not be drawn."""
    radius = np.asarray(radius, np.float64)
    bad = np.flatnonzero(~(np.isfinite(radius) & (radius > 0)))
    if bad.size:
        raise OutputError(f"{path}: /particles/radius holds {bad.size} of {radius.size} radii that are not a "
                          f"finite number > 0 (particle {bad[0]}: {float(radius[bad[0]]):g} m); the file cannot be "
                          f"drawn")


def _finite_frame(path, frame):
    """Refuse a frame (its ``time`` and ``particles/...`` arrays) holding NaN/Inf, as a run stopped by
    NaN leaves: drawing it would show an empty box."""
    for name in ("position", "velocity"):
        if not np.all(np.isfinite(np.asarray(frame[f"particles/{name}"]))):
            raise ValueError(f"{path}: the frame at t = {float(frame['time']):.6g} s holds non-finite particle "
                             f"{name}s (the run stopped with a NaN); draw an earlier frame with --time")


def _background(data, k, background):
    """The background field of frame k averaged over y, shape (nx, nz)."""
    if background == "eps":
        return np.asarray(data["fluid/eps"][k], np.float64).mean(axis=1)
    # The file's cell-centred copy of u, stored z, y, x for viewers.
    speed = np.linalg.norm(np.asarray(data["display/u"][k], np.float64), axis=-1).T
    return speed.mean(axis=1)


def _particle_values(data, k, color):
    if color == "radius":
        return np.asarray(data["radius"], np.float64) * 1e3
    return np.linalg.norm(np.asarray(data["particles/velocity"][k], np.float64), axis=-1)


def _limits(values, min_span=0.0):
    """(vmin, vmax) of the finite values, at least min_span wide (10 % of the value if constant)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    scale = max(abs(lo), abs(hi))
    want = min_span
    if want <= 0 and hi - lo <= 1e-9 * scale:
        want = 0.1 * scale if scale > 0 else 1.0
    if hi - lo < want:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.5 * want, mid + 0.5 * want
    return lo, hi


def _shift(lo, hi, floor, ceil):
    """Move [lo, hi] inside [floor, ceil] where the data allow it (speeds >= 0, eps <= 1)."""
    if lo < floor:
        lo, hi = floor, hi + (floor - lo)
    if hi > ceil:
        lo, hi = lo - (hi - ceil), ceil
    return lo, hi


def _background_limits(fields, background):
    fields = np.asarray(fields, np.float64)
    if background == "eps":  # at least 0.01 wide, topped at 1 (or the largest value, if above)
        finite = fields[np.isfinite(fields)]
        top = max(1.0, float(finite.max())) if finite.size else 1.0
        return _shift(*_limits(fields, min_span=0.01), -np.inf, top)
    return _shift(*_limits(fields), 0.0, np.inf)


def _particle_limits(values):
    return _shift(*_limits(values), 0.0, np.inf)


def _colorbar(fig, mappable, ax, label):
    from matplotlib.ticker import ScalarFormatter

    bar = fig.colorbar(mappable, ax=ax, label=label, shrink=0.85, pad=0.03, aspect=30)
    bar.formatter = ScalarFormatter(useOffset=False)
    bar.update_ticks()
    return bar


def _title(data, k):
    """Case name and time, with enough decimals (at least 3) to tell the frames apart."""
    t = np.asarray(data["time"], np.float64)
    steps = np.diff(t)
    steps = steps[steps > 0]
    decimals = 3 if steps.size == 0 else int(np.clip(np.ceil(-np.log10(steps.min())), 3, 9))
    return f"{data['name']}: t = {t[k]:.{decimals}f} s"


def _draw(ax, data, k, color, background, limits=None):
    """Draw frame k into ax; returns (image, particle collection) for later updates."""
    from matplotlib.collections import EllipseCollection

    lx, _, lz = data["size"]
    field = _background(data, k, background)
    blo, bhi = limits["background"] if limits else _background_limits(field, background)
    image = ax.imshow(field.T, origin="lower", extent=(0.0, lx, 0.0, lz), cmap=_BACKGROUND_CMAP[background],
                      vmin=blo, vmax=bhi, interpolation="nearest", aspect="equal")
    _colorbar(ax.figure, image, ax, _BACKGROUND_LABEL[background])

    pos = np.asarray(data["particles/position"][k], np.float64)
    order = np.argsort(-pos[:, 1], kind="stable")
    values = _particle_values(data, k, color)
    plo, phi = limits["particles"] if limits else _particle_limits(values)
    diam = 2.0 * np.asarray(data["radius"], np.float64)[order]
    particles = EllipseCollection(diam, diam, np.zeros_like(diam), units="xy", offsets=pos[order][:, [0, 2]],
                                  offset_transform=ax.transData, cmap="viridis", edgecolors="black",
                                  linewidths=0.3)
    ax.add_collection(particles)
    radii = np.asarray(data["radius"], np.float64)
    if color == "radius" and radii.size and np.ptp(radii) == 0.0:
        # Equal spheres: a colour bar would span a made-up range around the one radius.
        particles.set_facecolor("tab:orange")
        what = "one sphere" if radii.size == 1 else f"{radii.size} equal spheres"
        ax.set_title(f"{what}, r = {1e3 * radii[0]:.4g} mm", fontsize="small", loc="right")
    else:
        particles.set_array(values[order])
        particles.set_clim(plo, phi)
        _colorbar(ax.figure, particles, ax, _COLOR_LABEL[color])

    ax.set_xlim(0.0, lx)
    ax.set_ylim(0.0, lz)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(_title(data, k))
    return image, particles


def _figure(data):
    from matplotlib.figure import Figure

    lx, _, lz = data["size"]
    if lz >= lx:  # size of the box in inches, plus room for the title, labels and two colorbars
        h = 5.5
        w = max(1.5, h * lx / lz)
    else:
        w = 8.0
        h = max(1.5, w * lz / lx)
    return Figure(figsize=(w + 3.0, h + 1.2), dpi=DPI, layout="constrained")


def side_view(path, time=None, color="radius", background="eps", out=None, ax=None, found=ANY):
    """Side view (x right, z up, seen along +y) of one frame of an output file.

    path: the HDF5 file written by ``cfddem run``.
    time: s; the frame whose time is closest is drawn, so a time before the
        first frame gives the first frame and one after the last gives the
        last; None (default) gives the last frame.
    color: ``"radius"`` (particle radius, mm) or ``"speed"`` (|v|, m/s).
    background: ``"eps"`` (voidage, -) or ``"speed"`` (fluid |u|, m/s),
        averaged over y.
    out: if given, the figure is saved there as a PNG (120 dpi) and the path
        is returned; otherwise the matplotlib Figure is returned. It is
        written whole (see save_png): a failed write leaves no file.
    ax: an existing matplotlib Axes to draw into (its figure is returned or
        saved); by default a new Figure is made.
    found: out's cfddem_jax.paths.identity when the job began: a picture
        written at out since is kept, this one goes beside it and that path
        is returned (default: whatever is at out is replaced).

    Axes are in m with equal aspect. Raises ValueError for an unknown color
    or background, cfddem_jax.output.OutputError for an unusable file.
    """
    _check("color", color, COLORS)
    _check("background", background, BACKGROUNDS)
    data = _load(path)
    k = _frame_index(data["time"], time)
    _finite_frame(path, {name: data[name][k] for name in ("time", "particles/position", "particles/velocity")})
    if ax is None:
        fig = _figure(data)
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    _draw(ax, data, k, color, background)
    if out is None:
        return fig
    return save_png(fig, out, dpi=DPI, found=found)


def movie(path, out, color="radius", background="eps", fps=10, found=ANY):
    """Every frame of an output file as a side-view movie (see side_view).

    out: ``.gif`` (written with pillow) or ``.mp4`` (needs ffmpeg on the PATH);
        another suffix, or .mp4 without ffmpeg, raises ValueError. The movie is
        written under a temporary name beside out and renamed when complete: a
        failed write or an interruption (KeyboardInterrupt) leaves no file.
    fps: frames per second of the movie (one file frame per movie frame).
    found: as for side_view (default: whatever is at out is replaced).
    Colour scales are fixed over the whole movie (min..max over all frames).
    Returns out (or, with found, the free name beside it the movie went to).
    """
    from matplotlib import animation

    _check("color", color, COLORS)
    _check("background", background, BACKGROUNDS)
    if not fps > 0:
        raise ValueError(f"fps = {fps!r}: expected a positive number of frames per second")
    out = os.fspath(out)
    suffix = os.path.splitext(out)[1].lower()
    if suffix == ".gif":
        writer = animation.PillowWriter(fps=fps)
    elif suffix == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise ValueError(f"out = {out!r}: writing '.mp4' needs ffmpeg, which was not found; use '.gif'")
        writer = animation.FFMpegWriter(fps=fps)
    else:
        raise ValueError(f"out = {out!r}: cannot write {suffix or 'files without a suffix'!r} movies; "
                         f"use '.gif' (or '.mp4' with ffmpeg)")

    data = _load(path)
    frames = range(len(data["time"]))
    limits = {"background": _background_limits(np.stack([_background(data, k, background) for k in frames]),
                                               background),
              "particles": _particle_limits(np.stack([_particle_values(data, k, color) for k in frames]))}
    fig = _figure(data)
    ax = fig.add_subplot()
    image, particles = _draw(ax, data, 0, color, background, limits)
    diam = 2.0 * np.asarray(data["radius"], np.float64)

    def write(tmp):
        from matplotlib import rc_context

        with rc_context({"savefig.bbox": None}):  # as writer.saving does: every frame one size
            writer.setup(fig, tmp, dpi=DPI)
            try:
                for k in frames:
                    if k:
                        pos = np.asarray(data["particles/position"][k], np.float64)
                        order = np.argsort(-pos[:, 1], kind="stable")
                        image.set_data(_background(data, k, background).T)
                        particles.set_widths(diam[order])
                        particles.set_heights(diam[order])
                        particles.set_offsets(pos[order][:, [0, 2]])
                        particles.set_array(_particle_values(data, k, color)[order])
                        ax.set_title(_title(data, k))
                    writer.grab_frame()
            except BaseException:
                # Not writer.saving: its finish would encode the frames so far (pillow) as if complete.
                # A pipe to ffmpeg is closed and waited for before its temporary file is removed.
                if isinstance(writer, animation.MovieWriter):
                    try:
                        writer.finish()
                    except Exception:
                        pass
                raise
            writer.finish()

    return write_file(out, write, found)


def save_png(fig, path, dpi=110, found=ANY) -> str:
    """Write ``fig`` to ``path`` as PNG atomically: through a temporary file beside it, renamed
    when complete, removed if writing fails (a full disk leaves no stub). ``found``: ``path``'s
    :func:`cfddem_jax.paths.identity` when the job began, so that a picture another job wrote there
    meanwhile is kept and this one goes beside it (:func:`cfddem_jax.paths.publish`); by default
    whatever is there is replaced. Returns where the picture is."""
    return write_file(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"), found)


def _calibration_figure(result: dict, path, draw, xlabel: str, ylabel: str):
    """The loss per accepted step beside ``draw(ax)``'s data against the fit, titled with the
    fitted constants; returns the figure, or writes it to ``path`` (PNG)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4))
    ax1, ax2 = fig.subplots(1, 2)
    ax1.semilogy(np.arange(len(result["history"])), result["history"], "o-", ms=3)
    ax1.set(xlabel="accepted step", ylabel="loss (chi^2 / sum of weights)", title="Loss history")
    draw(ax2)
    fitted = ", ".join(f"{k} = {result['params'][k]:.4g}" for k in result.get("fitted", []))
    ax2.set(xlabel=xlabel, ylabel=ylabel, title=fitted)
    ax2.legend()
    fig.tight_layout()
    if path is None:
        return fig
    return save_png(fig, path)


def calibration_fit(result: dict, path=None):
    """A calibration's loss per iteration, and measured versus fitted settling velocity.

    ``result``: the JSON object ``cfddem-calibrate fit`` writes (or ``FitResult.to_json()`` plus
    ``voidage``, ``measured`` and ``fitted``). Returns the figure, or writes it to ``path`` (PNG).
    """
    eps = np.asarray(result["voidage"])
    order = np.argsort(eps)

    def draw(ax):
        ax.plot(eps[order], np.asarray(result["measured"])[order], "o", label="data")
        ax.plot(eps[order], np.asarray(result["speeds"])[order], "x-", label="simulated, fitted constants")

    return _calibration_figure(result, path, draw, "voidage", "settling velocity (m/s)")


def calibration_runs(result: dict, path=None):
    """A case fit's loss per accepted step, and every measured value against the fitted simulation's.

    ``result``: the JSON ``cfddem-calibrate fit --case`` writes (``history``, ``observations``,
    ``params``, ``fitted``). Returns the figure, or writes it to ``path`` (PNG).
    """
    def draw(ax):
        for key in dict.fromkeys(o["key"] for o in result["observations"]):
            rows = [o for o in result["observations"] if o["key"] == key]
            ax.errorbar([o["measured"] for o in rows], [o["simulated"] / o["measured"] - 1 for o in rows],
                        yerr=[o["uncertainty"] / abs(o["measured"]) for o in rows], fmt="o", label=key)
        ax.axhline(0.0, color="0.5", lw=0.8)

    return _calibration_figure(result, path, draw, "measured value", "simulated / measured - 1")
