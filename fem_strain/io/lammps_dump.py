"""LAMMPS / LIGGGHTS text dumps (``dump custom``, ``dump atom``), plain or gzipped.

Reading
-------
A frame is::

    ITEM: TIMESTEP            (optional; -> step)
    100
    ITEM: TIME                (optional, dump_modify time yes; -> time)
    0.25
    ITEM: NUMBER OF ATOMS
    4
    ITEM: BOX BOUNDS [xy xz yz] pp pp pp     (optional; 3 lines; -> box)
    xlo_bound xhi_bound [xy]
    ylo_bound yhi_bound [xz]
    zlo_bound zhi_bound [yz]
    ITEM: ATOMS id type x y z ...
    <NUMBER OF ATOMS lines>

Other ``ITEM:`` sections before ``ITEM: ATOMS`` (``UNITS``...) are skipped.
Columns may come in any order:

* positions from ``xu yu``, else ``xsu ysu``, else ``x y``, else scaled ``xs ys``
  (unscaled with the box, tilt included); the z of the chosen family is kept as
  the attribute ``z`` when it is not constant, other position columns are dropped;
  ``columns={"x": "c_pos[1]", ...}`` renames columns first;
* ``id`` -> ids (default ``arange(N)``; parsed as float64 like every column, so ids
  of 2**53 or more are refused); ``radius`` -> radius, else ``diameter / 2``;
* every other column -> a numeric attribute; names are sanitised to identifiers
  (``c_foo[1]`` -> ``c_foo_1``); known integer columns (``type``, ``ix``,
  ``mol``, ``layer``...) with integral values become int64, the rest float64.

Boundary styles: an axis written ``pp`` is periodic (``Snapshot.periodic``;
``ff``, ``ss``, ``fm``... are not); image flags ``ix iy`` stay attributes and are
used by :mod:`fem_strain.periodic`; unwrapped ``xu yu`` (preferred over ``x y``
when both are present) are wrapped into a periodic cell and given image flags, so
that every periodic snapshot has the same form.

3D: ``z`` is kept as the attribute ``z`` when it varies; ``read_snapshot`` refuses
z spreads above 0.1 of the mean radius unless ``plane="xy"|"xz"|"yz"`` projects on
purpose (see :mod:`fem_strain.io._columns`).

Triclinic boxes: ``box`` holds the cell's extents ``xlo xhi ylo yhi`` (the
bounding-box expansion LAMMPS writes for tilted cells is removed) and
``Snapshot.tilt`` the xy tilt factor (also used to unscale ``xs ys``). The "general triclinic" ``BOX BOUNDS abc origin`` layout (LAMMPS >= 2023,
and what OVITO's exporter writes) is read too; for a cell not aligned with x/y,
``box`` is the bounding box of the in-plane parallelogram.

Duplicated column names (LIGGGHTS examples write ``id type type x y z ...``): the
duplicates are accepted and merged when they hold identical values in that frame;
if they differ, which one is meant is ambiguous and the reader raises ReadError.

``frame=k`` selects the k-th frame (0-based; negative counts from the end). Frames
before it are skipped without parsing their numbers.

Writing
-------
One frame: ``ITEM: TIMESTEP`` (step or 0), ``ITEM: TIME`` if set, the number of
atoms, ``ITEM: BOX BOUNDS`` with the snapshot's real boundary styles (``pp`` on its
periodic axes, ``ff`` on the others, z ``pp`` as LAMMPS's 2D convention wants:
``ff ff pp`` for a walled 2D box) and its box (or the particles' bounding box
padded by the largest radius); a tilted cell as LAMMPS writes it
(``BOX BOUNDS xy xz yz ...``, bounding box of the parallelogram and the tilt);
z spans the particles' z (attribute ``z``, else 0) plus the largest radius; then
``ITEM: ATOMS id type x y z [radius] <attrs...>`` with type from ``attrs["type"]``
or 1. Integers are written as integers, floats as the shortest text that
round-trips exactly, so a write/read cycle is bit-exact. :func:`write_frames` and
:func:`append_frame` write multi-frame files.
"""
from __future__ import annotations

