"""Write a VTK XML UnstructuredGrid (``.vtu``): binary, zlib-compressed, blocks compressed on threads.

meshio's writer compresses every 32 KiB block at zlib's default level 6 in one
thread: 92 % of its time writing a 1e5-particle result (cProfile), and on arrays
shaped like that result (random floats, ids, triangles) level 6 was 2.5x slower
than level 1 for a compressed size of 0.61 against 0.62 of the raw bytes
(``benchmarks/vtu_write_speed.py`` compares the two writers). Here blocks are compressed at level 1 and, because
``zlib.compress`` releases the GIL, on as many threads as numba is allowed to
use (``numba.get_num_threads()``: a Dask worker with one thread stays serial).

The file is the layout meshio and VTK write: ``header_type="UInt32"`` (the
header counts 32 KiB blocks, so arrays up to 128 TiB), ``vtkZLibDataCompressor``,
each array inline as base64 of the block header followed by base64 of the
compressed blocks; ParaView, VTK and meshio read it. Field data (``step``, ``time``) are written as one-value arrays.
"""
from __future__ import annotations

import base64
import zlib
from concurrent.futures import ThreadPoolExecutor
from xml.sax.saxutils import quoteattr

import numpy as np

BLOCK = 32768  # VTK's default block size
LEVEL = 1
CELL_TYPES = {"vertex": 1, "triangle": 5}
_VTK_TYPES = {
    np.dtype("float64"): "Float64", np.dtype("float32"): "Float32",
    np.dtype("int64"): "Int64", np.dtype("int32"): "Int32", np.dtype("int16"): "Int16",
    np.dtype("int8"): "Int8", np.dtype("uint64"): "UInt64", np.dtype("uint32"): "UInt32",
    np.dtype("uint16"): "UInt16", np.dtype("uint8"): "UInt8",
}


def _threads() -> int:
    try:
        import numba
        return max(1, int(numba.get_num_threads()))
    except Exception:  # numba missing or not initialised: compress serially
        return 1


def _compressed_blocks(data: memoryview, pool) -> list[bytes]:
    chunks = [data[i:i + BLOCK] for i in range(0, len(data), BLOCK)]
    if pool is None or len(chunks) < 8:
        return [zlib.compress(c, LEVEL) for c in chunks]
    # contiguous runs of blocks per task: one task per ~1 MiB keeps the overhead of futures small
    per = 32
    runs = pool.map(lambda k: [zlib.compress(c, LEVEL) for c in chunks[k:k + per]], range(0, len(chunks), per))
    return [b for run in runs for b in run]


def _encode(arr: np.ndarray, pool) -> str:
    """base64(header) + base64(zlib blocks) of ``arr`` as little-endian bytes, the VTK compressed layout."""
    data = memoryview(np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))).cast("B")
    n = len(data)
    blocks = _compressed_blocks(data, pool)
    last = n - (len(blocks) - 1) * BLOCK if blocks else 0
    header = np.array([len(blocks), BLOCK, last] + [len(b) for b in blocks], dtype="<u4")
    return base64.b64encode(header.tobytes()).decode() + base64.b64encode(b"".join(blocks)).decode()


def _array_xml(name: str, arr: np.ndarray, pool, extra: str = "") -> str:
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8)  # VTK has no bool arrays
    vtk_type = _VTK_TYPES.get(np.dtype(arr.dtype).newbyteorder("="))
    if vtk_type is None:
        raise ValueError(f"array {name!r}: dtype {arr.dtype} has no VTK counterpart")
    if arr.ndim not in (1, 2):
        raise ValueError(f"array {name!r}: expected 1 or 2 dimensions, got shape {arr.shape}")
    comps = f' NumberOfComponents="{arr.shape[1]}"' if arr.ndim == 2 else ""
    return (f'<DataArray type="{vtk_type}" Name={quoteattr(name)}{comps}{extra} format="binary">'
            f"{_encode(arr, pool)}</DataArray>\n")


def write_unstructured_grid(fh, points, cell_type: str, connectivity, point_data=None, cell_data=None,
                            field_data=None) -> None:
    """Write one piece to the text stream ``fh``.

    points (N, 3) float; connectivity (M, k) int for ``cell_type`` (``"vertex"``
    or ``"triangle"``); point_data {name: (N,) or (N, c)}; cell_data {name: (M,) or
    (M, c)}; field_data {name: scalar}. Raises ValueError on shapes that disagree.
    """
    points = np.asarray(points, dtype=np.float64)
    conn = np.asarray(connectivity)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if cell_type not in CELL_TYPES or conn.ndim != 2:
        raise ValueError(f"cells: expected a (M, k) array of {sorted(CELL_TYPES)}, got {cell_type!r} {conn.shape}")
    n, m, k = points.shape[0], conn.shape[0], conn.shape[1]
    for what, data, count in (("point", point_data or {}, n), ("cell", cell_data or {}, m)):
        for name, arr in data.items():
            if np.shape(arr)[:1] != (count,):
                raise ValueError(f"{what} data {name!r}: {np.shape(arr)[0]} rows for {count} {what}s")
    threads = _threads()
    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="fem-strain-vtu") if threads > 1 else None
    try:
        fh.write('<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="1.0" '
                 'byte_order="LittleEndian" header_type="UInt32" compressor="vtkZLibDataCompressor">\n'
                 "<UnstructuredGrid>\n")
        if field_data:
            fh.write("<FieldData>\n")
            for name, value in field_data.items():
                v = np.asarray([value])
                v = v.astype(np.float64 if v.dtype.kind == "f" else np.int64)
                fh.write(_array_xml(name, v, pool, ' NumberOfTuples="1"'))
            fh.write("</FieldData>\n")
        fh.write(f'<Piece NumberOfPoints="{n}" NumberOfCells="{m}">\n<Points>\n')
        fh.write(_array_xml("Points", points, pool))
        fh.write("</Points>\n<Cells>\n")
        fh.write(_array_xml("connectivity", conn.astype(np.int64, copy=False).reshape(-1), pool))
        fh.write(_array_xml("offsets", np.arange(k, k * m + 1, k, dtype=np.int64), pool))
        fh.write(_array_xml("types", np.full(m, CELL_TYPES[cell_type], dtype=np.uint8), pool))
        fh.write("</Cells>\n")
        for tag, data in (("PointData", point_data), ("CellData", cell_data)):
            if data:
                fh.write(f"<{tag}>\n")
                for name, arr in data.items():
                    fh.write(_array_xml(name, np.asarray(arr), pool))
                fh.write(f"</{tag}>\n")
        fh.write("</Piece>\n</UnstructuredGrid>\n</VTKFile>\n")
    finally:
        if pool is not None:
            pool.shutdown()
