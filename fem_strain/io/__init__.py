"""File-format registry for particle snapshots (meshio style).

Built-in formats (name: extensions):

* ``lammps-dump``: ``.dump .lammpstrj .atom .liggghts`` (+ ``.gz`` of each) — LAMMPS/LIGGGHTS text dumps;
* ``csv``: ``.csv .csv.gz`` — header row ``id,x,y[,radius,...]`` (aliases such as ``ID,X,Y,RAD``);
* ``table``: ``.txt .dat .table .tab`` (+ ``.gz``) — whitespace-separated, with a header line
  (Yade ``export.text``, PFC/FISH tables; ``#``-prefixed headers too);
* ``xyz``: ``.xyz .extxyz`` (+ ``.gz``) — (extended) XYZ as OVITO and ASE write it
  (``Properties=``, ``Lattice=``, ``pbc=``), multi-frame;
* ``npz``: ``.npz`` — NumPy archive, never unpickled;
* ``vtu``: ``.vtu .vtk`` — VTK via meshio.

``read_snapshot`` dispatches on the (case-insensitive, longest matching) extension
or on an explicit ``format=``; gzip-compressed input is detected from its magic
bytes and decompressed transparently for every format. ``register_format`` adds
formats at run time. Readers receive a binary stream and a display name for error
messages; writers receive the temporary path of an atomic write.

Multi-frame dumps: ``fem_strain.io.lammps_dump.write_frames(snapshots, path)``,
``append_frame(snapshot, fh)``, ``iter_frames(path)`` and ``count_frames(path)``.

Every error while reading is a ``ReadError`` (an ``InputError``) naming the file
(or ``<stream>``) and, for text formats, the line; raw numpy/meshio/zlib errors
are wrapped with the cause kept (``raise ... from``).

Reader signature: ``reader(stream: BinaryIO, source: str, frame: int, **options) -> Snapshot``;
``options`` are ``plane=`` and ``columns=`` when the caller gave them, and only for
readers whose signature accepts them (``plane=`` is otherwise applied to the
snapshot's ``z`` attribute generically).

A reader that also takes a ``limits`` keyword receives the call's :class:`ReadLimits` and checks them
as it reads (the built-in ones do); for the others only the decompression cap and a final particle
count apply. ``read_snapshot(..., limits=ReadLimits(max_decompressed_bytes=..., max_particles=...,
max_line_bytes=..., max_npz_members=...))`` bounds what one read may cost (see :mod:`.limits`);
exceeding one raises :class:`ReadLimitError` (a ``ReadError``) naming the limit.
Writer signature: ``writer(snapshot: Snapshot, path: pathlib.Path) -> None`` (the
path keeps the target's suffixes, e.g. ``.dump.gz``; text writers gzip when it
ends in ``.gz``).
"""
from __future__ import annotations

import gzip
import io as _io
import os
import zlib
from pathlib import Path

from .._atomic import atomic_path
from ..errors import InputError, ReadError, describe_exception
from ..snapshot import Snapshot
from .limits import DEFAULT_LIMITS, ReadLimitError, ReadLimits, check_particles

__all__ = ["register_format", "formats", "read_snapshot", "write_snapshot", "format_for", "format_extension",
           "parse_columns",
           "ReadLimits", "ReadLimitError"]

_FORMATS: dict[str, dict] = {}

#: Default largest decompressed size of compressed input, in bytes (``ReadLimits().max_decompressed_bytes``).
#: A constant: pass ``limits=ReadLimits(max_decompressed_bytes=...)`` to ``read_snapshot`` to lower it.
MAX_GUNZIP_BYTES = DEFAULT_LIMITS.max_decompressed_bytes

#: most frames a frame index may count (a larger |frame| is refused before any reading)
_MAX_FRAME_INDEX = 1 << 40


