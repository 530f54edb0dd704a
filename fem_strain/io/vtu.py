"""VTK snapshots via meshio: XML unstructured grid (``.vtu``) and legacy ``.vtk``.

Reading: points ``(N, 3)`` or ``(N, 2)`` -> positions (a varying z is kept as the
attribute ``z``: 3D data are refused unless ``plane=`` projects them); point data
``id``/``ids`` -> ids, ``radius`` -> radius, every other ``(N,)`` (or ``(N, 1)``)
numeric array -> an attribute; ``(N, k)`` arrays (vectors, tensors) are skipped
silently. Field data ``step``/``time`` are read back when present (files from
other tools, and our own ``.vtu``); legacy ``.vtk`` files written here keep neither
step, time nor box (meshio 5.3 writes no field data there).

Safety: meshio parses XML with ElementTree, so documents with a ``<!DOCTYPE`` or
``<!ENTITY`` declaration are refused before meshio sees them (no entity expansion);
that byte filter is only sound on UTF-8, so XML in any other encoding (UTF-16...)
is refused too. Compressed arrays (``vtkZLibDataCompressor``,
``vtkLZMADataCompressor``; inline, appended base64 or appended raw) are checked
before meshio decompresses them: their block headers' declared sizes against
``ReadLimits.max_decompressed_bytes``, and every block is decompressed once with
a bounded output to prove it does not expand beyond what its header declares.
meshio needs a file name: stream contents go through a temporary file that is
always removed.

Writing: points with z from the attribute ``z`` (else 0), one ``vertex`` cell per particle (so ParaView draws
them), point data ``id`` (int64), ``radius`` and the attributes (bool as uint8); ``.vtu`` also keeps ``step`` and
``time`` as field data. ``.vtu`` is written binary with zlib compression (exact) by :mod:`._vtu_writer`,
``.vtk`` by meshio.
An empty snapshot (N = 0) is refused with InputError: meshio cannot read it back.
"""
from __future__ import annotations

import base64
import binascii
import contextlib
import logging
import lzma
import os
import re
import tempfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import InputError, ReadError, describe_exception
from ..snapshot import Snapshot
from ._text import AttrNames
from .limits import DEFAULT_LIMITS, ReadLimitError, ReadLimits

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


def read(stream, source: str, frame: int = 0, *, limits: ReadLimits = DEFAULT_LIMITS) -> Snapshot:
    """Read a snapshot from an open binary ``.vtu``/``.vtk`` stream."""
    import meshio

    if frame not in (0, -1):
        raise ReadError(f"{source}: frame {frame} requested, but a VTK file holds 1 frame")
    data = stream.read()
    fmt = _sniff(data, source)
    if fmt == "vtu":
        _check_utf8(data, source)
        if _UNSAFE_XML.search(data):
            raise ReadError(f"{source}: XML with a DOCTYPE/ENTITY declaration is refused (entity expansion risk)")
        _check_compressed(data, source, limits)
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
            raise ReadError(f"{source}: cannot read as {fmt.upper()} ({describe_exception(e)}); "
                            "not a VTK unstructured grid meshio can read") from e
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    return _snapshot(mesh, source)


_BOMS = (b"\xff\xfe", b"\xfe\xff", b"\x00\x00\xfe\xff", b"\xff\xfe\x00\x00")
_XML_DECL = re.compile(rb"^(?:\xef\xbb\xbf)?\s*<\?xml[^>]*?encoding\s*=\s*[\"']([A-Za-z0-9._-]+)[\"']")


def _check_utf8(data: bytes, source: str) -> None:
    """Refuse XML that is not UTF-8 (or ASCII): the byte-level DOCTYPE filter cannot see into UTF-16."""
    head = data[:4096]
    m = _XML_DECL.match(head)
    declared = m.group(1).decode("ascii").lower() if m else None
    if head.startswith(_BOMS) or b"\x00" in head.split(b"<AppendedData", 1)[0] or (
            declared is not None and declared not in ("utf-8", "utf8", "us-ascii", "ascii")):
        raise ReadError(f"{source}: XML is not UTF-8 encoded{f' (declares {declared})' if declared else ''}; "
                        "only UTF-8 VTU files are read (re-save it from ParaView or meshio)")


_ROOT = re.compile(rb"<VTKFile\b([^>]*)>")
_INLINE = re.compile(rb"<DataArray\b([^>]*)>([^<]*)</DataArray>")
_APPENDED_ARRAY = re.compile(rb"<DataArray\b([^>]*\bformat\s*=\s*[\"']appended[\"'][^>]*)>")
_APPENDED = re.compile(rb"<AppendedData\b([^>]*)>\s*_")
_HEADER_TYPES = {"UInt32": np.uint32, "UInt64": np.uint64, "Int32": np.int32, "Int64": np.int64}


def _attr(attrs: bytes, name: str):
    m = re.search(rb"\b" + name.encode() + rb"\s*=\s*[\"']([^\"']*)[\"']", attrs)
    return m.group(1).decode("ascii", "replace") if m else None


def _b64(text: bytes, source: str) -> bytes:
    try:
        return base64.b64decode(text)
    except (binascii.Error, ValueError) as e:
        raise ReadError(f"{source}: compressed data array is not valid base64 ({e})") from None


