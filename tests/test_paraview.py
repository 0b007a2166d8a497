"""The XDMF sidecar opened by ParaView itself (pvbatch, off-screen under Xvfb): time steps, the
particle count, the arrays, and one rendered picture."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from util import require

HERE = os.path.dirname(os.path.abspath(__file__))


@pytest.fixture
def display():
    """An Xvfb display for ParaView's X OpenGL window, started here and waited for (-displayfd
    prints its number once it accepts connections; xvfb-run's own wait raced pvbatch)."""
    require(bool(shutil.which("pvbatch") and shutil.which("Xvfb")), "ParaView (pvbatch) or Xvfb",
            "apt-get install paraview python3-paraview xvfb xauth, as .ci/run does")
    server = subprocess.Popen(["Xvfb", "-displayfd", "1", "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    number = server.stdout.readline().strip()
    try:
        assert number.isdigit(), "Xvfb did not start"
        yield f":{number}"
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_paraview_reads_and_renders_a_run(tmp_path, display):
    out = tmp_path / "run.h5"
    res = subprocess.run([sys.executable, "-m", "cfddem_jax.cli", "run", "small-cloud", "--set", "particles.count=30",
                          "--t-end", "0.04", "--set", "output.interval=0.01", "--out", str(out), "--quiet"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    png = tmp_path / "last.png"
    for _ in range(4):
        res = subprocess.run(["pvbatch", os.path.join(HERE, "paraview_check.py"), str(tmp_path / "run.xdmf"), str(png)],
                             capture_output=True, text=True, timeout=300, env=dict(os.environ, DISPLAY=display))
        # Here one pvbatch in three or four could not open its window on a fresh Xvfb ("bad X server
        # connection", SIGABRT) and the next one could: a start-up race of the X connection, not a
        # reading or rendering failure, so that alone is retried.
        if "bad X server connection" not in res.stdout + res.stderr:
            break
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    seen = json.loads(res.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(seen["times"], [0.0, 0.01, 0.02, 0.03, 0.04], atol=1e-6)
    blocks = {name.split("[")[0]: b for name, b in seen["blocks"].items()}
    assert blocks["particles"]["points"] == 30
    assert set(blocks["particles"]["point_arrays"]) == {"velocity", "radius", "size_class"}
    assert blocks["fluid"]["cells"] == 8 * 8 * 16 and set(blocks["fluid"]["cell_arrays"]) == {"u", "p", "eps"}
    # The picture: the box's outline and the spheres coloured by radius, not a blank image.
    from PIL import Image

    pixels = np.asarray(Image.open(png).convert("RGB")).reshape(-1, 3)
    colours = {tuple(p) for p in pixels[:: 7]}
    assert len(colours) > 50