import logging
from collections import deque
from pathlib import Path

import numpy as np

from .._atomic import atomic_path
from ..errors import InputError, ReadError
from ..snapshot import Snapshot
from ._columns import check_columns_option, planar_snapshot
from ._fastdump import parse_columns
from ._text import INT_COLUMNS, LineReader, check_ids, column_values, format_rows, open_write, show, AttrNames
from .limits import DEFAULT_LIMITS, ReadLimits, check_particles

NAME = "lammps-dump"
_BASE = [".dump", ".lammpstrj", ".atom", ".liggghts"]
EXTENSIONS = _BASE + [e + ".gz" for e in _BASE]
DESCRIPTION = "LAMMPS/LIGGGHTS text dump (dump custom/atom), multi-frame, gzip"

log = logging.getLogger(__name__)

# Unwrapped coordinates first: they resolve periodic images exactly.
_POSITION_FAMILIES = [("xu", "yu"), ("xsu", "ysu"), ("x", "y"), ("xs", "ys")]
_POSITION_COLUMNS = {a + s for a in "xyz" for s in ("", "u", "s", "su")}
# Old LAMMPS dumps wrote "ITEM: ATOMS" with no names: id type xs ys zs [ix iy iz].
_OLD_COLUMNS = {5: ["id", "type", "xs", "ys", "zs"], 8: ["id", "type", "xs", "ys", "zs", "ix", "iy", "iz"]}


class _Frame:
    """Header of one frame plus the raw bytes of its atom block (parsed on demand)."""

    __slots__ = ("step", "time", "natoms", "natoms_line", "bounds", "cell", "periodic3", "columns", "atoms_line",
                 "block")


def _parse_int(text: bytes, lr: LineReader, what: str) -> int:
    t = text.strip()
    try:
        return int(t)
    except ValueError:
        try:
            v = float(t)  # some writers print "1e+06"
        except ValueError:
            v = None
        if v is not None and np.isfinite(v) and v == int(v):
            return int(v)
        raise lr.error(f"expected an integer ({what}), got {show(text)}") from None


def _read_header(lr: LineReader) -> _Frame | None:
    """Parse one frame header up to and including ``ITEM: ATOMS``; None at end of file."""
    line = lr.readline()
    while line is not None and not line.strip():
        line = lr.readline()
    if line is None:
        return None
    f = _Frame()
    f.step = f.time = f.natoms = f.bounds = f.cell = None
    f.periodic3 = (False, False, False)
    f.natoms_line = None
    while True:
        if line is None:
            raise lr.error("unexpected end of file: expected 'ITEM: ATOMS ...' and the atom lines", lr.lineno + 1)
        s = line.strip()
        if not s.startswith(b"ITEM:"):
            if f.natoms is not None:
                raise lr.error(f"expected an 'ITEM: ...' line; the 'ITEM: ATOMS <columns>' header must "
                               f"precede the atom lines, got {show(line)}")
            hint = ""
            if lr.lineno > 1:
                hint = " (more atom lines than NUMBER OF ATOMS in the previous frame?)"
            raise lr.error(f"expected an 'ITEM: ...' line (e.g. 'ITEM: TIMESTEP'), got {show(line)}{hint}")
        try:
            item = s[5:].decode("ascii").strip()
        except UnicodeDecodeError:
            raise lr.error(f"expected an 'ITEM: ...' line, got {show(line)}") from None
        key = item.upper()
        if key == "TIMESTEP":
            f.step = _parse_int(_value_line(lr, "the timestep"), lr, "timestep")
        elif key == "TIME":
            t = _value_line(lr, "the time")
            try:
                f.time = float(t)
            except ValueError:
                raise lr.error(f"expected a number (time), got {show(t)}") from None
        elif key == "NUMBER OF ATOMS":
            f.natoms = _parse_int(_value_line(lr, "the number of atoms"), lr, "number of atoms")
            f.natoms_line = lr.lineno
            if f.natoms < 0:
                raise lr.error(f"number of atoms must be >= 0, got {f.natoms}")
        elif key.startswith("BOX BOUNDS"):
            _read_box(item, lr, f)
        elif key.startswith("ATOMS"):
            f.columns = item[5:].split()
            f.atoms_line = lr.lineno
            if f.natoms is None:
                raise lr.error("'ITEM: ATOMS' before 'ITEM: NUMBER OF ATOMS'")
            return f
        else:
            # Unknown section (UNITS, ...): skip its lines up to the next ITEM.
            while True:
                nxt = lr.readline()
                if nxt is None or nxt.lstrip().startswith(b"ITEM:"):
                    break
            line = nxt
            continue
        line = lr.readline()