def _check_compressed(data: bytes, source: str, limits: ReadLimits) -> None:
    """Bound what meshio will decompress (see the module docstring); cheap for uncompressed files."""
    root = _ROOT.search(data[:65536])
    compressor = _attr(root.group(1), "compressor") if root else None
    if compressor is None:
        return
    codec = {"vtkZLibDataCompressor": "zlib", "vtkLZMADataCompressor": "lzma"}.get(compressor)
    if codec is None:
        raise ReadError(f"{source}: unsupported compressor {compressor!r} (zlib and lzma are read)")
    htype = _HEADER_TYPES.get(_attr(root.group(1), "header_type") or "UInt32")
    if htype is None:
        raise ReadError(f"{source}: unknown header_type {_attr(root.group(1), 'header_type')!r}")
    order = "<" if (_attr(root.group(1), "byte_order") or "LittleEndian") == "LittleEndian" else ">"
    hdt = np.dtype(htype).newbyteorder(order)
    arrays = []  # (name, header bytes + compressed blocks as one bytes object)
    for m in _INLINE.finditer(data):
        if (_attr(m.group(1), "format") or "ascii") == "binary":
            arrays.append((_attr(m.group(1), "Name"), m.group(2), "base64-inline"))
    app = _APPENDED.search(data)
    if app is not None:
        encoding = _attr(app.group(1), "encoding") or "raw"
        start = app.end()
        end = data.rfind(b"</AppendedData>")
        blob = data[start:end if end > start else len(data)]
        for m in _APPENDED_ARRAY.finditer(data, 0, app.start()):
            try:
                offset = int(_attr(m.group(1), "offset") or "0")
            except ValueError:
                raise ReadError(f"{source}: DataArray offset is not an integer: {_attr(m.group(1), 'offset')!r}") from None
            arrays.append((_attr(m.group(1), "Name"), blob[offset:], "base64-appended" if encoding == "base64" else "raw"))
    cap = limits.max_decompressed_bytes
    parsed, total = [], 0
    for name, raw, kind in arrays:
        nblocks, block, last, sizes, payload = _blocks(raw, kind, hdt, source, name)
        declared = 0 if nblocks == 0 else block * (nblocks - 1) + (last or block)
        total += declared
        if cap is not None and total > cap:
            raise ReadLimitError(f"{source}: compressed array {name!r} declares {declared} bytes uncompressed; the file "
                                 f"would decompress to more than the limit of {cap} bytes "
                                 "(ReadLimits.max_decompressed_bytes)", "max_decompressed_bytes", cap, total)
        parsed.append((name, nblocks, block, last, sizes, payload))
    for name, nblocks, block, last, sizes, payload in parsed:
        pos = 0
        for k, size in enumerate(sizes):
            want = last if (k == nblocks - 1 and last) else block
            _bounded_decompress(payload[pos:pos + size], codec, want, source, name, k)
            pos += size


def _blocks(raw: bytes, kind: str, hdt, source, name):
    """(nblocks, block size, last block size, compressed sizes, compressed payload) of one array."""
    item = hdt.itemsize
    try:
        if kind == "raw":
            nblocks = int(np.frombuffer(raw[:item], hdt)[0])
            head = raw[:(3 + nblocks) * item]
            payload_start = len(head)
        else:
            # VTK encodes the header and the blocks as two separate base64 strings
            text = raw.strip() if kind == "base64-inline" else raw  # as meshio slices it
            nblocks = int(np.frombuffer(_b64(text[:_chars(item)], source)[:item], hdt)[0])
            hchars = _chars((3 + nblocks) * item)
            head = _b64(text[:hchars], source)[:(3 + nblocks) * item]
            payload_start = hchars
    except (IndexError, ValueError):
        raise ReadError(f"{source}: compressed array {name!r} has a truncated block header") from None
    if nblocks < 0 or len(head) < (3 + nblocks) * item:
        raise ReadError(f"{source}: compressed array {name!r} has a truncated block header ({nblocks} blocks)")
    h = np.frombuffer(head, hdt).astype(np.int64)
    block, last, sizes = int(h[1]), int(h[2]), h[3:]
    if block < 0 or last < 0 or (sizes < 0).any():
        raise ReadError(f"{source}: compressed array {name!r} has negative sizes in its block header")
    need = int(sizes.sum())
    if kind == "raw":
        payload = raw[payload_start:payload_start + need]
    else:
        payload = _b64(text[payload_start:payload_start + _chars(need)], source)[:need]
    if len(payload) < need:
        raise ReadError(f"{source}: compressed array {name!r} is truncated ({len(payload)} of {need} bytes)")
    return nblocks, block, last, sizes.tolist(), payload


def _chars(nbytes: int) -> int:
    return -(-nbytes // 3) * 4


def _bounded_decompress(chunk: bytes, codec: str, declared: int, source, name, k) -> None:
    d = zlib.decompressobj() if codec == "zlib" else lzma.LZMADecompressor()
    try:
        out = d.decompress(chunk, declared + 1)
    except (zlib.error, lzma.LZMAError) as e:
        raise ReadError(f"{source}: compressed array {name!r}, block {k}: corrupt {codec} data ({e})") from None
    if len(out) > declared:
        raise ReadLimitError(f"{source}: compressed array {name!r}, block {k} expands beyond the {declared} bytes its "
                             "header declares (a decompression bomb?)", "max_decompressed_bytes", declared)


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
    """Write ``snapshot`` to ``path``: ``.vtu`` by :mod:`._vtu_writer`, legacy ``.vtk`` by meshio."""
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
    vertices = np.arange(n, dtype=np.int64).reshape(-1, 1)
    if Path(path).name.lower().endswith(".vtk"):
        import meshio

        meshio.Mesh(points, [("vertex", vertices)], point_data=point_data).write(path, file_format="vtk")
        return
    from ._vtu_writer import write_unstructured_grid

    field_data = {k: v for k, v in (("step", snapshot.step), ("time", snapshot.time)) if v is not None}
    with open(path, "wb") as fh:
        write_unstructured_grid(fh, points, "vertex", vertices, point_data, field_data=field_data)