def register_format(name, extensions, reader, writer, description: str = "") -> None:
    """Register (or replace) a format.

    Parameters
    ----------
    name : str
        Format name used with ``format=``.
    extensions : iterable of str
        File-name endings, e.g. ``[".dump", ".dump.gz"]`` (case-insensitive).
    reader, writer : callable or None
        See the module docstring for their signatures; ``None`` if unsupported.
    description : str
        One line for ``formats()`` listings.
    """
    if not isinstance(name, str) or not name:
        raise InputError(f"format name must be a non-empty string, got {name!r}")
    if isinstance(extensions, str):
        extensions = [extensions]
    exts = []
    for ext in extensions:
        ext = str(ext).lower()
        if not ext.startswith("."):
            ext = "." + ext
        exts.append(ext)
    for other, spec in _FORMATS.items():
        clash = set(exts) & set(spec["extensions"])
        if other != name and clash:
            raise InputError(f"extension(s) {sorted(clash)} already belong to format {other!r}")
    _FORMATS[name] = {
        "name": name,
        "extensions": exts,
        "reader": reader,
        "writer": writer,
        "description": description,
    }


def formats() -> list[dict]:
    """Known formats as dicts ``{name, extensions, can_read, can_write, description}``."""
    return [
        {
            "name": s["name"],
            "extensions": list(s["extensions"]),
            "can_read": s["reader"] is not None,
            "can_write": s["writer"] is not None,
            "description": s["description"],
        }
        for s in _FORMATS.values()
    ]


def _known() -> str:
    return "; ".join(f"{s['name']} ({' '.join(s['extensions'])})" for s in _FORMATS.values())


def format_for(name_or_path=None, format: str | None = None) -> str:
    """The registered format name for an explicit ``format`` or a file name's extension."""
    if format is not None:
        if format not in _FORMATS:
            raise InputError(f"unknown format {format!r}; known formats: {_known()}")
        return format
    return _match_extension(name_or_path)[0]


def format_extension(name_or_path) -> str:
    """The ending of a file name that names its format, lower case (``"run/a.DUMP.gz"`` -> ``".dump.gz"``):
    the longest registered extension it ends with (InputError when none does). A frame's name
    in a series is the file name without it."""
    return _match_extension(name_or_path)[1]


def _match_extension(name_or_path) -> tuple[str, str]:
    if name_or_path is None:
        raise InputError(f"cannot tell the file format without a file name: pass format=; known formats: {_known()}")
    fname = os.path.basename(os.fspath(name_or_path)).lower()
    best, best_ext = None, ""
    for spec in _FORMATS.values():
        for ext in spec["extensions"]:
            if fname.endswith(ext) and len(ext) > len(best_ext):
                best, best_ext = spec["name"], ext
    if best is None:
        raise InputError(f"unknown file extension in {os.fspath(name_or_path)!r}; known formats: {_known()}")
    return best, best_ext


def _maybe_gunzip(stream, source: str, limits: ReadLimits = DEFAULT_LIMITS):
    """Wrap ``stream`` in a gzip decompressor when it starts with the gzip magic bytes."""
    if not stream.seekable():
        stream = _io.BytesIO(stream.read())
    start = stream.tell()
    magic = stream.read(2)
    stream.seek(start)
    if magic == b"\x1f\x8b":
        return _GzipStream(stream, source, limits.max_decompressed_bytes)
    return stream


class _GzipStream:
    """Minimal read-only gzip stream (``read(n)``) whose decompression errors become
    ReadError naming the file. Not seekable: formats that need seeking (npz) fail cleanly."""

    def __init__(self, raw, source, max_bytes: int | None):
        self._gz = gzip.GzipFile(fileobj=raw, mode="rb")
        self._source = source
        self._total = 0
        self._max = max_bytes
        self.name = source

    def read(self, n=-1):
        if self._max is not None:
            # never decompress more than one byte past the cap, whatever the caller asks for
            room = self._max + 1 - self._total
            n = room if n is None or n < 0 else min(n, room)
        try:
            data = self._gz.read(n)
        except (OSError, EOFError, zlib.error) as e:
            raise ReadError(f"{self._source}: corrupt gzip data ({e})") from e
        self._total += len(data)
        if self._max is not None and self._total > self._max:
            raise ReadLimitError(f"{self._source}: decompresses to more than {self._max} bytes "
                                 "(ReadLimits.max_decompressed_bytes)", "max_decompressed_bytes", self._max)
        return data

    def seekable(self):
        return False

    def close(self):
        self._gz.close()