def _value_line(lr: LineReader, what: str) -> bytes:
    line = lr.readline()
    if line is None:
        raise lr.error(f"unexpected end of file: expected {what}", lr.lineno + 1)
    return line


def _read_box(item: str, lr: LineReader, f: _Frame) -> None:
    """Parse the 3 box lines into the cell origin and edge vectors ``f.cell = (o, a, b, c)``."""
    tags = item.split()[2:]
    general = "abc" in tags or "origin" in tags
    flags = [t for t in tags if t not in ("xy", "xz", "yz", "abc", "origin")]
    if len(flags) == 3:
        # LAMMPS boundary styles per axis: "pp" periodic, f/s/m (fixed, shrink-wrapped) otherwise
        f.periodic3 = tuple(t.lower() == "pp" for t in flags)
    triclinic = "xy" in tags
    want = 4 if general else (3 if triclinic else 2)
    expect = ("{0}x {0}y {0}z origin{1}" if general else
              ("{1}lo {1}hi tilt" if triclinic else "{1}lo {1}hi"))
    rows = []
    for vec, axis in zip("abc", "xyz"):
        line = _value_line(lr, f"the {axis} box bounds")
        try:
            vals = [float(t) for t in line.split()]
        except ValueError:
            vals = None
        if vals is None or len(vals) != want or not np.isfinite(vals).all():
            raise lr.error(f"expected {want} numbers ({expect.format(vec, axis)}), got {show(line)}")
        rows.append(vals)
    if general:
        # LAMMPS >= 2023 "general triclinic" (also what OVITO writes): edge vectors + origin.
        o = np.array([r[3] for r in rows])
        a, b, c = (np.array(r[:3]) for r in rows)
    else:
        xy, xz, yz = (rows[0][2], rows[1][2], rows[2][2]) if triclinic else (0.0, 0.0, 0.0)
        # Restricted triclinic: LAMMPS writes the bounding box of the tilted cell; undo that.
        xlo = rows[0][0] - min(0.0, xy, xz, xy + xz)
        xhi = rows[0][1] - max(0.0, xy, xz, xy + xz)
        ylo = rows[1][0] - min(0.0, yz)
        yhi = rows[1][1] - max(0.0, yz)
        zlo, zhi = rows[2][:2]
        o = np.array([xlo, ylo, zlo])
        a, b, c = np.array([xhi - xlo, 0, 0]), np.array([xy, yhi - ylo, 0]), np.array([xz, yz, zhi - zlo])
    f.cell = (o, a, b, c)
    if a[1] == 0 and a[2] == 0 and b[2] == 0:
        # Cell edges a along x, b in the xy plane: the box is the cell's extent in x and y.
        f.bounds = np.array([[o[0], o[0] + a[0]], [o[1], o[1] + b[1]]])
    else:
        corners = o[:2] + np.array([[0, 0], a[:2], b[:2], a[:2] + b[:2]])
        f.bounds = np.column_stack([corners.min(axis=0), corners.max(axis=0)])
    if (f.bounds[:, 0] > f.bounds[:, 1]).any():
        raise lr.error(f"box bounds have lo > hi: {f.bounds.tolist()}")


