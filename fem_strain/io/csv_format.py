"""Comma-separated particle tables (``.csv``, ``.csv.gz``).

Layout: optional comment lines starting with ``#`` (anywhere), then a header row
naming the columns, then one row per particle. Column names are case-insensitive
(and may be quoted); ``x`` and ``y`` are required, ``id`` (default ``arange(N)``)
and ``radius`` are optional, every other column becomes a numeric attribute
(names sanitised to identifiers). Values must be numbers; blank lines are ignored.

Our writer also stores step, time, box, periodic axes, tilt and plane in one comment line
``# fem_strain: step=... time=... box=xlo xhi ylo yhi periodic=xy tilt=... plane=xy``,
read back when present.
"""
from __future__ import annotations

import re
from collections import Counter

import numpy as np

from ..errors import ReadError
from ..snapshot import Snapshot
from ._text import LineReader, check_ids, column_values, format_rows, open_write, parse_block, show, AttrNames
from .limits import DEFAULT_LIMITS, ReadLimits, check_particles

NAME = "csv"
EXTENSIONS = [".csv", ".csv.gz"]
DESCRIPTION = "CSV table with header row: id,x,y[,radius,...] in any order; other numeric columns as attributes"

_NOT_A_ROW = re.compile(rb"^[ \t\r]*(?:#|$)", re.MULTILINE)
_META = re.compile(rb"^#\s*fem_strain:(.*)$")


def read(stream, source: str, frame: int = 0, *, limits: ReadLimits = DEFAULT_LIMITS) -> Snapshot:
    """Read a snapshot from an open binary CSV stream (``source`` names it in errors)."""
    if frame not in (0, -1):
        raise ReadError(f"{source}: frame {frame} requested, but a CSV file holds 1 frame")
    lr = LineReader(stream, source, limits.max_line_bytes)
    meta = {}
    header = None
    while True:
        line = lr.readline()
        if line is None:
            raise lr.error("expected a header row naming the columns (e.g. id,x,y,radius), found end of file",
                           lr.lineno + 1)
        if line.startswith(b"#"):
            _parse_meta(line, meta, lr)
            continue
        if line.strip():
            header = line
            break
    header_line = lr.lineno
    try:
        names = [t.strip().strip("\"'").strip().lower() for t in header.decode("utf-8").lstrip("\ufeff").split(",")]
    except UnicodeDecodeError as e:
        raise lr.error("header row is not UTF-8 text", header_line) from e
    if any(not n for n in names):
        raise lr.error(f"header row has an empty column name: {show(header)}", header_line)
    for req in ("x", "y"):
        if req not in names:
            raise lr.error(f"header row must name columns 'x' and 'y', got {names}", header_line)
    dup = sorted(n for n, c in Counter(names).items() if c > 1)
    if dup:
        raise lr.error(f"header row names column(s) {dup} more than once", header_line)

    block = _read_rows(lr, limits, header_line)
    first = header_line + 1
    what = ",".join(names)
    table = None
    if b"#" not in block:
        nrows = block.count(b"\n") + (0 if block.endswith(b"\n") or not block else 1)
        try:
            table = parse_block(block, nrows, len(names), lr, first, ",", what)
        except ReadError:
            table = None  # maybe blank lines: retry below, which also names the bad line
    if table is None:
        # Comment or blank lines interleaved: drop them, keeping the real line numbers.
        keep, line_numbers = [], []
        for k, raw in enumerate(block.split(b"\n")):
            s = raw.strip()
            if not s:
                continue
            if s.startswith(b"#"):
                _parse_meta(raw.rstrip(b"\r"), meta, lr)
                continue
            keep.append(raw)
            line_numbers.append(first + k)
        block = b"\n".join(keep) + (b"\n" if keep else b"")
        table = parse_block(block, len(keep), len(names), lr, first, ",", what, line_numbers)

    cols = {n: table[:, j] for j, n in enumerate(names)}
    pos = np.column_stack([cols["x"], cols["y"]]) if len(table) else np.empty((0, 2))
    ids = check_ids(cols.get("id"), lr, header_line)
    radius = cols.get("radius")
    attrs, name_of = {}, AttrNames()
    for n in names:
        if n in ("id", "x", "y", "radius"):
            continue
        attrs[name_of(n)] = column_values(n, cols[n])
    return Snapshot(pos, ids=ids, radius=radius, attrs=attrs, **meta)