def read_snapshot(path_or_file, format: str | None = None, frame: int = 0, *, plane: str | None = None,
                  columns=None, limits: ReadLimits | None = None) -> Snapshot:
    """Read one snapshot from a file path or a binary file-like object.

    Parameters
    ----------
    path_or_file : str, os.PathLike or binary file-like
        For file objects, ``format=`` is required unless the object has a
        ``name`` attribute with a known extension.
    format : str, optional
        A name from :func:`formats`; default from the extension.
    frame : int
        Frame of a multi-frame file (0-based; negative counts from the end).
    plane : {"xy", "xz", "yz"}, optional
        Project 3D positions on this plane on purpose (recorded as ``Snapshot.plane``).
        Without it, a file whose z coordinates vary by more than
        ``fem_strain.snapshot.PLANAR_TOLERANCE`` (0.1) of the mean radius (or mean
        spacing) is refused: it is 3D data, and flattening it silently gives wrong strain.
    columns : dict or str, optional
        Explicit column roles, ``{"x": "pos_x", "y": "pos_y", "radius": "RAD"}`` or
        ``"x=pos_x,y=pos_y,radius=RAD"`` (roles: ``fem_strain.io._columns.ROLES``);
        columns not mapped are recognised by their usual names, case-insensitively.
    limits : ReadLimits, optional
        Bounds on decompressed size, particles, line length and NPZ members
        (default ``ReadLimits()``: no particle limit, 64 GiB decompressed).

    Raises
    ------
    InputError
        Unknown format or extension; bad ``plane``/``columns``; 3D data without ``plane``.
    ReadError
        The file cannot be read; the message names the file, line and expectation.
    """
    if isinstance(frame, bool) or not isinstance(frame, int):
        try:
            frame = int(frame.__index__())
        except AttributeError:
            raise InputError(f"frame must be an integer, got {frame!r}") from None
    if abs(frame) > _MAX_FRAME_INDEX:
        raise InputError(f"frame {frame} is out of range (|frame| <= {_MAX_FRAME_INDEX})")
    options = _read_options(plane, columns)
    if limits is None:
        limits = DEFAULT_LIMITS
    elif not isinstance(limits, ReadLimits):
        raise InputError(f"limits must be a fem_strain.io.ReadLimits, got {type(limits).__name__}")
    if isinstance(path_or_file, (str, os.PathLike)):
        source = os.fspath(path_or_file)
        name = format_for(source, format)
        spec = _FORMATS[name]
        if spec["reader"] is None:
            raise InputError(f"format {name!r} cannot be read")
        try:
            fh = open(source, "rb")
        except OSError as e:
            raise ReadError(f"{source}: cannot open ({e.strerror or e})") from e
        with fh:
            return _read_stream(spec, fh, source, frame, options, limits)
    if not hasattr(path_or_file, "read"):
        raise InputError(f"expected a path or a binary file object, got {type(path_or_file).__name__}")
    fname = getattr(path_or_file, "name", None)
    fname = fname if isinstance(fname, (str, os.PathLike)) else None
    source = os.fspath(fname) if fname is not None else "<stream>"
    if format is None and fname is None:
        raise InputError(f"reading from a stream needs format=; known formats: {_known()}")
    name = format_for(fname, format)
    spec = _FORMATS[name]
    if spec["reader"] is None:
        raise InputError(f"format {name!r} cannot be read")
    return _read_stream(spec, path_or_file, source, frame, options, limits)