def _read_frame(lr: LineReader, keep: bool, scan: bool = True, limits: ReadLimits = DEFAULT_LIMITS) -> _Frame | None:
    """Header and atom block of the next frame (block bytes kept only if ``keep``).

    ``scan`` looks for an ``ITEM:`` line inside the block (NUMBER OF ATOMS too large);
    a frame that is parsed anyway can skip it, the parser's diagnosis finds it.
    A frame declaring more atoms than ``limits.max_particles`` is refused from its
    header, before its block is read.
    """
    f = _read_header(lr)
    if f is None:
        return None
    check_particles(f.natoms, limits, lr.source, f", line {f.natoms_line} (NUMBER OF ATOMS)")
    # the frame to parse is mapped, not copied (LineReader.map_lines); the others are scanned as bytes
    block, got = lr.map_lines(f.natoms) if keep and not scan else lr.read_lines(f.natoms)
    if got < f.natoms:
        raise lr.error(
            f"file ends after {got} of the {f.natoms} atom lines announced by NUMBER OF ATOMS "
            f"(line {f.natoms_line}); truncated file?", lr.lineno + 1)
    if scan and b"ITEM:" in block:
        k = block[: block.index(b"ITEM:")].count(b"\n")
        raise lr.error(
            f"found an 'ITEM:' line inside the atom block: NUMBER OF ATOMS ({f.natoms}, line "
            f"{f.natoms_line}) is larger than the {k} atom line(s) present", f.atoms_line + 1 + k)
    f.block = block if keep else None
    return f


def _snapshot(f: _Frame, lr: LineReader, plane=None, columns=None) -> Snapshot:
    """Parse the atom block of ``f`` into a Snapshot."""
    names = list(f.columns)
    n = f.natoms
    if not names:
        head = f.block[:1 << 16]
        first = (head.tobytes() if isinstance(head, np.ndarray) else head).split(b"\n", 1)[0].split()
        names = _OLD_COLUMNS.get(len(first))
        if names is None:
            raise lr.error("'ITEM: ATOMS' names no columns and the layout is not the old "
                           "'id type xs ys zs [ix iy iz]'", f.atoms_line)
    what = " ".join(names)
    parsed = parse_columns(f.block, n, _kept_columns(names, columns), lr, f.atoms_line + 1, what)

    cols: dict[str, np.ndarray] = {}
    for name, col in zip(names, parsed):
        if name in cols:
            if not np.array_equal(cols[name], col, equal_nan=True):
                raise lr.error(f"column {name!r} appears more than once with different values; "
                               "cannot tell which one is meant", f.atoms_line)
            continue
        cols[name] = col

    return snapshot_from_columns(cols, f, lr, what, plane=plane, columns=columns)


# columns the Snapshot does not hold as parsed (converted to int64, stacked into positions, halved)
_CONVERTED = INT_COLUMNS | _POSITION_COLUMNS | {"diameter"}


def _kept_columns(names, columns) -> np.ndarray:
    """Which parsed columns the Snapshot keeps as they are (radius, float attributes): they are
    parsed into one table, the converted ones into another that is freed after conversion."""
    drop = set(_CONVERTED)
    if columns:
        try:
            mapping = check_columns_option(columns)
        except InputError:
            mapping = {}  # reported by _rename, after the block is known to parse
        for role, col in mapping.items():
            (drop.add if role in _CONVERTED else drop.discard)(col)
    return np.array([name not in drop for name in names], dtype=bool)


