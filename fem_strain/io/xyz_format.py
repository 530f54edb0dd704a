"""XYZ and extended XYZ (``.xyz .extxyz``, + ``.gz``), as OVITO and ASE write them; multi-frame.

A frame is the number of particles N, a comment line, and N rows. In extended
XYZ the comment line holds ``key=value`` pairs (values may be quoted):

* ``Properties=name:type:count:...`` names the columns: type ``S`` string, ``R``
  real, ``I`` integer, ``L`` logical (T/F); a property with count k > 1 spans k
  columns (``pos:R:3`` -> x y z, ``velo:R:2`` -> vx vy);
* ``Lattice="ax ay az bx by bz cx cy cz"`` the cell vectors, ``Origin="ox oy oz"``
  (OVITO) its corner, ``pbc="T T F"`` the periodic axes (default ``T T T`` when a
  Lattice is given, as in ASE) -> ``Snapshot.box``/``periodic``/``tilt``;
* ``Time=`` -> time, ``Timestep=``/``step=`` -> step.

Known property names: ``pos``/``positions`` -> positions (z kept as the attribute
``z`` when it varies: 3D data are refused unless ``plane=`` projects them),
``id``/``ids`` -> ids, ``radius``, ``diameter`` -> radius / 2, ``velo``/``vel``/
``velocities`` -> vx vy vz, ``species``/``type`` -> the integer attribute
``type`` (species names become 1, 2, ... in order of first appearance, unless
they are integers); anything else numeric -> attributes (``name`` or ``name_0``,
``name_1``...). A plain XYZ file (no ``Properties``) is read as ``species x y z``.

Writing: extended XYZ with ``Properties=id:I:1:pos:R:3[:radius:R:1][:attrs]``,
``Lattice``/``Origin``/``pbc`` when the snapshot has a box, ``Time``/``Timestep``;
floats exact.
"""
from __future__ import annotations

import re

import numpy as np

from ..errors import ReadError
from ..snapshot import Snapshot
from ._columns import header_roles, table_snapshot
from ._text import LineReader, check_ids, format_rows, open_write, show
from .limits import DEFAULT_LIMITS, ReadLimits, check_particles

NAME = "xyz"
_BASE = [".xyz", ".extxyz"]
EXTENSIONS = _BASE + [e + ".gz" for e in _BASE]
DESCRIPTION = "extended XYZ (OVITO/ASE: Properties=, Lattice=, pbc=), multi-frame; plain XYZ as species x y z"

_ALIASES = {"pos": "pos", "positions": "pos", "position": "pos", "velo": "v", "vel": "v", "velocities": "v",
            "velocity": "v"}
_KV = re.compile(r'(\w+)\s*=\s*("[^"]*"|\'[^\']*\'|\{[^}]*\}|\S+)')


def _comment_keys(line: str) -> dict:
    out = {}
    for key, value in _KV.findall(line):
        if value[:1] in "\"'{":
            value = value[1:-1]
        out[key.lower()] = value
    return out


def _columns(props: str, lr: LineReader):
    """Expand ``name:type:count`` triples into column names and types."""
    parts = props.split(":")
    if len(parts) % 3:
        raise lr.error(f"Properties= must be name:type:count triples, got {props!r}")
    names, types = [], []
    for k in range(0, len(parts), 3):
        name, typ, count = parts[k], parts[k + 1].upper(), parts[k + 2]
        if typ not in ("S", "R", "I", "L") or not count.isdigit() or int(count) < 1:
            raise lr.error(f"Properties=: bad triple {':'.join(parts[k:k + 3])!r} (expected name:S|R|I|L:count)")
        count = int(count)
        base = _ALIASES.get(name.lower(), name)
        if base == "pos":
            sub = ["x", "y", "z"][:count] if count <= 3 else [f"pos_{i}" for i in range(count)]
        elif base == "v":
            sub = ["vx", "vy", "vz"][:count] if count <= 3 else [f"velo_{i}" for i in range(count)]
        else:
            sub = [name] if count == 1 else [f"{name}_{i}" for i in range(count)]
        names += sub
        types += [typ] * count
    return names, types