def parse_columns(columns):
    """Validate a ``columns=`` value: a dict role -> column name or ``"x=pos_x,y=pos_y,radius=RAD"``;
    returns the dict (None for None). InputError names unknown roles and the valid ones."""
    from ._columns import check_columns_option

    return check_columns_option(columns)


def _read_options(plane, columns) -> dict:
    check_columns_option = parse_columns

    if plane is not None and plane not in Snapshot.PLANES:
        raise InputError(f"plane: expected one of {', '.join(Snapshot.PLANES)} or None, got {plane!r}")
    options = {}
    if plane is not None:
        options["plane"] = plane
    columns = check_columns_option(columns)
    if columns:
        options["columns"] = columns
    return options


def _accepts(reader, name: str) -> bool:
    import inspect

    try:
        params = inspect.signature(reader).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def _read_stream(spec, stream, source, frame, options=None, limits: ReadLimits = DEFAULT_LIMITS) -> Snapshot:
    options = dict(options or {})
    reader = spec["reader"]
    if "columns" in options and not _accepts(reader, "columns"):
        raise InputError(f"format {spec['name']!r} has no column names to map: columns= applies to text tables "
                         "and dumps")
    project = None
    if "plane" in options and not _accepts(reader, "plane"):
        project = options.pop("plane")  # generic projection of the z attribute below
    if _accepts(reader, "limits"):
        options["limits"] = limits
    snap = _call_reader(spec, stream, source, frame, options, limits)
    if project is not None:
        from ._columns import project_snapshot

        snap = project_snapshot(snap, project, source)
    from ..snapshot import check_planar

    try:
        check_planar(snap, source)
    except ReadError:
        raise
    except InputError as e:  # readable, but 3D: a ReadError like every refusal of a file's content
        raise ReadError(str(e)) from None
    check_particles(snap.n_particles, limits, source)  # (readers that take limits stop before this)
    return snap


def _call_reader(spec, stream, source, frame, options, limits: ReadLimits) -> Snapshot:
    try:
        probe = stream.read(0)
    except Exception as e:  # closed file and friends
        raise ReadError(f"{source}: cannot read ({e})") from e
    if isinstance(probe, str):
        raise InputError(f"{source}: expected a binary file object (open it with 'rb'), got a text stream")
    stream = _maybe_gunzip(stream, source, limits)
    try:
        return spec["reader"](stream, source, frame, **options)
    except ReadError:
        raise
    except InputError as e:  # a Snapshot validation error on file data: say which file
        raise ReadError(f"{source}: {e}") from e
    except MemoryError as e:
        raise ReadError(f"{source}: not enough memory to read (corrupt sizes?)") from e
    except Exception as e:  # never let a raw parser error escape for malformed input
        raise ReadError(f"{source}: cannot read as {spec['name']} ({describe_exception(e)})") from e


def write_snapshot(snapshot: Snapshot, path, format: str | None = None) -> None:
    """Write ``snapshot`` to ``path`` atomically (temporary file, then rename).

    The format comes from ``format=`` or from the extension; a ``.gz`` ending
    gzips the text formats.
    """
    if not isinstance(snapshot, Snapshot):
        raise InputError(f"write_snapshot expects a Snapshot, got {type(snapshot).__name__}")
    if not isinstance(path, (str, os.PathLike)):
        raise InputError(f"write_snapshot needs a file path, got {type(path).__name__}")
    path = Path(path)
    name = format_for(path, format)
    spec = _FORMATS[name]
    if spec["writer"] is None:
        raise InputError(f"format {name!r} cannot be written")
    with atomic_path(path) as tmp:
        spec["writer"](snapshot, tmp)


def _register_builtins() -> None:
    from . import csv_format, lammps_dump, npz, table_format, vtu, xyz_format

    for mod in (lammps_dump, csv_format, table_format, xyz_format, npz, vtu):
        register_format(mod.NAME, mod.EXTENSIONS, mod.read, mod.write, mod.DESCRIPTION)


_register_builtins()