def snapshot_from_columns(cols: dict, f: _Frame, lr: LineReader, what: str, *, plane=None, columns=None) -> Snapshot:
    """Column semantics of a parsed atom block ``{name: (N,) float64}``: positions (unwrapped,
    scaled or plain), box, periodic flags, ids, radius, attributes. Separate from the
    number parsing so that any parser can feed it."""
    if columns:
        cols = _rename(cols, columns, lr, f)
    fam = next((p for p in _POSITION_FAMILIES if p[0] in cols and p[1] in cols), None)
    if fam is None:
        raise lr.error(f"no position columns (need x y, xu yu, xs ys or xsu ysu); columns are: {what}",
                       f.atoms_line)
    zname = {"x": "z", "xu": "zu", "xs": "zs", "xsu": "zsu"}[fam[0]]
    if fam[0].startswith("xs"):
        if f.bounds is None:
            raise lr.error("scaled coordinates (xs ys) need an 'ITEM: BOX BOUNDS' section", f.atoms_line)
        sz = cols.get(zname, 0.0)
        o, a, b, c = f.cell
        sx, sy = cols[fam[0]], cols[fam[1]]
        # r = origin + xs a + ys b + zs c (orthogonal, tilted and general cells alike)
        x = o[0] + sx * a[0] + sy * b[0] + sz * c[0]
        y = o[1] + sx * a[1] + sy * b[1] + sz * c[1]
        z = (o[2] + sx * a[2] + sy * b[2] + sz * c[2]) if zname in cols else None
    else:
        x, y, z = cols[fam[0]], cols[fam[1]], cols.get(zname)
    ids = check_ids(cols.get("id"), lr, f.atoms_line)
    if "radius" in cols:
        radius = cols["radius"]
    elif "diameter" in cols:
        radius = cols["diameter"] / 2.0
    else:
        radius = None
    used = {"id", "radius", "diameter" if radius is not None and "radius" not in cols else "radius"}
    attrs, name_of = {}, AttrNames()
    images = {}
    for name, col in cols.items():
        if name in used or name in _POSITION_COLUMNS:
            continue
        if name in ("ix", "iy", "iz"):
            images[name] = column_values(name, col)
            continue
        attrs[name_of(name)] = column_values(name, col)
    try:
        return planar_snapshot((x, y, z), ids=ids, radius=radius, attrs=attrs, step=f.step, time=f.time,
                               plane=plane, cell3=f.cell, periodic3=f.periodic3,
                               unwrapped=fam[0] in ("xu", "xsu"), images=images, source=lr.source,
                               copy=False)  # the columns were parsed for this snapshot alone
    except ReadError:
        raise
    except InputError as e:
        raise ReadError(f"{lr.source}, frame at line {f.atoms_line}: {e}") from e


def _rename(cols: dict, columns, lr: LineReader, f: _Frame) -> dict:
    """Apply a ``columns={"x": "c_pos[1]", ...}`` mapping to the dump's column names."""
    mapping = check_columns_option(columns)
    out = dict(cols)
    for role, col in mapping.items():
        if col not in cols:
            raise lr.error(f"columns maps {role!r} to {col!r}, but the dump has no such column; "
                           f"available columns: {', '.join(cols)}", f.atoms_line)
        out.pop(role, None)  # the mapped column replaces a column of that name
        out[role] = out.pop(col) if col in out else cols[col]
    return out


def read(stream, source: str, frame: int = 0, *, plane=None, columns=None,
         limits: ReadLimits = DEFAULT_LIMITS) -> Snapshot:
    """Read frame ``frame`` of a dump from an open binary stream (``source`` names it in errors).

    ``plane``: ``"xy"``/``"xz"``/``"yz"`` projects 3D positions on that plane on purpose;
    ``columns``: ``{role: column}`` renames columns (e.g. ``{"x": "c_pos[1]"}``);
    ``limits``: a frame declaring more atoms than ``limits.max_particles`` is refused from its header."""
    lr = LineReader(stream, source, limits.max_line_bytes)
    if frame >= 0:
        k = 0
        while True:
            f = _read_frame(lr, keep=(k == frame), scan=(k != frame), limits=limits)
            if f is None:
                raise ReadError(_count_message(source, frame, k))
            if k == frame:
                snap = _parse_frame(f, lr, plane, columns)  # first, so that a bad block is reported at its own line
                _check_next(lr, f)
                return snap
            k += 1
    # Negative frame: keep the last |frame| frames' raw blocks while scanning.
    last = deque(maxlen=-frame)
    k = 0
    while True:
        f = _read_frame(lr, keep=True, limits=limits)
        if f is None:
            break
        last.append(f)
        k += 1
    if len(last) < -frame:
        raise ReadError(_count_message(source, frame, k))
    return _snapshot(last[0], lr, plane, columns)


