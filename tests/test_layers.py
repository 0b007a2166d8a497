"""The package's import graph: the layers drawn in docs/design.md, no cycles (import-linter's
contracts in pyproject.toml), and the project's own imports at the top of every module."""

import ast
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# The command-line modules import per command, so that ``--help`` and the quick commands start
# without loading JAX; everywhere else the graph is at the top of the file where a reader sees it.
PER_COMMAND = {"cfddem_jax/cli.py", "calibrate/cli.py"}


def test_the_layers_and_no_cycles_hold():
    exe = shutil.which("lint-imports") or os.path.join(os.path.dirname(sys.executable), "lint-imports")
    if not os.path.exists(exe):
        pytest.fail("lint-imports is missing: pip install -e '.[test]' installs import-linter")
    out = subprocess.run([exe, "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "2 kept, 0 broken" in out.stdout


def _inner_project_imports(path: pathlib.Path):
    tree = ast.parse(path.read_text())
    found = []
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                relative = isinstance(node, ast.ImportFrom) and node.level > 0
                absolute = (isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in ("cfddem_jax", "calibrate")) \
                    or (isinstance(node, ast.Import) and any(a.name.split(".")[0] in ("cfddem_jax", "calibrate") for a in node.names))
                if relative or absolute:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


def test_project_imports_sit_at_the_top_of_modules():
    files = [p for pkg in ("cfddem_jax", "calibrate") for p in (ROOT / pkg).rglob("*.py")]
    assert len(files) > 30
    inner = [hit for p in files if str(p.relative_to(ROOT)) not in PER_COMMAND for hit in _inner_project_imports(p)]
    assert inner == []
