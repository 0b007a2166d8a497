"""A peer's finished comparison, read back for the report: ``cfddem validate --peer FILE``.

A peer (another code on the same problem) takes too long to run beside the report (DPMFoam: an
hour for the Goldschmidt column), and what its numbers mean is the comparison's business, not the
package's. So the comparison's own script (``benchmarks/goldschmidt_report.py`` in the source
tree) writes the finished section into its JSON, and this module only reads and checks it:

``section``: ``key``, ``title``, ``rows`` (each ``quantity``, ``simulated``, ``reference``,
``error`` (relative, or null), ``tolerance``, ``kind`` = ``"peer"``; optional ``reference_name``
and ``explanation``), ``notes`` (Markdown paragraphs) and optional ``figure``, a PNG's path
relative to the file's folder that the report copies in. A peer's rows are reported, never judged,
so a file can neither pass nor fail the report.
"""

from __future__ import annotations

import json
import math
import os

from .validation import PEER, Row, Section


class PeerFileError(ValueError):
    """A comparison file that cannot be read; the message names the file and what is wrong."""


_REQUIRED = object()  # a field without a default


def read(path: str) -> Section:
    """The section held by the comparison file ``path`` (see the module docstring)."""
    if not os.path.isfile(path):
        raise PeerFileError(f"{path}: no such file (benchmarks/goldschmidt_peer.py writes one)")
    try:
        with open(path) as f:
            content = json.load(f)
    except (OSError, ValueError) as e:
        raise PeerFileError(f"{path}: not a comparison JSON ({e})") from None
    s = content.get("section") if isinstance(content, dict) else None
    if not isinstance(s, dict):
        raise PeerFileError(f"{path}: no section in it (benchmarks/goldschmidt_report.py FILE writes it from the "
                            "file's runs)")

    def fail(where: str, problem: str):
        raise PeerFileError(f"{path}: section.{where} {problem}")

    def field(d: dict, where: str, name: str, kind: str, default=_REQUIRED):
        x = d.get(name)
        if x is None:
            if default is _REQUIRED:
                fail(where + name, "missing")
            return default
        if not (isinstance(x, str) if kind == "string" else
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)):
            fail(where + name, f"is not a {kind}")
        return x

    key, title = field(s, "", "key", "string"), field(s, "", "title", "string")
    items = s.get("rows")
    if not isinstance(items, list) or not items:
        fail("rows", "missing, empty or not a list")
    notes = s.get("notes", [])
    if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes):
        fail("notes", "is not a list of strings")
    rows = []
    for i, r in enumerate(items):
        where = f"rows[{i}]."
        if not isinstance(r, dict):
            fail(f"rows[{i}]", "is not an object")
        kind = field(r, where, "kind", "string")
        if kind != PEER:
            fail(where + "kind", f"is {kind!r}, not {PEER!r}: a peer's rows are reported, never judged")
        if r.get("passed") is not None:
            fail(where + "passed", "is set: a peer's rows are reported, never judged")
        rows.append(Row(field(r, where, "quantity", "string"), field(r, where, "simulated", "number"),
                        field(r, where, "reference", "number"), field(r, where, "tolerance", "string"), None,
                        field(r, where, "error", "number", None), field(r, where, "reference_name", "string", ""),
                        PEER, field(r, where, "explanation", "string", "")))
    figure = field(s, "", "figure", "string", "")
    if figure:
        figure = os.path.join(os.path.dirname(os.path.abspath(path)), figure)
        if not os.path.isfile(figure):
            fail("figure", f"{s['figure']}: no such file beside it")
    return Section(key, title, rows, notes=list(notes), figure=figure)
