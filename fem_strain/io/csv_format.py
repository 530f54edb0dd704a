"""Comma-separated particle tables (``.csv``, ``.csv.gz``).

Layout: optional comment lines starting with ``#`` (anywhere), then a header row
naming the columns, then one row per particle. Column names are case-insensitive
(and may be quoted) and recognised by their usual aliases (``ID``, ``X``/``pos_x``/``px``,
``radius``/``rad``/``r``, ``diameter``/``diam``/``d`` as radius/2, ``vx``/``vel_x``...;
see :mod:`fem_strain.io._columns`), or named with ``columns={"x": "...", ...}``;
x and y are required, ``id`` (default ``arange(N)``) and the radius are optional,
every other column becomes a numeric attribute (names sanitised to identifiers).
A ``z`` column is kept (3D data are refused unless ``plane=`` projects them).
Values must be numbers; blank lines are ignored.

Our writer also stores step, time, box, periodic axes, tilt and plane in one comment line
``# fem_strain: step=... time=... box=xlo xhi ylo yhi periodic=xy tilt=... plane=xy``,
read back when present.
"""
from __future__ import annotations

import re
from collections import Counter


from ..errors import ReadError
from ..snapshot import Snapshot
from ._columns import header_roles, table_snapshot
from ._text import LineReader, check_ids, format_rows, open_write, read_table_body, show
from .limits import DEFAULT_LIMITS, ReadLimits

NAME = "csv"
EXTENSIONS = [".csv", ".csv.gz"]
DESCRIPTION = "CSV table with header row: id,x,y[,radius,...] in any order; other numeric columns as attributes"

_META = re.compile(rb"^#\s*fem_strain:(.*)$")


def read(stream, source: str, frame: int = 0, *, plane=None, columns=None,
         limits: ReadLimits = DEFAULT_LIMITS) -> Snapshot:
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
    dup = sorted(n for n, c in Counter(names).items() if c > 1)
    if dup:
        raise lr.error(f"header row names column(s) {dup} more than once", header_line)
    roles = header_roles(names, columns, plane, lr, header_line)
    table = read_table_body(lr, len(names), ",", ",".join(names),
                            on_comment=lambda raw: _parse_meta(raw, meta, lr), max_rows=limits.max_particles)
    cols = {n: table[:, j] for j, n in enumerate(names)}
    return table_snapshot(cols, roles=roles, plane=plane, meta=meta, source=source,
                          check_ids=lambda ids: check_ids(ids, lr, header_line))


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


def _meta_line(snapshot: Snapshot) -> bytes:
    """``# fem_strain: step=... time=... box=... periodic=... tilt=... plane=...`` (empty if none is set)."""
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
    return ("# fem_strain: " + " ".join(meta) + "\n").encode("ascii") if meta else b""


def table_columns(snapshot: Snapshot):
    """Names and arrays of a table's columns: ``id x y [radius] attrs...``."""
    names = ["id", "x", "y"]
    cols = [snapshot.ids, snapshot.positions[:, 0], snapshot.positions[:, 1]]
    if snapshot.radius is not None:
        names.append("radius")
        cols.append(snapshot.radius)
    for k, v in snapshot.attrs.items():
        names.append(k)
        cols.append(v)
    return names, cols


def write(snapshot: Snapshot, path) -> None:
    """Write ``id,x,y[,radius],attrs...``; floats exact (shortest round-trip repr)."""
    names, cols = table_columns(snapshot)
    with open_write(path) as fh:
        fh.write(_meta_line(snapshot))
        fh.write((",".join(names) + "\n").encode("ascii"))
        fh.write(format_rows(cols, ","))
