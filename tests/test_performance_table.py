"""docs/performance.md's current table is the one its benchmarks' JSON records give
(benchmarks/current_table.py), so a figure in it cannot be edited by hand or left stale."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import current_table  # noqa: E402


def test_the_current_table_is_the_records():
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "current_table.py"), "--check"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


def test_every_recorded_row_has_a_figure_and_a_date():
    for row in current_table.ROWS:
        if not (ROOT / row.__defaults__[0]).exists():
            assert row.__doc__ and ": `python benchmarks/" in row.__doc__  # listed beneath the table instead
            continue
        for what, figure, where, command in row():
            assert what and figure and "no record" not in figure
            assert any(ch.isdigit() for ch in figure) and "20" in where  # a number, and a date


def test_a_record_without_its_date_is_refused(tmp_path, monkeypatch):
    record = json.loads((ROOT / "benchmarks" / "jax_path.json").read_text())
    del record["date"]
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "jax_path.json").write_text(json.dumps(record))
    monkeypatch.setattr(current_table, "ROOT", str(tmp_path))
    with pytest.raises(KeyError, match="date"):
        current_table.jax_path()


def test_the_document_is_what_compare_py_writes_around_its_run():
    # compare.py writes docs/performance.md as performance_current.md, its run, performance_notes.md:
    # a paragraph edited in the document alone would be lost at its next run.
    doc = (ROOT / "docs" / "performance.md").read_text()
    current = (ROOT / "benchmarks" / "performance_current.md").read_text().strip()
    notes = (ROOT / "benchmarks" / "performance_notes.md").read_text().strip()
    assert doc.startswith("# Performance\n\n" + current + "\n")
    assert doc.rstrip().endswith(notes)
