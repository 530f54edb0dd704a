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

import binascii
import collections
import io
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


def _compressed_blocks(data: memoryview) -> list[bytes]:
    return [zlib.compress(data[i:i + BLOCK], LEVEL) for i in range(0, len(data), BLOCK)]


def _little_endian_bytes(arr: np.ndarray) -> memoryview:
    return memoryview(np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))).cast("B")


def _compress(arr: np.ndarray, pool) -> list:
    """Futures (or, without a pool, lists) of the zlib blocks of ``arr``, in runs of 32 blocks
    (one task per ~1 MiB keeps the overhead of futures small)."""
    data = _little_endian_bytes(arr)
    per = 32 * BLOCK
    runs = [data[i:i + per] for i in range(0, len(data), per)]
    if pool is None or len(runs) < 2:
        return [_Done(_compressed_blocks(r)) for r in runs]
    return [pool.submit(_compressed_blocks, r) for r in runs]


class _Done:
    def __init__(self, value):
        self._value = value

    def result(self):
        return self._value


def _encoded(n: int, runs: list) -> list[bytes]:
    """base64(header) and base64(zlib blocks) of ``n`` bytes whose blocks ``runs`` (futures) hold:
    the VTK compressed layout, as pieces (the blocks' base64 in one piece, its input joined once)."""
    blocks = [b for run in runs for b in run.result()]
    last = n - (len(blocks) - 1) * BLOCK if blocks else 0
    header = np.array([len(blocks), BLOCK, last] + [len(b) for b in blocks], dtype="<u4")
    return [binascii.b2a_base64(header.tobytes(), newline=False),
            binascii.b2a_base64(b"".join(blocks), newline=False)]


def _array_xml(name: str, arr: np.ndarray, extra: str = "") -> tuple[np.ndarray, bytes]:
    """(the array as written, its opening tag)."""
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8)  # VTK has no bool arrays
    vtk_type = _VTK_TYPES.get(np.dtype(arr.dtype).newbyteorder("="))
    if vtk_type is None:
        raise ValueError(f"array {name!r}: dtype {arr.dtype} has no VTK counterpart")
    if arr.ndim not in (1, 2):
        raise ValueError(f"array {name!r}: expected 1 or 2 dimensions, got shape {arr.shape}")
    comps = f' NumberOfComponents="{arr.shape[1]}"' if arr.ndim == 2 else ""
    return arr, (f'<DataArray type="{vtk_type}" Name={quoteattr(name)}{comps}{extra} format="binary">'
                 ).encode("ascii")


def write_unstructured_grid(fh, points, cell_type: str, connectivity, point_data=None, cell_data=None,
                            field_data=None) -> None:
    """Write one piece to ``fh``, a binary stream (``write(bytes)``: each array's base64 text
    is handed over as one piece, never gathered into one buffer) or a text stream.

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
    # what goes out, in order: bytes, or (array, opening tag) for a DataArray; every array's blocks
    # are queued for compression at once, so the pool compresses the next arrays while this thread
    # base64-encodes and writes the previous ones
    items = [b'<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="1.0" '
             b'byte_order="LittleEndian" header_type="UInt32" compressor="vtkZLibDataCompressor">\n'
             b"<UnstructuredGrid>\n"]
    if field_data:
        items.append(b"<FieldData>\n")
        for name, value in field_data.items():
            v = np.asarray([value])
            items.append(_array_xml(name, v.astype(np.float64 if v.dtype.kind == "f" else np.int64),
                                    ' NumberOfTuples="1"'))
        items.append(b"</FieldData>\n")
    items += [f'<Piece NumberOfPoints="{n}" NumberOfCells="{m}">\n<Points>\n'.encode(),
              _array_xml("Points", points), b"</Points>\n<Cells>\n",
              _array_xml("connectivity", conn.astype(np.int64, copy=False).reshape(-1)),
              _array_xml("offsets", np.arange(k, k * m + 1, k, dtype=np.int64)),
              _array_xml("types", np.full(m, CELL_TYPES[cell_type], dtype=np.uint8)), b"</Cells>\n"]
    for tag, data in (("PointData", point_data), ("CellData", cell_data)):
        if data:
            items.append(f"<{tag}>\n".encode())
            items += [_array_xml(name, np.asarray(arr)) for name, arr in data.items()]
            items.append(f"</{tag}>\n".encode())
    items.append(b"</Piece>\n</UnstructuredGrid>\n</VTKFile>\n")
    text = isinstance(fh, io.TextIOBase)
    write = (lambda b: fh.write(b.decode("ascii"))) if text else fh.write
    threads = _threads()
    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="fem-strain-vtu") if threads > 1 else None
    try:
        queued = collections.deque()  # (item, its compression runs or None), in output order
        ahead = 0  # bytes of the queued arrays not written yet (bounds the memory held by the lookahead)
        for k, item in enumerate(items):
            if isinstance(item, tuple):
                queued.append((item, _compress(item[0], pool)))
                ahead += item[0].nbytes
            else:
                queued.append((item, None))
            while queued and (ahead > _LOOKAHEAD or k == len(items) - 1):
                ahead -= _write_item(write, *queued.popleft())
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)


#: raw bytes of the arrays whose compression may be queued ahead of the one being written
_LOOKAHEAD = 32 << 20


def _write_item(write, item, runs) -> int:
    """Write one queued item; returns the raw bytes of its array (0 for plain text)."""
    if runs is None:
        write(item)
        return 0
    arr, tag = item
    head, data = _encoded(arr.nbytes, runs)
    write(tag)
    write(head)
    write(data)
    write(b"</DataArray>\n")
    return arr.nbytes
