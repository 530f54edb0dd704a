"""The VTU writer against the VTK XML layout decoded by hand and against meshio's reader."""
import base64
import io
import xml.etree.ElementTree as ET
import zlib

import meshio
import numpy as np
import pytest

import fem_strain
from fem_strain.io import _vtu_writer
from fem_strain.io._vtu_writer import BLOCK, write_unstructured_grid
from fem_strain.snapshot import Snapshot

_NUMPY = {"Float64": "<f8", "Float32": "<f4", "Int64": "<i8", "Int32": "<i4", "UInt8": "u1", "UInt64": "<u8"}


def _decode(text: str, dtype) -> np.ndarray:
    """VTK's compressed binary layout, from its specification: base64(UInt32 header) + base64(zlib blocks)."""
    text = text.strip()
    nblocks = int(np.frombuffer(base64.b64decode(text[:16])[:4], "<u4")[0])
    hlen = 4 * -(-4 * (3 + nblocks) // 3)  # base64 characters of the header
    header = np.frombuffer(base64.b64decode(text[:hlen]), "<u4")
    assert header[0] == nblocks and (nblocks == 0 or header[1] == BLOCK)
    payload = base64.b64decode(text[hlen:])
    out, pos = [], 0
    for k, size in enumerate(header[3:3 + nblocks]):
        block = zlib.decompress(payload[pos:pos + int(size)])
        assert len(block) == (header[2] if k == nblocks - 1 else header[1])  # VTK's last-block-size rule
        out.append(block)
        pos += int(size)
    assert pos == len(payload)
    return np.frombuffer(b"".join(out), dtype)


def _arrays(xml_text: str) -> dict:
    root = ET.fromstring(xml_text)
    assert root.get("header_type") == "UInt32" and root.get("compressor") == "vtkZLibDataCompressor"
    found = {}
    for parent in root.iter():
        for da in parent.findall("DataArray"):
            a = _decode(da.text, _NUMPY[da.get("type")])
            c = int(da.get("NumberOfComponents", "1"))
            found[(parent.tag, da.get("Name"))] = a.reshape(-1, c) if c > 1 else a
    return found


@pytest.mark.parametrize("n", [1, BLOCK // 8, BLOCK // 8 + 1, 3 * BLOCK // 8, 20_001])  # block edges: exact, +1
def test_layout_decodes_to_the_arrays(n):
    rng = np.random.default_rng(n)
    pts = rng.standard_normal((n, 3))
    pts[0, 0] = -0.0
    cells = np.arange(n).reshape(-1, 1)
    pd = {"E": rng.standard_normal((n, 9)), "k": rng.integers(-5, 5, n), "b": rng.random(n) > 0.5,
          "f32": rng.random(n).astype(np.float32), "big": rng.integers(0, 2**63, n, dtype=np.uint64)}
    buf = io.StringIO()
    write_unstructured_grid(buf, pts, "vertex", cells, pd, {"tag": np.arange(n, dtype=np.int32)},
                            field_data={"step": 12, "time": 0.1 + 0.2})
    a = _arrays(buf.getvalue())
    assert a[("Points", "Points")].tobytes() == pts.tobytes()  # bit-exact, -0.0 included
    np.testing.assert_array_equal(a[("Cells", "connectivity")], cells[:, 0])
    np.testing.assert_array_equal(a[("Cells", "offsets")], np.arange(1, n + 1))
    np.testing.assert_array_equal(a[("Cells", "types")], 1)
    for k, v in pd.items():
        np.testing.assert_array_equal(a[("PointData", k)], v.astype(np.uint8) if v.dtype == bool else v)
    np.testing.assert_array_equal(a[("CellData", "tag")], np.arange(n))
    assert a[("FieldData", "step")][0] == 12 and a[("FieldData", "time")][0] == 0.1 + 0.2


def test_threaded_and_serial_writes_are_byte_identical(monkeypatch):
    rng = np.random.default_rng(1)
    n = 50_000  # many blocks, so the threaded path runs
    args = (rng.standard_normal((n, 3)), "triangle", rng.integers(0, n, (2 * n, 3)), {"u": rng.random((n, 3))})
    threaded, serial = io.StringIO(), io.StringIO()
    monkeypatch.setattr(_vtu_writer, "_threads", lambda: 2)
    write_unstructured_grid(threaded, *args)
    monkeypatch.setattr(_vtu_writer, "_threads", lambda: 1)
    write_unstructured_grid(serial, *args)
    assert threaded.getvalue() == serial.getvalue()


def test_bad_shapes_and_dtypes_are_value_errors():
    pts = np.zeros((3, 3))
    cells = np.arange(3).reshape(-1, 1)
    with pytest.raises(ValueError, match="point data 'u': 2 rows for 3 points"):
        write_unstructured_grid(io.StringIO(), pts, "vertex", cells, {"u": np.zeros(2)})
    with pytest.raises(ValueError, match="complex128 has no VTK counterpart"):
        write_unstructured_grid(io.StringIO(), pts, "vertex", cells, {"u": np.zeros(3, complex)})
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        write_unstructured_grid(io.StringIO(), pts[:, :2], "vertex", cells)
    with pytest.raises(ValueError, match="cells"):
        write_unstructured_grid(io.StringIO(), pts, "quad", cells)


def test_result_vtu_reads_back_in_meshio_with_every_field(tmp_path):
    rng = np.random.default_rng(2)
    X = rng.uniform(0, 10, (400, 2))
    ref = Snapshot(X, attrs={"layer": (X[:, 1] > 5).astype(np.int64)})
    x = X + 0.05 * np.c_[X[:, 1], np.sin(X[:, 0])]
    r = fem_strain.compute_strain(ref, Snapshot(x), fields=["E", "E12", "J"])
    m = meshio.read(r.to_vtu(tmp_path / "r.vtu"))
    np.testing.assert_array_equal(m.points[:, :2], x)
    np.testing.assert_array_equal(m.cells[0].data, r.mesh.triangles)
    assert m.cells[0].type == "triangle"
    E3 = m.point_data["E"].reshape(-1, 3, 3)
    np.testing.assert_array_equal(E3[:, :2, :2], r["E"])
    np.testing.assert_array_equal(E3[:, 2, :], 0.0)
    np.testing.assert_array_equal(m.point_data["J"], r["J"])
    np.testing.assert_array_equal(m.point_data["layer"], ref.attrs["layer"])
    assert set(m.cell_data) >= {"E12", "J"}
    # the bytes the service sends are the file's bytes
    assert r.to_bytes("vtu") == (tmp_path / "r.vtu").read_bytes()
