"""Whitespace-separated particle tables with a header line (``.txt .dat .table .tab``, + ``.gz``).

What Yade's ``yade.export.text`` / ``textExt`` and PFC/FISH or spreadsheet exports
write: one particle per line, numbers separated by spaces or tabs, and one line
naming the columns.

How the header line is recognised (the first rule that applies):

1. Yade's ``#format x_y_z_r`` line: the names are the ``_``-separated words after
   ``#format`` (``x_y_z_r`` -> ``x y z r``);
2. the last line before the first data row that has as many words as a data
   row and is not all numbers, with or without a comment marker in front
   (``# id x y radius``, ``; id x y rad``, ``% ...`` or a bare ``id x y radius``);
3. otherwise: a ReadError that says a header line is needed.

A data row is a line whose words are all numbers. Comment lines (starting with
``#``, ``;`` (Itasca) or ``%``) and blank lines are skipped anywhere. Column names
are matched as in CSV files (case-insensitive aliases, ``columns=`` mapping; see
:mod:`fem_strain.io._columns`). Our writer writes ``# fem_strain: ...`` metadata
(step, time, box, periodic, tilt) and a ``# id x y radius ...`` header.
"""
from __future__ import annotations

import re
from collections import Counter

from ..errors import ReadError
from ..snapshot import Snapshot
from ._columns import header_roles, table_snapshot
from ._text import LineReader, check_ids, format_rows, open_write, read_table_body, show
from .csv_format import _meta_line, _parse_meta, table_columns
from .limits import DEFAULT_LIMITS, ReadLimits

NAME = "table"
_BASE = [".txt", ".dat", ".table", ".tab"]
EXTENSIONS = _BASE + [e + ".gz" for e in _BASE]
DESCRIPTION = "whitespace-separated table with a header line (Yade export.text, PFC/FISH tables); '#' headers too"

_COMMENTS = (b"#", b";", b"%")
_YADE = re.compile(rb"^#\s*format\s+(\S+)\s*$")


def _is_number(tok: bytes) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _strip_marker(line: bytes) -> bytes:
    s = line.strip()
    while s[:1] in (b"#", b";", b"%"):
        s = s[1:].lstrip()
    return s


def read(stream, source: str, frame: int = 0, *, plane=None, columns=None,
         limits: ReadLimits = DEFAULT_LIMITS) -> Snapshot:
    """Read a snapshot from an open binary whitespace table (``source`` names it in errors)."""
    if frame not in (0, -1):
        raise ReadError(f"{source}: frame {frame} requested, but a table file holds 1 frame")
    lr = LineReader(stream, source, limits.max_line_bytes)
    meta = {}
    candidates = []  # (line number, words) of possible header lines before the data
    yade = None
    while True:
        line = lr.readline()
        if line is None:
            raise lr.error("no data rows (lines of numbers) found", lr.lineno + 1)
        s = line.strip()
        if not s:
            continue
        if s.startswith(b"#"):
            _parse_meta(s, meta, lr)
            m = _YADE.match(s)
            if m:
                yade = (lr.lineno, m.group(1).split(b"_"))
                continue
        words = _strip_marker(s).split()
        if not s.startswith(_COMMENTS) and words and all(_is_number(w) for w in words):
            first_data = line
            break
        if words and not s.startswith(b"# fem_strain:"):
            candidates.append((lr.lineno, words))
    ncols = len(first_data.split())
    if yade is not None:
        header_line, words = yade
        if len(words) != ncols:
            raise lr.error(f"the '#format' line names {len(words)} columns but the first data row has {ncols}",
                           header_line)
    else:
        header_line, words = next(((ln, w) for ln, w in reversed(candidates)
                                   if len(w) == ncols and not all(_is_number(t) for t in w)), (None, None))
        if header_line is None:
            detail = ""
            if candidates:
                ln, w = candidates[-1]
                detail = f" (line {ln} has {len(w)} words: {show(b' '.join(w))})"
            raise lr.error(f"no header line naming the {ncols} columns of the data rows{detail}; add one before "
                           f"the data, e.g. '# id x y radius'", lr.lineno)
    try:
        names = [w.decode("utf-8").strip("\"'") for w in words]
    except UnicodeDecodeError as e:
        raise lr.error("header line is not UTF-8 text", header_line) from e
    low = [n.lower() for n in names]
    dup = sorted(n for n, c in Counter(low).items() if c > 1)
    if dup:
        raise lr.error(f"header line names column(s) {dup} more than once", header_line)
    roles = header_roles(low, columns, plane, lr, header_line)
    lr.pushback(first_data)
    table = read_table_body(lr, ncols, None, " ".join(low), comments=_COMMENTS,
                            on_comment=lambda raw: _parse_meta(raw.strip(), meta, lr),
                            max_rows=limits.max_particles)
    cols = {n: table[:, j] for j, n in enumerate(low)}
    return table_snapshot(cols, roles=roles, plane=plane, meta=meta, source=source,
                          check_ids=lambda ids: check_ids(ids, lr, header_line))


def write(snapshot: Snapshot, path) -> None:
    """Write ``# id x y [radius] attrs...`` and space-separated rows; floats exact."""
    names, cols = table_columns(snapshot)
    with open_write(path) as fh:
        fh.write(_meta_line(snapshot))
        fh.write(("# " + " ".join(names) + "\n").encode("ascii"))
        fh.write(format_rows(cols, " "))