def _frame(lr: LineReader, limits: ReadLimits = DEFAULT_LIMITS):
    """(n, comment, raw block) of the next frame, or None at end of file."""
    line = lr.readline()
    while line is not None and not line.strip():
        line = lr.readline()
    if line is None:
        return None
    try:
        n = int(line.strip())
    except ValueError:
        raise lr.error(f"expected the number of particles of an XYZ frame, got {show(line)}") from None
    if n < 0:
        raise lr.error(f"number of particles must be >= 0, got {n}")
    count_line = lr.lineno
    check_particles(n, limits, lr.source, f", line {count_line} (number of particles)")  # before the block
    comment = lr.readline()
    if comment is None:
        raise lr.error("unexpected end of file: expected the comment line of an XYZ frame", lr.lineno + 1)
    block, got = lr.read_lines(n)
    if got < n:
        raise lr.error(f"file ends after {got} of the {n} particle lines announced on line {count_line}; "
                       "truncated file?", lr.lineno + 1)
    return n, comment, block, lr.lineno - n + 1


def read(stream, source: str, frame: int = 0, *, plane=None, columns=None,
         limits: ReadLimits = DEFAULT_LIMITS) -> Snapshot:
    """Read frame ``frame`` (0-based; negative from the end) of an (extended) XYZ stream."""
    lr = LineReader(stream, source, limits.max_line_bytes)
    frames = []
    k = 0
    while True:
        f = _frame(lr, limits)
        if f is None:
            break
        if frame >= 0 and k == frame:
            return _snapshot(f, lr, plane, columns)
        if frame < 0:
            frames.append(f)
            if len(frames) > -frame:
                frames.pop(0)
        k += 1
    if frame < 0 and len(frames) == -frame:
        return _snapshot(frames[0], lr, plane, columns)
    if k == 0:
        raise ReadError(f"{source}, line 1: no XYZ frame found (expected the number of particles)")
    raise ReadError(f"{source}: frame {frame} requested, but the file holds {k} frame(s)")


def _snapshot(f, lr: LineReader, plane, columns) -> Snapshot:
    n, comment, block, first_line = f
    comment_line = first_line - 1
    try:
        text = comment.decode("utf-8")
    except UnicodeDecodeError as e:
        raise lr.error("comment line is not UTF-8 text", comment_line) from e
    keys = _comment_keys(text)
    if "properties" in keys:
        names, types = _columns(keys["properties"], lr)
    else:
        names, types = ["species", "x", "y", "z"], ["S", "R", "R", "R"]
    rows = block.split(b"\n")
    if rows and rows[-1] == b"":
        rows.pop()
    tokens = [r.split() for r in rows]
    for j, t in enumerate(tokens):
        if len(t) != len(names):
            raise lr.error(f"expected {len(names)} columns ({' '.join(names)}), got {len(t)}", first_line + j)
    table = np.array(tokens, dtype=object).reshape(n, len(names)) if n else np.empty((0, len(names)), object)
    cols = {}
    for j, (name, typ) in enumerate(zip(names, types)):
        raw = table[:, j]
        if typ == "S":
            cols[name] = _codes(raw)
            continue
        if typ == "L":
            cols[name] = np.array([v in (b"T", b"True", b"true", b"1") for v in raw], dtype=np.int64)
            continue
        try:
            cols[name] = raw.astype(np.float64)
        except ValueError:
            for i, v in enumerate(raw):
                try:
                    float(v)
                except ValueError:
                    raise lr.error(f"column {j + 1} ({name}): expected a number, got {show(v, 30)}",
                                   first_line + i) from None
    if "species" in cols and "type" not in cols:
        cols["type"] = cols.pop("species")
    meta = {}
    for key, dest, conv in (("time", "time", float), ("timestep", "step", int), ("step", "step", int)):
        if key in keys:
            try:
                meta[dest] = conv(keys[key])
            except ValueError:
                raise lr.error(f"{key}= is not a number: {keys[key]!r}", comment_line) from None
    if "lattice" in keys:
        try:
            lat = np.array([float(v) for v in keys["lattice"].split()])
            origin = np.array([float(v) for v in keys.get("origin", "0 0 0").split()])
        except ValueError:
            raise lr.error("Lattice= / Origin= must be numbers", comment_line) from None
        if lat.size != 9 or origin.size != 3:
            raise lr.error(f"Lattice= needs 9 numbers and Origin= 3, got {lat.size} and {origin.size}", comment_line)
        pbc = keys.get("pbc", "T T T").replace(",", " ").split()
        if len(pbc) != 3:
            raise lr.error(f"pbc= needs 3 flags (e.g. \"T T F\"), got {keys['pbc']!r}", comment_line)
        meta["cell3"] = (origin, lat[0:3], lat[3:6], lat[6:9])
        meta["periodic3"] = tuple(p.upper() in ("T", "TRUE", "1") for p in pbc)
    low = [c.lower() for c in cols]
    if len(set(low)) != len(low):
        raise lr.error(f"Properties name columns more than once (case-insensitively): {list(cols)}", comment_line)
    roles = header_roles(list(cols), columns, plane, lr, comment_line)
    return table_snapshot(cols, roles=roles, plane=plane, meta=meta, source=lr.source,
                          check_ids=lambda ids: check_ids(ids, lr, comment_line))