def _check_next(lr: LineReader, f: _Frame) -> None:
    """After a frame's atom block only a new frame or the end of the file may follow."""
    line = lr.readline()
    while line is not None and not line.strip():
        line = lr.readline()
    if line is not None and not line.lstrip().startswith(b"ITEM:"):
        raise lr.error(f"expected an 'ITEM: ...' line or the end of the file after {f.natoms} atom lines, "
                       f"got {show(line)} (more atom lines than NUMBER OF ATOMS, line {f.natoms_line}?)")


def _count_message(source, frame, k):
    if k == 0:
        return f"{source}, line 1: no frame found (expected 'ITEM: TIMESTEP' / 'ITEM: NUMBER OF ATOMS' / 'ITEM: ATOMS')"
    return f"{source}: frame {frame} requested, but the file holds {k} frame(s) (valid: 0..{k - 1} or -{k}..-1)"


def iter_frames(path_or_file, *, plane=None, columns=None):
    """Yield every frame of a dump as a Snapshot (one frame in memory at a time)."""
    from . import _maybe_gunzip

    own = isinstance(path_or_file, (str, Path))
    fh = open(path_or_file, "rb") if own else path_or_file
    source = str(path_or_file) if own else (getattr(fh, "name", None) or "<stream>")
    try:
        lr = LineReader(_maybe_gunzip(fh, source), source)
        while True:
            f = _read_frame(lr, keep=True)
            if f is None:
                return
            yield _snapshot(f, lr, plane, columns)
    finally:
        if own:
            fh.close()


def frame_index(path) -> list[tuple[int, int]]:
    """``(byte offset, line number before it)`` of every frame of a dump file, from one
    pass over the headers (atom blocks are skipped, not parsed). For gzip files the
    offsets are into the decompressed stream (not seekable: read those by ``frame=``)."""
    from . import _maybe_gunzip

    source = str(path)
    out = []
    with open(path, "rb") as fh:
        lr = LineReader(_maybe_gunzip(fh, source), source)
        while True:
            start, lineno = lr.tell(), lr.lineno
            if _read_frame(lr, keep=False) is None:
                return out
            out.append((start, lineno))


def read_frame_at(path, offset: int, lineno: int = 0, *, plane=None, columns=None) -> Snapshot:
    """The frame of an uncompressed dump that starts at byte ``offset`` (from
    :func:`frame_index`); ``lineno`` keeps error messages' line numbers right."""
    source = str(path)
    try:
        fh = open(path, "rb")
    except OSError as e:
        raise ReadError(f"{source}: cannot open ({e.strerror or e})") from e
    with fh:
        fh.seek(offset)
        lr = LineReader(fh, source)
        lr.lineno = lineno
        f = _read_frame(lr, keep=True, scan=False)
        if f is None:
            raise ReadError(f"{source}: no frame at byte {offset} (line {lineno + 1}); the file changed?")
        snap = _parse_frame(f, lr, plane, columns)
        _check_next(lr, f)
        return snap


def _parse_frame(f: _Frame, lr: LineReader, plane, columns) -> Snapshot:
    """:func:`_snapshot` of a frame whose block may be mapped: the map's lease ends as soon as
    the block is parsed (a writer waiting for it goes on), and the block is dropped."""
    try:
        return _snapshot(f, lr, plane, columns)
    finally:
        f.block = None
        lr.release_map()


def count_frames(path_or_file) -> int:
    """Number of frames in a dump (headers are parsed, atom blocks only counted)."""
    from . import _maybe_gunzip

    own = isinstance(path_or_file, (str, Path))
    fh = open(path_or_file, "rb") if own else path_or_file
    source = str(path_or_file) if own else (getattr(fh, "name", None) or "<stream>")
    try:
        lr = LineReader(_maybe_gunzip(fh, source), source)
        k = 0
        while _read_frame(lr, keep=False) is not None:
            k += 1
        return k
    finally:
        if own:
            fh.close()


