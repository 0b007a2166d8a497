"""The notebooks in notebooks/ run top to bottom, and their committed outputs come from a real run.

Each notebook is executed with nbclient in a kernel running this interpreter (``sys.executable``),
so the package under test is the one pytest imports. The committed file is never written: a
temporary copy is executed, with the notebooks folder as working directory.
"""

import json
import os
import re
import shutil
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
KERNEL = "python3"
ANSI = re.compile(r"\x1b\[[0-9;]*m")


@pytest.fixture
def python3_kernel(tmp_path, monkeypatch):
    """A ``python3`` kernel spec that runs ``sys.executable``, first on the Jupyter path.

    Installed into a temporary directory every time rather than only when ``python3`` is
    missing: a ``python3`` spec left in the user's Jupyter directory by another environment
    would otherwise run the notebooks with a different interpreter (and package).
    """
    spec_dir = tmp_path / "jupyter" / "kernels" / KERNEL
    spec_dir.mkdir(parents=True)
    spec = {"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "Python 3 (ipykernel)", "language": "python"}
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    old = os.environ.get("JUPYTER_PATH")
    monkeypatch.setenv("JUPYTER_PATH", os.pathsep.join([str(tmp_path / "jupyter")] + ([old] if old else [])))
    from jupyter_client.kernelspec import KernelSpecManager

    assert KernelSpecManager().get_kernel_spec(KERNEL).argv[0] == sys.executable
    return KERNEL


def test_there_are_notebooks():
    assert NOTEBOOKS, f"no notebooks in {NOTEBOOK_DIR}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_committed_notebook_has_outputs(path):
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name} has no code cells"
    for i, cell in enumerate(code):
        assert cell.outputs, f"{path.name}: code cell {i} has no committed output (execute the notebook)"
        assert cell.execution_count is not None, f"{path.name}: code cell {i} was not executed"
        errors = [o for o in cell.outputs if o.output_type == "error"]
        assert not errors, f"{path.name}: code cell {i} has a committed error output: {errors[0].ename}"
    # Executed in order, top to bottom, in one kernel session.
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1)), path.name
    # No paths of the machine that ran it (sources and text outputs; images are base64).
    text = "\n".join([c.source for c in nb.cells]
                     + [o.get("text", "") + o.get("data", {}).get("text/plain", "") + "\n".join(o.get("traceback", []))
                        for c in code for o in c.outputs])
    for local in {str(ROOT), str(Path.home())} - {"/"}:
        assert local not in text, f"{path.name} contains the local path {local}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, python3_kernel):
    copy = tmp_path / path.name
    shutil.copyfile(path, copy)
    nb = nbformat.read(copy, as_version=4)
    client = NotebookClient(nb, timeout=600, kernel_name=python3_kernel,
                            resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    error = None
    try:
        client.execute()
    except CellExecutionError as err:
        error = ANSI.sub("", str(err))  # the cell's source, its output and the traceback
    nbformat.write(nb, copy)  # the executed copy, for a look after a failure
    if error is not None:
        pytest.fail(f"{path.name}: a cell raised\n{error}", pytrace=False)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not [o for o in cell.outputs if o.output_type == "error"], path.name
    # The numbers the committed outputs show are the ones a fresh run prints (a stale output, say
    # of an older grid, fails here), to 2% (or 1e-6 absolute), wall-clock seconds left out.
    committed = nbformat.read(path, as_version=4)
    fresh_cells = [c for c in nb.cells if c.cell_type == "code"]
    for k, (old, new) in enumerate(zip([c for c in committed.cells if c.cell_type == "code"], fresh_cells)):
        want, got = printed_numbers(old), printed_numbers(new)
        assert len(want) == len(got), f"{path.name}, code cell {k}: prints {len(got)} numbers, committed {len(want)}"
        for a, b in zip(want, got):
            assert b == pytest.approx(a, rel=0.02, abs=1e-6), f"{path.name}, code cell {k}: {a} committed, {b} now"


# Lines that report progress or wall-clock time (they differ from run to run); and seconds after
# a colon or parenthesis ("N = 774:  18.4 s", "( 14.7 s)").
_TIMING_LINE = re.compile(r"iteration\s+\d+|evaluations|first call|rollout:|jax\.grad:|synthesized in|\bin [\d.]+ s\b")
_SECONDS = re.compile(r"[:(]\s*[\d.]+ s\b")
_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def printed_numbers(cell):
    """The numbers in a code cell's text outputs, in order, without timings."""
    out = []
    for o in cell.outputs:
        text = o.get("text", "") + o.get("data", {}).get("text/plain", "")
        if "<Figure" in text:
            continue
        for line in ANSI.sub("", text).splitlines():
            if _TIMING_LINE.search(line):
                continue
            out += [float(x) for x in _NUMBER.findall(_SECONDS.sub("", line))]
    return out