def _codes(raw) -> np.ndarray:
    """Species strings -> int64 codes: the integers themselves, else 1, 2, ... by first appearance."""
    try:
        vals = np.array([int(v) for v in raw], dtype=np.int64)
        return vals
    except ValueError:
        pass
    table = {}
    return np.array([table.setdefault(v, len(table) + 1) for v in raw], dtype=np.int64)


def write(snapshot: Snapshot, path) -> None:
    """Write one extended-XYZ frame (see the module docstring)."""
    n = snapshot.n_particles
    z = snapshot.attrs.get("z")
    if z is None or snapshot.plane not in (None, "xy"):
        z = np.zeros(n)
    props = ["id:I:1", "pos:R:3"]
    cols = [snapshot.ids, snapshot.positions[:, 0], snapshot.positions[:, 1], z]
    if snapshot.radius is not None:
        props.append("radius:R:1")
        cols.append(snapshot.radius)
    for k, v in snapshot.attrs.items():
        if k == "z":
            continue
        props.append(f"{k}:{'I' if v.dtype.kind in 'biu' else 'R'}:1")
        cols.append(v)
    head = []
    if snapshot.box is not None:
        (xlo, xhi), (ylo, yhi) = snapshot.box.tolist()
        r = float(snapshot.radius.max()) if snapshot.radius is not None and n else 0.5
        zlo, zhi = (float(z.min()) - r, float(z.max()) + r) if n else (-r, r)
        lat = [xhi - xlo, 0.0, 0.0, snapshot.tilt, yhi - ylo, 0.0, 0.0, 0.0, zhi - zlo]
        head.append('Lattice="' + " ".join(map(repr, lat)) + '"')
        head.append('Origin="' + " ".join(map(repr, [xlo, ylo, zlo])) + '"')
        head.append('pbc="' + " ".join("T" if p else "F" for p in snapshot.periodic) + ' F"')
    head.append("Properties=" + ":".join(props))
    if snapshot.time is not None:
        head.append(f"Time={snapshot.time!r}")
    if snapshot.step is not None:
        head.append(f"Timestep={snapshot.step}")
    with open_write(path) as fh:
        fh.write(f"{n}\n{' '.join(head)}\n".encode("ascii"))
        fh.write(format_rows(cols, " "))


__all__ = ["read", "write"]
