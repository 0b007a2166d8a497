"""cfddem_jax.plot: side-view PNGs and movies of a real (short) result file."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from cfddem_jax import cli, output, plot

RADIUS = 0.008  # m: the single-sphere case with a sphere large enough to check in pixels


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    path = tmp_path_factory.mktemp("plot") / "sphere.h5"
    code = cli.main(["run", "single-sphere", "--out", str(path), "--quiet", "--t-end", "0.04",
                     "--set", f"particles.radius={RADIUS}"])
    assert code == 0
    data = output.read(str(path))
    assert len(data["time"]) == 3  # frames at 0, 0.02, 0.04 s
    return path, data


def _rgba(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba()).astype(float) / 255.0


def _pixel(rgba, ax, x, z):
    """The RGBA colour (0..1) of the rendered pixel at data point (x, z)."""
    px, py = ax.transData.transform((x, z))
    return rgba[int(np.rint(rgba.shape[0] - py)), int(np.rint(px))]


def _main_axes(fig):
    return next(a for a in fig.axes if a.get_xlabel() == "x (m)")


def test_png_is_a_real_image(result, tmp_path):
    from matplotlib.image import imread

    path, _ = result
    out = tmp_path / "side.png"
    assert plot.side_view(path, out=out) == str(out)
    with open(out, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    img = imread(out)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    assert img.shape[0] > 200 and img.shape[1] > 200


def test_title_labels_extent_and_colorbars(result):
    path, data = result
    fig = plot.side_view(path)
    ax = _main_axes(fig)
    assert ax.get_title() == "single-sphere: t = 0.040 s"  # last frame by default
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "z (m)")
    assert ax.get_aspect() == 1.0
    (image,) = ax.get_images()
    assert image.get_extent() == pytest.approx([0.0, 0.08, 0.0, 0.32])
    np.testing.assert_allclose(image.get_array(), data["fluid/eps"][-1].mean(axis=1).T)  # (nz, nx)
    labels = {a.get_ylabel() for a in fig.axes if a is not ax}
    # One radius: no colour bar spanning a made-up range around it, the radius said in words.
    assert labels == {"voidage eps (-), mean over y"}
    assert ax.get_title(loc="right") == f"one sphere, r = {1e3 * RADIUS:.4g} mm"


def test_particle_drawn_at_its_place_with_its_radius(result):
    path, data = result
    fig = plot.side_view(path)
    ax = _main_axes(fig)
    (particles,) = ax.collections
    x, _, z = data["particles/position"][-1, 0]
    np.testing.assert_allclose(particles.get_offsets(), [[x, z]])
    rgba = _rgba(fig)
    face = particles.get_facecolor()[0]
    for dx, dz in [(0, 0), (0.7, 0), (-0.7, 0), (0, 0.7), (0, -0.7)]:
        np.testing.assert_allclose(_pixel(rgba, ax, x + dx * RADIUS, z + dz * RADIUS), face, atol=0.02)
    for dx, dz in [(1.5, 0), (-1.5, 0), (0, -1.5)]:
        assert np.abs(_pixel(rgba, ax, x + dx * RADIUS, z + dz * RADIUS) - face).max() > 0.2


def test_color_and_background_speed(result, tmp_path):
    path, data = result
    fig = plot.side_view(path, color="speed", background="speed")
    ax = _main_axes(fig)
    (particles,) = ax.collections
    np.testing.assert_allclose(particles.get_array(), np.linalg.norm(data["particles/velocity"][-1], axis=-1))
    assert particles.get_array()[0] > 0.01  # the sphere is falling
    speed = ax.get_images()[0].get_array()
    assert speed.shape == (8, 2) and np.all(speed >= 0)
    labels = {a.get_ylabel() for a in fig.axes if a is not ax}
    assert labels == {"particle speed |v| (m/s)", "fluid speed |u| (m/s), mean over y"}
    assert plot.side_view(path, color="speed", out=tmp_path / "speed.png") == str(tmp_path / "speed.png")


@pytest.mark.parametrize("time,frame", [(None, 2), (0.0, 0), (0.021, 1)])
def test_nearest_frame(result, time, frame):
    path, data = result
    ax = _main_axes(plot.side_view(path, time=time))
    x, _, z = data["particles/position"][frame, 0]
    np.testing.assert_allclose(ax.collections[0].get_offsets(), [[x, z]])
    assert ax.get_title() == f"single-sphere: t = {data['time'][frame]:.3f} s"


@pytest.mark.parametrize("time", [1e3, -5.0])
def test_time_outside_the_frames_is_refused(result, time):
    path, data = result
    with pytest.raises(ValueError, match=rf"--time {time:g}: outside the file's frames, t = 0 to "):
        plot.side_view(path, time=time)


def test_draws_into_a_given_axes(result):
    from matplotlib.figure import Figure

    path, _ = result
    fig = Figure()
    ax = fig.add_subplot()
    assert plot.side_view(path, ax=ax) is fig
    assert ax.get_title().startswith("single-sphere")


@pytest.mark.parametrize("kwargs, name", [({"color": "mass"}, "color"), ({"background": "p"}, "background")])
def test_bad_choice_names_the_argument(result, kwargs, name):
    path, _ = result
    with pytest.raises(ValueError, match=name) as err:
        plot.side_view(path, **kwargs)
    for allowed in (plot.COLORS if name == "color" else plot.BACKGROUNDS):
        assert repr(allowed) in str(err.value)
    with pytest.raises(ValueError, match=name):
        plot.movie(path, "unused.gif", **kwargs)


def test_gif_has_every_frame(result, tmp_path):
    from PIL import Image

    path, data = result
    out = tmp_path / "movie.gif"
    assert plot.movie(path, out, color="speed", fps=5) == str(out)
    with Image.open(out) as gif:
        assert gif.format == "GIF"
        assert gif.n_frames == len(data["time"])


def test_movie_formats_it_cannot_write(result, tmp_path, monkeypatch):
    from matplotlib import animation

    path, _ = result
    with pytest.raises(ValueError, match=r"'\.avi'"):
        plot.movie(path, tmp_path / "movie.avi")
    monkeypatch.setattr(animation.writers, "is_available", lambda name: False)
    with pytest.raises(ValueError, match=r"'\.mp4'.*ffmpeg"):
        plot.movie(path, tmp_path / "movie.mp4")
    assert not (tmp_path / "movie.mp4").exists()


def test_not_a_result_file(tmp_path):
    with pytest.raises(output.OutputError):
        plot.side_view(tmp_path / "missing.h5")


def test_import_does_not_load_matplotlib():
    code = "import sys, cfddem_jax, cfddem_jax.plot; print(json.dumps('matplotlib' in sys.modules))"
    out = subprocess.run([sys.executable, "-c", "import json; " + code], capture_output=True, text=True,
                         check=True).stdout
    assert json.loads(out) is False


def test_spheres_of_several_radii_get_a_radius_colour_bar(tmp_path):
    path = tmp_path / "cloud.h5"
    assert cli.main(["run", "small-cloud", "--out", str(path), "--quiet", "--t-end", "0.02",
                     "--set", "particles.count=20"]) == 0
    fig = plot.side_view(path)
    ax = _main_axes(fig)
    (particles,) = ax.collections
    np.testing.assert_allclose(np.sort(particles.get_array()), np.sort(1e3 * output.read(str(path))["radius"]))
    assert {a.get_ylabel() for a in fig.axes if a is not ax} == {"particle radius (mm)", "voidage eps (-), mean over y"}


# ---------------------------------------------------------------------------
# Pictures and movies are written whole: a full disk, an interruption or another job's picture
# leaves no stub, no partial file and no lost picture; the input is never drawn over.


def _full_disk(monkeypatch):
    """PIL's save as on a full disk: it creates the file, then its final flush fails."""
    import errno

    from PIL import Image

    def save(self, fp, *args, **kwargs):
        open(fp, "wb").close()
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Image.Image, "save", save)


