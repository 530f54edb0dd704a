"""NumPy ``.npz`` snapshots.

Keys read: ``positions`` ``(N, 2)`` (or ``x`` and ``y`` ``(N,)``), optional ``ids``
(or ``id``), ``radius``, ``step``, ``time``, ``box`` ``(2, 2)``, ``periodic`` ``(2,)``
bool, ``tilt`` (scalar), ``plane`` (a string: ``xy``/``xz``/``yz``); every other numeric
``(N,)`` array becomes an attribute (other shapes and string arrays are skipped).
Arrays are always read with ``allow_pickle=False``: user data is never
unpickled, and an object array is a ReadError. Hostile archives are judged
from their zip directory and ``.npy`` headers before anything is decompressed
(member count, declared sizes, see :class:`~fem_strain.io.ReadLimits`).
"""
from __future__ import annotations

import io
import logging
import zipfile
import zlib

import numpy as np

from ..errors import ReadError
from ..snapshot import Snapshot
from ._text import AttrNames
from .limits import DEFAULT_LIMITS, ReadLimitError, ReadLimits, check_particles

NAME = "npz"
EXTENSIONS = [".npz"]
DESCRIPTION = "NumPy archive: positions (N,2) or x,y; ids, radius, step, time, box; other (N,) arrays as attributes"

log = logging.getLogger(__name__)

_KNOWN = {"positions", "x", "y", "ids", "id", "radius", "step", "time", "box", "periodic", "tilt", "plane"}


def read(stream, source: str, frame: int = 0, *, limits: ReadLimits = DEFAULT_LIMITS) -> Snapshot:
    """Read a snapshot from an open binary ``.npz`` stream (``source`` names it in errors).

    Nothing is decompressed before every member's declared size and the total
    are checked against ``limits``; only the arrays a snapshot uses are loaded
    (known keys, and ``(N,)`` numeric arrays as attributes), the others are
    judged from their ``.npy`` headers alone."""
    if frame not in (0, -1):
        raise ReadError(f"{source}: frame {frame} requested, but an npz file holds 1 frame")
    head = stream.read(6)
    if head.startswith(b"\x93NUMPY"):
        raise ReadError(f"{source}: expected an npz archive (zip of arrays), got a single .npy array")
    if stream.seekable():
        stream.seek(-len(head), 1)
    else:
        stream = io.BytesIO(head + stream.read())
    try:
        archive = zipfile.ZipFile(stream)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise ReadError(f"{source}: not an NPZ archive (a zip of .npy arrays): {e}") from None
    with archive:
        members = _members(archive, source, limits)
        headers = {key: _header(archive, info, source) for key, info in members.items()}
        n = _particle_count(headers, source)
        if n is not None:
            check_particles(n, limits, source)
        arrays = {key: _load(archive, members[key], headers[key], key, source)
                  for key, (shape, dtype) in headers.items() if key in _KNOWN or (shape == (n,) and dtype.kind in "biuf")}
    for key, (shape, dtype) in headers.items():
        if key not in arrays:
            log.debug("%s: skipping array %r of shape %s dtype %s", source, key, shape, dtype)
    return _snapshot(arrays, source)


def _members(archive, source, limits) -> dict:
    """``{array name: ZipInfo}`` after checking the member count and declared sizes."""
    infos = [i for i in archive.infolist() if not i.is_dir()]
    if limits.max_npz_members is not None and len(infos) > limits.max_npz_members:
        raise ReadLimitError(f"{source}: NPZ archive has {len(infos)} members, more than the limit of "
                             f"{limits.max_npz_members} (ReadLimits.max_npz_members)",
                             "max_npz_members", limits.max_npz_members, len(infos))
    total = sum(i.file_size for i in infos)
    cap = limits.max_decompressed_bytes
    if cap is not None and total > cap:
        big = max(infos, key=lambda i: i.file_size)
        raise ReadLimitError(f"{source}: NPZ members declare {total} bytes uncompressed (largest {big.filename!r}: "
                             f"{big.file_size}), more than the limit of {cap} (ReadLimits.max_decompressed_bytes)",
                             "max_decompressed_bytes", cap, total)
    out = {}
    for info in infos:
        key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
        if key in out:
            raise ReadError(f"{source}: NPZ archive holds array {key!r} twice")
        out[key] = info
    return out


def _header(archive, info, source):
    """(shape, dtype) from a member's ``.npy`` header, checked against its declared size."""
    try:
        with archive.open(info) as fp:
            version = np.lib.format.read_magic(fp)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
            header_len = fp.tell()
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, NotImplementedError, zlib.error) as e:
        raise ReadError(f"{source}: member {info.filename!r} is not a .npy array ({e})") from None
    if dtype.hasobject:
        raise ReadError(f"{source}: array {info.filename[:-4]!r} holds Python objects (dtype {dtype}); "
                        "only numeric arrays are read (object arrays would need unpickling, which is refused)")
    nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if nbytes > info.file_size - header_len:
        raise ReadError(f"{source}: array {info.filename[:-4]!r} declares shape {shape} ({nbytes} bytes) but its "
                        f"member holds {info.file_size - header_len} bytes of data; corrupt archive")
    return tuple(shape), dtype