def _read_rows(lr: LineReader, limits: ReadLimits, header_line: int) -> bytes:
    """The rest of the file, read only while it has at most ``limits.max_particles`` data rows."""
    if limits.max_particles is None:
        return lr.read_lines(1 << 62)[0]
    pieces, rows = [], 0
    while True:
        want = max(limits.max_particles + 1 - rows, 1 << 16)
        piece, got = lr.read_lines(want)
        pieces.append(piece)
        if got < want:  # end of file
            return b"".join(pieces)
        # blank and comment lines are not particles: a quick upper bound of the rows first, the exact
        # count (indented comments, whitespace-only lines) only when it would refuse
        rows += got - piece.count(b"\n#") - piece.count(b"\n\n") - piece.startswith((b"#", b"\n"))
        if rows > limits.max_particles:
            rows = sum(len(p.splitlines()) - len(_NOT_A_ROW.findall(p, 0, len(p) - p.endswith(b"\n")))
                       for p in pieces)
            check_particles(rows, limits, lr.source, f", lines {header_line + 1}-{lr.lineno}", at_least=True)


def _parse_meta(line: bytes, meta: dict, lr: LineReader) -> None:
    m = _META.match(line)
    if not m:
        return
    try:
        text = m.group(1).decode("ascii")
        for key in ("step", "time"):
            mm = re.search(key + r"=(\S+)", text)
            if mm:
                meta[key] = int(mm.group(1)) if key == "step" else float(mm.group(1))
        mm = re.search(r"box=(\S+) (\S+) (\S+) (\S+)", text)
        if mm:
            v = [float(t) for t in mm.groups()]
            meta["box"] = [[v[0], v[1]], [v[2], v[3]]]
        mm = re.search(r"periodic=(\S+)", text)
        if mm:
            meta["periodic"] = ("x" in mm.group(1), "y" in mm.group(1))
        mm = re.search(r"tilt=(\S+)", text)
        if mm:
            meta["tilt"] = float(mm.group(1))
        mm = re.search(r"plane=(\S+)", text)
        if mm:
            meta["plane"] = mm.group(1)
    except (UnicodeDecodeError, ValueError) as e:
        raise lr.error(f"malformed fem_strain metadata comment {show(line)}") from e


def write(snapshot: Snapshot, path) -> None:
    """Write ``id,x,y[,radius],attrs...``; floats exact (shortest round-trip repr)."""
    names = ["id", "x", "y"]
    cols = [snapshot.ids, snapshot.positions[:, 0], snapshot.positions[:, 1]]
    if snapshot.radius is not None:
        names.append("radius")
        cols.append(snapshot.radius)
    for k, v in snapshot.attrs.items():
        names.append(k)
        cols.append(v)
    meta = []
    if snapshot.step is not None:
        meta.append(f"step={snapshot.step}")
    if snapshot.time is not None:
        meta.append(f"time={snapshot.time!r}")
    if snapshot.box is not None:
        b = snapshot.box.tolist()
        meta.append(f"box={b[0][0]!r} {b[0][1]!r} {b[1][0]!r} {b[1][1]!r}")
    if any(snapshot.periodic):
        meta.append("periodic=" + "".join(a for a, p in zip("xy", snapshot.periodic) if p))
    if snapshot.tilt != 0.0:
        meta.append(f"tilt={snapshot.tilt!r}")
    if snapshot.plane is not None:
        meta.append(f"plane={snapshot.plane}")
    with open_write(path) as fh:
        if meta:
            fh.write(("# fem_strain: " + " ".join(meta) + "\n").encode("ascii"))
        fh.write((",".join(names) + "\n").encode("ascii"))
        fh.write(format_rows(cols, ","))
