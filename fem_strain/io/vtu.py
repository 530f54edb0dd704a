"""VTK snapshots via meshio: XML unstructured grid (``.vtu``) and legacy ``.vtk``.

Reading: points ``(N, 3)`` or ``(N, 2)`` -> positions (a varying z is kept as the
attribute ``z``: 3D data are refused unless ``plane=`` projects them); point data
``id``/``ids`` -> ids, ``radius`` -> radius, every other ``(N,)`` (or ``(N, 1)``)
numeric array -> an attribute; ``(N, k)`` arrays (vectors, tensors) are skipped
silently. Field data ``step``/``time`` are read back when present (files from
other tools); meshio 5.3 writes no field data, so our VTK files keep neither
step, time nor box.

Safety: meshio parses XML with ElementTree, so documents with a ``<!DOCTYPE`` or
``<!ENTITY`` declaration are refused before meshio sees them (no entity expansion).
meshio needs a file name: stream contents go through a temporary file that is
always removed.

Writing: points with z from the attribute ``z`` (else 0), one ``vertex`` cell per particle (so ParaView draws
them), point data ``id`` (int64), ``radius`` and the attributes (bool as uint8). ``.vtu`` is written binary with zlib compression (exact).
An empty snapshot (N = 0) is refused with InputError: meshio cannot read it back.
"""
from __future__ import annotations

import contextlib
import logging
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError, ReadError
from ..snapshot import Snapshot
from ._text import AttrNames

NAME = "vtu"
EXTENSIONS = [".vtu", ".vtk"]
DESCRIPTION = "VTK unstructured grid (.vtu XML or legacy .vtk) via meshio; points + point data"

log = logging.getLogger(__name__)

_UNSAFE_XML = re.compile(rb"<!\s*(DOCTYPE|ENTITY)", re.IGNORECASE)


def _sniff(data: bytes, source: str) -> str:
    head = data[:256].lstrip()
    if head.startswith(b"# vtk DataFile"):
        return "vtk"
    if head.startswith(b"<") or head.startswith(b"\xef\xbb\xbf<"):
        return "vtu"
    low = source.lower()
    return "vtk" if low.endswith(".vtk") else "vtu"


def read(stream, source: str, frame: int = 0) -> Snapshot:
    """Read a snapshot from an open binary ``.vtu``/``.vtk`` stream."""
    import meshio

    if frame not in (0, -1):
        raise ReadError(f"{source}: frame {frame} requested, but a VTK file holds 1 frame")
    data = stream.read()
    fmt = _sniff(data, source)
    if fmt == "vtu" and _UNSAFE_XML.search(data):
        raise ReadError(f"{source}: XML with a DOCTYPE/ENTITY declaration is refused (entity expansion risk)")
    fd, tmp = tempfile.mkstemp(suffix="." + fmt)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        del data
        # The format modules' readers directly: meshio.read() prints and calls
        # sys.exit(1) when a reader fails, which must never happen inside a service.
        reader = meshio.vtk.read if fmt == "vtk" else meshio.vtu.read
        try:
            mesh = reader(tmp)
        except (Exception, SystemExit) as e:  # meshio raises many types on malformed input
            raise ReadError(f"{source}: cannot read as {fmt.upper()} ({type(e).__name__}: {e})") from e
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    return _snapshot(mesh, source)


def _snapshot(mesh, source: str) -> Snapshot:
    pts = np.asarray(mesh.points)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ReadError(f"{source}: points must have shape (N, 2) or (N, 3), got {pts.shape}")
    if pts.dtype.kind not in "biuf":
        raise ReadError(f"{source}: points must be numeric, got dtype {pts.dtype}")
    n = pts.shape[0]
    ids = radius = None
    attrs, name_of = {}, AttrNames()
    for key, arr in mesh.point_data.items():
        arr = np.asarray(arr)
        if arr.ndim == 2 and arr.shape[1] == 1:
            arr = arr[:, 0]
        if arr.shape != (n,) or arr.dtype.kind not in "biuf":
            log.debug("%s: skipping point data %r of shape %s", source, key, arr.shape)
            continue
        low = key.lower()
        if low in ("id", "ids") and ids is None:
            ids = arr
        elif low == "radius" and radius is None:
            radius = arr
        else:
            attrs[name_of(key)] = arr
    if pts.shape[1] == 3 and "z" not in attrs and n and np.ptp(pts[:, 2]) > 0:
        attrs["z"] = np.asarray(pts[:, 2], dtype=np.float64)  # 3D points: kept for the planarity check
    meta = {}
    for key in ("step", "time"):
        v = mesh.field_data.get(key)
        if v is not None:
            v = np.asarray(v)
            if v.size == 1 and v.dtype.kind in "iuf":
                meta[key] = v.reshape(()).item()
    return Snapshot(pts[:, :2], ids=ids, radius=radius, attrs=attrs, **meta)


def write(snapshot: Snapshot, path) -> None:
    """Write ``snapshot`` with meshio to ``path`` (format from its extension, default vtu)."""
    import meshio

    n = snapshot.n_particles
    if n == 0:
        # meshio writes such a file but cannot read it back; refuse rather than write garbage.
        raise InputError("VTK output needs at least one particle (meshio cannot read empty meshes)")
    points = np.zeros((n, 3))
    points[:, :2] = snapshot.positions
    if "z" in snapshot.attrs and snapshot.plane in (None, "xy"):
        points[:, 2] = snapshot.attrs["z"]
    point_data = {"id": snapshot.ids}
    if snapshot.radius is not None:
        point_data["radius"] = snapshot.radius
    for k, v in snapshot.attrs.items():
        point_data[k] = v.astype(np.uint8) if v.dtype == bool else v  # VTK has no bool arrays
    cells = [("vertex", np.arange(n, dtype=np.int64).reshape(-1, 1))]
    mesh = meshio.Mesh(points, cells, point_data=point_data)
    fmt = "vtk" if Path(path).name.lower().endswith(".vtk") else "vtu"
    mesh.write(path, file_format=fmt)