def _one_line(err):
    lines = [line for line in err.strip().splitlines() if line.strip()]
    return len(lines) == 1 and "Traceback" not in err


@pytest.mark.parametrize("option,name", [("--out", "p.png"), ("--movie", "m.gif")])
def test_full_disk_leaves_no_stub_and_says_so_in_one_line(result, tmp_path, monkeypatch, capsys, option, name):
    path, _ = result
    out = tmp_path / name
    _full_disk(monkeypatch)
    code = cli.main(["plot", str(path), option, str(out)])
    err = capsys.readouterr().err
    assert code == 1 and _one_line(err) and f"{option} {out}" in err and "No space left on device" in err, err
    assert "nothing written" in err and os.listdir(tmp_path) == []
    monkeypatch.undo()  # the disk has room again: the same command is not refused by a stub
    assert cli.main(["plot", str(path), option, str(out)]) == 0
    assert os.listdir(tmp_path) == [name] and out.stat().st_size > 0


@pytest.mark.parametrize("signum,status,words", [(signal.SIGINT, 130, "interrupted"),
                                                 (signal.SIGTERM, 143, "stopped by SIGTERM")])
def test_an_interrupted_movie_leaves_no_file(result, tmp_path, monkeypatch, capsys, signum, status, words):
    from matplotlib import animation

    path, data = result
    out = tmp_path / "mv.gif"
    grab = animation.PillowWriter.grab_frame
    grabbed = []

    def grab_then_signal(self, **kwargs):
        grab(self, **kwargs)
        grabbed.append(1)
        if len(grabbed) == 2:
            os.kill(os.getpid(), signum)
            time.sleep(1.0)

    monkeypatch.setattr(animation.PillowWriter, "grab_frame", grab_then_signal)
    code = cli.main(["plot", str(path), "--movie", str(out)])
    err = capsys.readouterr().err
    assert len(grabbed) == 2 and code == status and _one_line(err) and f"{words}; nothing written to {out}" in err
    assert os.listdir(tmp_path) == []
    monkeypatch.undo()  # the rerun is not refused
    assert cli.main(["plot", str(path), "--movie", str(out)]) == 0
    from PIL import Image

    with Image.open(out) as gif:
        assert gif.n_frames == len(data["time"])