def _particle_count(headers, source):
    if "positions" in headers:
        shape = headers["positions"][0]
        return shape[0] if len(shape) >= 1 else None
    if "x" in headers:
        shape = headers["x"][0]
        return shape[0] if len(shape) == 1 else None
    return None


def _load(archive, info, header, key, source):
    try:
        with archive.open(info) as fp:
            return np.lib.format.read_array(fp, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise ReadError(f"{source}: array {key!r} cannot be read ({e})") from None


def _snapshot(a: dict, source: str) -> Snapshot:
    if "positions" in a:
        pos = a["positions"]
        if pos.ndim != 2 or pos.shape[1:] != (2,):
            raise ReadError(f"{source}: 'positions' must have shape (N, 2), got {pos.shape}")
    elif "x" in a and "y" in a:
        x, y = a["x"], a["y"]
        if x.ndim != 1 or x.shape != y.shape:
            raise ReadError(f"{source}: 'x' and 'y' must be (N,) arrays of equal length, got {x.shape} and {y.shape}")
        pos = np.column_stack([x, y]) if x.size else np.empty((0, 2))
    else:
        raise ReadError(f"{source}: no 'positions' (or 'x' and 'y') array; keys: {sorted(a)}")
    _numeric(pos, "positions", source)
    n = pos.shape[0]
    ids = a.get("ids", a.get("id"))
    radius = a.get("radius")
    for key, arr in (("ids", ids), ("radius", radius)):
        if arr is not None:
            _numeric(arr, key, source)
    step = _scalar(a, "step", source)
    time = _scalar(a, "time", source)
    box = a.get("box")
    if box is not None:
        _numeric(box, "box", source)
    cell = {}
    if "periodic" in a:
        p = a["periodic"]
        if p.shape != (2,) or p.dtype.kind not in "biu":
            raise ReadError(f"{source}: 'periodic' must be 2 booleans (x, y), got shape {p.shape} dtype {p.dtype}")
        cell["periodic"] = tuple(bool(v) for v in p.tolist())
    tilt = _scalar(a, "tilt", source)
    if tilt is not None:
        cell["tilt"] = tilt
    if "plane" in a:
        pl = a["plane"]
        if pl.dtype.kind != "U" or pl.size != 1:
            raise ReadError(f"{source}: 'plane' must be one string (xy, xz or yz), got dtype {pl.dtype}")
        cell["plane"] = str(pl.reshape(()))
    attrs, name_of = {}, AttrNames()
    for key, arr in a.items():
        if key in _KNOWN:
            continue
        if arr.shape == (n,) and arr.dtype.kind in "biuf":
            attrs[name_of(key)] = arr
        else:
            log.debug("%s: skipping array %r of shape %s dtype %s", source, key, arr.shape, arr.dtype)
    return Snapshot(pos, ids=ids, radius=radius, attrs=attrs, step=step, time=time, box=box, **cell)


def _numeric(arr, key, source):
    if arr.dtype.kind not in "biuf":
        raise ReadError(f"{source}: array {key!r} must be numeric, got dtype {arr.dtype}")


def _scalar(a, key, source):
    if key not in a:
        return None
    v = a[key]
    if v.size != 1 or v.dtype.kind not in "biuf":
        raise ReadError(f"{source}: {key!r} must be a single number, got shape {v.shape} dtype {v.dtype}")
    return v.reshape(()).item()


def write(snapshot: Snapshot, path) -> None:
    """Write ``snapshot`` with ``np.savez`` (uncompressed) to ``path`` (the atomic temp path)."""
    arrays = {"positions": snapshot.positions, "ids": snapshot.ids}
    if snapshot.radius is not None:
        arrays["radius"] = snapshot.radius
    if snapshot.step is not None:
        arrays["step"] = np.int64(snapshot.step)
    if snapshot.time is not None:
        arrays["time"] = np.float64(snapshot.time)
    if snapshot.box is not None:
        arrays["box"] = snapshot.box
    if any(snapshot.periodic):
        arrays["periodic"] = np.array(snapshot.periodic)
    if snapshot.tilt != 0.0:
        arrays["tilt"] = np.float64(snapshot.tilt)
    if snapshot.plane is not None:
        arrays["plane"] = np.array(snapshot.plane)
    arrays.update(snapshot.attrs)
    with open(path, "wb") as fh:  # a handle, so numpy does not append ".npz" to the name
        np.savez(fh, **arrays)
