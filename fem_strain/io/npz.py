"""NumPy ``.npz`` snapshots.

Keys read: ``positions`` ``(N, 2)`` (or ``x`` and ``y`` ``(N,)``), optional ``ids``
(or ``id``), ``radius``, ``step``, ``time``, ``box`` ``(2, 2)``, ``periodic`` ``(2,)``
bool, ``tilt`` (scalar), ``plane`` (a string: ``xy``/``xz``/``yz``); every other numeric
``(N,)`` array becomes an attribute (other shapes and string arrays are skipped).
Archives are always opened with ``allow_pickle=False``: user data is never
unpickled, and an object array is a ReadError.
"""
from __future__ import annotations

import logging

import numpy as np

from ..errors import ReadError
from ..snapshot import Snapshot
from ._text import AttrNames

NAME = "npz"
EXTENSIONS = [".npz"]
DESCRIPTION = "NumPy archive: positions (N,2) or x,y; ids, radius, step, time, box; other (N,) arrays as attributes"

log = logging.getLogger(__name__)

_KNOWN = {"positions", "x", "y", "ids", "id", "radius", "step", "time", "box", "periodic", "tilt", "plane"}


def read(stream, source: str, frame: int = 0) -> Snapshot:
    """Read a snapshot from an open binary ``.npz`` stream (``source`` names it in errors)."""
    if frame not in (0, -1):
        raise ReadError(f"{source}: frame {frame} requested, but an npz file holds 1 frame")
    try:
        data = np.load(stream, allow_pickle=False)
    except ValueError as e:
        raise ReadError(f"{source}: not a readable npz archive ({e})") from e
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ReadError(f"{source}: expected an npz archive (zip of arrays), got a single .npy array")
    with data:
        arrays = {}
        for key in data.files:
            try:
                arrays[key] = data[key]
            except ValueError as e:  # object arrays need pickle, which is refused
                raise ReadError(f"{source}: array {key!r} cannot be loaded safely ({e})") from e
    return _snapshot(arrays, source)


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