def test_plot_refuses_to_draw_over_its_input(result, tmp_path, monkeypatch, capsys):
    path, _ = result
    g = tmp_path / "g.h5"
    shutil.copyfile(path, g)
    os.link(g, tmp_path / "hard.h5")
    os.symlink(g, tmp_path / "soft.png")
    before = g.read_bytes()
    monkeypatch.chdir(tmp_path)
    for args in (["--out", "g.h5", "--force"], ["--out", str(g), "--force"], ["--out", "./g.h5"],
                 ["--out", "hard.h5", "--force"], ["--out", "soft.png", "--force"], ["--movie", "g.h5", "--force"]):
        code = cli.main(["plot", "g.h5", *args])
        err = capsys.readouterr().err
        assert code == 2 and _one_line(err) and f"{args[1]}: is the input file g.h5" in err, (args, err)
    assert g.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["g.h5", "hard.h5", "soft.png"]
    assert output.read(str(g))["time"].size == 3


@pytest.mark.parametrize("value", [float("nan"), float("inf"), 0.0, -1e-3])
def test_a_radius_that_cannot_be_drawn_is_named(result, tmp_path, capsys, value):
    import h5py

    path, _ = result
    bad = tmp_path / "bad.h5"
    shutil.copyfile(path, bad)
    with h5py.File(bad, "a") as f:
        f["particles/radius"][0] = value
    words = f"{bad}: /particles/radius holds 1 of 1 radii that are not a finite number > 0 (particle 0: {value:g} m)"
    for args in (["--out", str(tmp_path / "b.png")], ["--movie", str(tmp_path / "b.gif")]):
        code = cli.main(["plot", str(bad), *args])
        err = capsys.readouterr().err
        assert code == 2 and _one_line(err) and words in err, err
    with pytest.raises(output.OutputError, match="radius"):
        plot.side_view(bad)
    assert sorted(os.listdir(tmp_path)) == ["bad.h5"]


def test_a_picture_another_job_wrote_meanwhile_is_kept(result, tmp_path):
    from cfddem_jax import paths

    path, _ = result
    out = tmp_path / "p.png"
    found = paths.identity(out)  # none yet, when this job begins
    out.write_bytes(b"another job's picture")
    written = plot.side_view(path, out=out, found=found)
    assert written == str(tmp_path / "p-2.png") and out.read_bytes() == b"another job's picture"
    with open(written, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    found = paths.identity(out)  # found, replaced (--force): replaced as it was found
    assert plot.movie(path, tmp_path / "m.gif", found=None) == str(tmp_path / "m.gif")
    assert plot.side_view(path, out=out, found=found) == str(out) and out.read_bytes()[:4] == b"\x89PNG"
    assert sorted(os.listdir(tmp_path)) == ["m.gif", "p-2.png", "p.png"]