# ---------------------------------------------------------------- writing
def _frame_bytes(s: Snapshot) -> bytes:
    n = s.n_particles
    if s.box is not None:
        box = s.box
    elif n:
        pad = float(s.radius.max()) if s.radius is not None else 0.0
        lo, hi = s.positions.min(axis=0), s.positions.max(axis=0)
        pad = max(pad, 1e-6 * float((hi - lo).max()), 1e-12 * float(np.abs(s.positions).max()), 1e-300)
        box = np.column_stack([lo - pad, hi + pad])
    else:
        box = np.array([[-0.5, 0.5], [-0.5, 0.5]])
    typ = s.attrs.get("type")
    if typ is None:
        typ = np.ones(n, dtype=np.int64)
    z = s.attrs.get("z")
    if z is None or s.plane not in (None, "xy"):
        z = np.zeros(n, dtype=np.int64)
    names = ["id", "type", "x", "y", "z"]
    cols = [s.ids, typ, s.positions[:, 0], s.positions[:, 1], z]
    if s.radius is not None:
        names.append("radius")
        cols.append(s.radius)
    for k, v in s.attrs.items():
        if k not in ("type", "z"):
            names.append(k)
            cols.append(v)
    head = [b"ITEM: TIMESTEP", str(0 if s.step is None else s.step).encode()]
    if s.time is not None:
        head += [b"ITEM: TIME", repr(float(s.time)).encode()]
    head += [b"ITEM: NUMBER OF ATOMS", str(n).encode()]
    head += _box_lines(s, box, z)
    head += [("ITEM: ATOMS " + " ".join(names)).encode()]
    return b"\n".join(head) + b"\n" + format_rows(cols, " ")


def _box_lines(s: Snapshot, box: np.ndarray, z: np.ndarray) -> list[bytes]:
    """``ITEM: BOX BOUNDS`` with the real boundary styles: ``pp`` on periodic axes, ``ff``
    (fixed) otherwise, and z periodic as LAMMPS requires of a 2D box; a tilted cell as
    LAMMPS writes it (``xy xz yz`` and the bounding box of the parallelogram)."""
    flags = " ".join("pp" if p else "ff" for p in s.periodic) + " pp"
    # z extent: the particles' own thickness (2D disks of one diameter), around their z
    r = float(s.radius.max()) if s.radius is not None and s.radius.size else 0.5
    zlo = float(np.min(z)) - r if z.size else -r
    zhi = float(np.max(z)) + r if z.size else r
    (xlo, xhi), (ylo, yhi) = box.tolist()
    if s.tilt != 0.0:
        t = float(s.tilt)
        return [f"ITEM: BOX BOUNDS xy xz yz {flags}".encode(),
                f"{xlo + min(0.0, t)!r} {xhi + max(0.0, t)!r} {t!r}".encode(),
                f"{ylo!r} {yhi!r} 0.0".encode(), f"{zlo!r} {zhi!r} 0.0".encode()]
    return [f"ITEM: BOX BOUNDS {flags}".encode(), f"{xlo!r} {xhi!r}".encode(), f"{ylo!r} {yhi!r}".encode(),
            f"{zlo!r} {zhi!r}".encode()]


def append_frame(snapshot: Snapshot, fh) -> None:
    """Write one frame of ``snapshot`` to an open binary handle (for streaming multi-frame dumps)."""
    fh.write(_frame_bytes(snapshot))


def write(snapshot: Snapshot, path) -> None:
    """Write a one-frame dump to ``path`` (the registry's atomic temp path; ``.gz`` gzips)."""
    with open_write(path) as fh:
        append_frame(snapshot, fh)


def write_frames(snapshots, path) -> None:
    """Write several snapshots as consecutive frames of one dump, atomically (``.gz`` gzips)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open_write(tmp) as fh:
            for s in snapshots:
                if not isinstance(s, Snapshot):
                    raise InputError(f"write_frames expects Snapshots, got {type(s).__name__}")
                append_frame(s, fh)
