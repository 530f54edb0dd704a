"""The hostile-input campaign (issue 10) as tests: what a request may *cost* is bounded before it is spent.

Small and fast: every bomb is built in memory and the limits are set low in the
test's settings, so each case is refused at the cost of its first bytes. The
slow-client, disconnect and wall-clock cases drive the ASGI app directly with a
scripted ``receive`` (what arrives when is controlled, not timed by luck); the
same scenarios on a real uvicorn server are in ``benchmarks/hostile_load.py``.
"""
from __future__ import annotations

import asyncio
import base64
import gzip
import io
import json
import logging
import os
import tempfile
import threading
import time
import zipfile
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings as hsettings, strategies as st

import fem_strain
from fem_strain import InputError, ReadError
from fem_strain.io import ReadLimitError, ReadLimits
from fem_strain.methods.budget import JobTooLarge, check_job
from service.app import create_app
from service.config import Settings

MIB = 1 << 20
RNG = np.random.default_rng(10)
GRID = np.stack(np.meshgrid(np.arange(8.0), np.arange(6.0)), -1).reshape(-1, 2) + RNG.uniform(-0.2, 0.2, (48, 2))


def _csv(P) -> bytes:
    return ("id,x,y\n" + "".join(f"{i},{x!r},{y!r}\n" for i, (x, y) in enumerate(P.tolist()))).encode()


REF = _csv(GRID)
CUR = _csv(GRID + 0.05 * GRID[:, ::-1])
SMALL = Settings(max_upload_bytes=4 * MIB, max_particles=5000, max_jobs=1, max_job_bytes=64 * MIB,
                 max_job_s=20.0, upload_idle_s=5.0)


@pytest.fixture(scope="module")
def service_settings():  # the shared `client` (tests/service/conftest.py) with these limits
    return SMALL


def _post(c, ref=REF, cur=CUR, names=("r.csv", "c.csv"), **data):
    return c.post("/v1/strain", files={"reference": (names[0], ref), "current": (names[1], cur)},
                  data={"fields": "J", **data})


def _read(data: bytes, fmt: str, **limits):
    return fem_strain.read_snapshot(io.BytesIO(data), format=fmt, limits=ReadLimits(**limits))


# ------------------------------------------------------------------ 1. decompression and parse bombs
def test_gzip_bomb_of_one_long_line_is_refused_without_tokenising():
    line = b"1," * (8 * MIB)  # 16 MiB of one line; gzip makes it ~16 KB
    bomb = gzip.compress(b"id,x,y\n" + line + b"\n")
    assert len(bomb) < 100_000
    t0 = time.perf_counter()
    with pytest.raises(ReadLimitError, match=r"line 2: line longer than 1048576 bytes") as e:
        _read(bomb, "csv")
    assert e.value.limit == "max_line_bytes"
    assert time.perf_counter() - t0 < 5  # (loose: refused from the bytes, not after 8 M tokens)


def test_header_line_longer_than_the_limit_is_refused_even_after_the_first_chunk():
    # a 2 MiB comment line after 8 MiB of short lines used to pass: the check saw only the first chunk
    text = b"id,x,y\n" + b"0,0,0\n" * (9 * MIB // 6) + b"#" + b"x" * (2 * MIB) + b"\n"
    with pytest.raises(ReadLimitError, match="line longer than"):
        _read(text, "csv")
    dump = b"ITEM: TIMESTEP\n" + b"1" * (2 * MIB) + b"\n"
    with pytest.raises(ReadLimitError, match="line 2: line longer than"):
        _read(dump, "lammps-dump")


class _CountingStream(io.BytesIO):
    def __init__(self, data):
        super().__init__(data)
        self.bytes_read = 0

    def read(self, n=-1):
        out = super().read(n)
        self.bytes_read += len(out)
        return out


def test_csv_reader_stops_as_soon_as_the_particle_limit_is_passed():
    rows = b"id,x,y\n" + b"0,0,0\n" * (4 * MIB)  # 24 MiB, 4 M rows
    stream = _CountingStream(rows)
    with pytest.raises(ReadLimitError, match="more than the limit of 1000 particles") as e:
        fem_strain.read_snapshot(stream, format="csv", limits=ReadLimits(max_particles=1000))
    assert e.value.limit == "max_particles"
    assert stream.bytes_read <= 9 * MIB  # one read chunk, not the whole file
    gz = gzip.compress(rows)  # 50 M rows in a 200 KB gzip was parsed to 3.4 GB before the limit refused it
    with pytest.raises(ReadLimitError):
        _read(gz, "csv", max_particles=1000)


def test_lammps_header_declaring_millions_of_atoms_is_refused_before_the_block():
    head = b"ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\n21000000\nITEM: ATOMS id x y\n"
    stream = _CountingStream(head + b"1 0 0\n" * (2 * MIB))
    with pytest.raises(ReadLimitError, match=r"line 4 \(NUMBER OF ATOMS\): 21000000 particles"):
        fem_strain.read_snapshot(stream, format="lammps-dump", limits=ReadLimits(max_particles=1_000_000))
    with pytest.raises(ReadLimitError):
        _read(gzip.compress(head + b"1 0 0\n" * 1000), "lammps-dump", max_particles=1_000_000)


def test_xyz_and_npz_particle_counts_are_refused_from_their_headers(monkeypatch):
    head = b"21000000\nLattice=\"1 0 0 0 1 0 0 0 1\" Properties=id:I:1:pos:R:2\n"
    stream = _CountingStream(head + b"1 0 0\n" * (2 * MIB))
    with pytest.raises(ReadLimitError, match=r"line 1 \(number of particles\): 21000000 particles") as e:
        fem_strain.read_snapshot(stream, format="xyz", limits=ReadLimits(max_particles=1_000_000))
    assert e.value.limit == "max_particles" and stream.bytes_read <= 9 * MIB  # not the whole block
    loaded = []
    real = np.lib.format.read_array
    monkeypatch.setattr(np.lib.format, "read_array", lambda fp, **kw: loaded.append(1) or real(fp, **kw))
    with pytest.raises(ReadLimitError, match="48 particles, more than the limit of 10"):
        _read(_npz(positions=GRID), "npz", max_particles=10)
    assert loaded == []  # refused from the member's declared shape, before loading it

def test_gzip_decompression_is_capped_per_call():
    data = gzip.compress(b"x,y\n" + b"0,0\n" * 200_000)
    with pytest.raises(ReadLimitError, match="decompresses to more than 100000 bytes"):
        _read(data, "csv", max_decompressed_bytes=100_000)
    assert len(_read(data, "csv")) == 200_000  # nothing left behind for the next call


def _npz(**members) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, arr in members.items():
            b = io.BytesIO()
            np.lib.format.write_array(b, np.asarray(arr), allow_pickle=False)
            z.writestr(name + ".npy", b.getvalue())
    return buf.getvalue()


def test_npz_member_sizes_are_checked_before_anything_is_loaded(monkeypatch):
    junk = np.zeros(4 * MIB)  # 32 MiB declared, deflates to ~32 KB, unused by the format
    data = _npz(positions=GRID, junk=junk)
    assert len(data) < 200_000
    loaded = []
    real = np.lib.format.read_array
    monkeypatch.setattr(np.lib.format, "read_array", lambda fp, **kw: loaded.append(1) or real(fp, **kw))
    with pytest.raises(ReadLimitError, match=r"declare \d+ bytes uncompressed \(largest 'junk.npy'") as e:
        _read(data, "npz", max_decompressed_bytes=8 * MIB)
    assert e.value.limit == "max_decompressed_bytes" and loaded == []
    # within the cap: only the members the format uses are loaded (junk has the wrong shape)
    s = _read(data, "npz")
    assert len(s) == len(GRID) and loaded == [1] and not s.attrs


def test_npz_with_many_members_is_refused_from_its_directory():
    data = _npz(positions=GRID, **{f"a{k}": np.zeros(1) for k in range(500)})
    t0 = time.perf_counter()
    with pytest.raises(ReadLimitError, match="501 members, more than the limit of 64"):
        _read(data, "npz")
    assert time.perf_counter() - t0 < 2


def test_npz_header_declaring_more_data_than_the_member_holds_is_refused():
    b = io.BytesIO()
    np.lib.format.write_array(b, np.zeros((4, 2)))
    header = b.getvalue().replace(b"'shape': (4, 2)", b"'shape': (9999999999, 2)")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("positions.npy", header)
    with pytest.raises(ReadError, match="declares shape .*9999999999.* corrupt archive"):
        _read(buf.getvalue(), "npz")


def test_pickle_is_never_suggested_not_an_npz_archive(client):
    evil = io.BytesIO()
    np.save(evil, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    import pickle

    for data in (pickle.dumps({"positions": [1, 2]}), b"garbage" * 10, evil.getvalue()):
        with pytest.raises(ReadError) as e:
            _read(data, "npz")
        assert "pickle" not in str(e.value).lower() or "refused" in str(e.value)
        r = _post(client, data, data, names=("r.npz", "c.npz"))
        assert r.status_code == 422 and "allow_pickle" not in r.text, r.text
    r = _post(client, pickle.dumps([1]), pickle.dumps([1]), names=("r.npz", "c.npz"))
    assert "not an NPZ archive" in r.json()["error"]["message"]


def _vtu(n=64) -> bytes:
    buf = io.BytesIO()
    buf.name = "x.vtu"
    P = RNG.random((n, 2))
    s = fem_strain.Snapshot(P, radius=np.full(n, 0.01))
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        fem_strain.write_snapshot(s, os.path.join(d, "a.vtu"))  # zlib-compressed binary (meshio)
        return open(os.path.join(d, "a.vtu"), "rb").read()


def test_vtu_compressed_blocks_are_bounded_before_meshio_decompresses_them():
    good = _vtu()
    assert len(_read(good, "vtu")) == 64
    with pytest.raises(ReadLimitError, match="compressed array 'Points' declares 1536 bytes"):
        _read(good, "vtu", max_decompressed_bytes=1000)
    # a block whose header declares 1536 bytes but which inflates to 16 MiB (a lying header)
    bomb = zlib.compress(b"\0" * (16 * MIB))
    header = base64.b64encode(np.array([1, 1536, 1536, len(bomb)], np.uint32).tobytes())
    start = good.index(b'Name="Points"')
    body0 = good.index(b">", start) + 1
    body1 = good.index(b"</DataArray>", body0)
    evil = good[:body0] + b"\n" + header + base64.b64encode(bomb) + b"\n" + good[body1:]
    with pytest.raises(ReadLimitError, match=r"'Points', block 0 expands beyond the 1536 bytes"):
        _read(evil, "vtu")


def test_vtu_appended_raw_compressed_arrays_are_checked_too():
    P = np.c_[RNG.random((10, 2)), np.zeros(10)]
    comp = zlib.compress(P.tobytes())
    head = np.array([1, P.nbytes, P.nbytes, len(comp)], np.uint32).tobytes()
    conn = np.arange(10, dtype=np.int64).tobytes()
    cconn = zlib.compress(conn)
    chead = np.array([1, len(conn), len(conn), len(cconn)], np.uint32).tobytes()
    offs = np.arange(1, 11, dtype=np.int64).tobytes()
    coffs = zlib.compress(offs)
    ohead = np.array([1, len(offs), len(offs), len(coffs)], np.uint32).tobytes()
    types = np.ones(10, np.uint8).tobytes()
    ctypes = zlib.compress(types)
    thead = np.array([1, len(types), len(types), len(ctypes)], np.uint32).tobytes()
    blobs = [head + comp, chead + cconn, ohead + coffs, thead + ctypes]
    o = np.cumsum([0] + [len(b) for b in blobs])

    def doc(blob0):
        bl = [blob0] + blobs[1:]
        oo = np.cumsum([0] + [len(b) for b in bl])
        xml = (f'<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian" '
               f'header_type="UInt32" compressor="vtkZLibDataCompressor">\n<UnstructuredGrid>\n'
               f'<Piece NumberOfPoints="10" NumberOfCells="10">\n<Points>\n<DataArray type="Float64" '
               f'NumberOfComponents="3" format="appended" offset="{oo[0]}"/>\n</Points>\n<Cells>\n'
               f'<DataArray type="Int64" Name="connectivity" format="appended" offset="{oo[1]}"/>\n'
               f'<DataArray type="Int64" Name="offsets" format="appended" offset="{oo[2]}"/>\n'
               f'<DataArray type="UInt8" Name="types" format="appended" offset="{oo[3]}"/>\n</Cells>\n'
               f'</Piece>\n</UnstructuredGrid>\n<AppendedData encoding="raw">\n_').encode()
        return xml + b"".join(bl) + b"\n</AppendedData>\n</VTKFile>\n"

    s = _read(doc(blobs[0]), "vtu")  # the ParaView default layout reads (raw appended, zlib)
    np.testing.assert_array_equal(s.positions, P[:, :2])
    assert o[-1] > 0
    bomb = zlib.compress(b"\0" * (8 * MIB))
    lying = np.array([1, P.nbytes, P.nbytes, len(bomb)], np.uint32).tobytes() + bomb
    with pytest.raises(ReadLimitError, match="expands beyond"):
        _read(doc(lying), "vtu")



def test_vtu_lzma_blocks_are_bounded_too():
    import lzma

    import meshio

    P = np.c_[RNG.random((64, 2)), np.zeros(64)]
    with tempfile.TemporaryDirectory() as d:
        meshio.write(os.path.join(d, "a.vtu"), meshio.Mesh(P, [("vertex", np.arange(64).reshape(-1, 1))]),
                     compression="lzma")
        good = open(os.path.join(d, "a.vtu"), "rb").read()
    assert b"vtkLZMADataCompressor" in good
    np.testing.assert_array_equal(_read(good, "vtu").positions, P[:, :2])
    with pytest.raises(ReadLimitError, match="compressed array 'Points' declares 1536 bytes"):
        _read(good, "vtu", max_decompressed_bytes=1000)
    bomb = lzma.compress(b"\0" * (16 * MIB))  # a block header declaring 1536 bytes that inflates to 16 MiB
    header = base64.b64encode(np.array([1, 1536, 1536, len(bomb)], np.uint32).tobytes())
    start = good.index(b'Name="Points"') if b'Name="Points"' in good else good.index(b"<Points>")
    body0 = good.index(b">", good.index(b"<DataArray", start)) + 1
    body1 = good.index(b"</DataArray>", body0)
    evil = good[:body0] + b"\n" + header + base64.b64encode(bomb) + b"\n" + good[body1:]
    with pytest.raises(ReadLimitError, match=r"block 0 expands beyond the 1536 bytes"):
        _read(evil, "vtu")

def test_vtu_in_utf16_is_refused():
    good = _vtu(8).decode("ascii")
    for data in (good.encode("utf-16"), good.encode("utf-16-le"),
                 good.replace('<?xml version="1.0"?>', '<?xml version="1.0" encoding="latin-1"?>').encode()):
        with pytest.raises(ReadError, match="not UTF-8"):
            _read(data, "vtu")


def test_service_builds_its_read_limits_per_request_from_its_settings(client):
    # 4 MiB upload limit -> at most 16 MiB decompressed; the gzip of 32 MiB is refused with 413
    bomb = gzip.compress(b"id,x,y\n" + b"0,0,0\n" * 10 + b"#" + b"\n#" * (16 * MIB))
    r = _post(client, bomb, CUR, names=("r.csv.gz", "c.csv"))
    assert r.status_code == 413, r.text
    e = r.json()["error"]
    assert e["code"] == "payload_too_large" and "decompress" in e["message"]
    assert e["detail"]["limit"] == 16 * MIB and "FEM_STRAIN_MAX_UPLOAD_MB" in e["message"]
    head = b"ITEM: NUMBER OF ATOMS\n21000000\nITEM: ATOMS id x y\n1 0 0\n"
    r = _post(client, gzip.compress(head), CUR, names=("r.dump.gz", "c.csv"))
    assert r.status_code == 413 and r.json()["error"]["code"] == "too_many_particles", r.text
    assert _post(client).status_code == 200  # and the next request is not affected


# ------------------------------------------------------------------ 2. option budgets
def test_grid_and_neighbour_options_beyond_the_job_budget_are_413_before_allocating(client):
    for opts, option in ((dict(method="fd", grid_shape="3000x3000"), "grid_shape"),
                         (dict(method="fd", grid_spacing="0.002"), "grid_spacing"),
                         (dict(method="fd", grid_shape="1500x1500", knn="kdtree", k="30"), "grid_shape")):
        t0 = time.perf_counter()
        r = _post(client, **opts)
        assert r.status_code == 413, (opts, r.text)
        e = r.json()["error"]
        assert e["code"] == "job_too_large" and e["detail"]["option"] == option
        assert "FEM_STRAIN_MAX_JOB_MB" in e["message"] and "which allows about" in e["message"]
        assert time.perf_counter() - t0 < 5  # refused from the estimate, not after the allocation


def test_lsq_k_and_cutoff_budgets_name_the_option():
    X = RNG.random((2000, 2)) * 45
    with pytest.raises(JobTooLarge, match=r"k=1999 needs about .* which allows k up to about") as e:
        check_job("lsq", X, max_bytes=32 * MIB, k=1999)
    assert e.value.option == "k"
    with pytest.raises(JobTooLarge, match="neighbour pairs") as e:
        check_job("lsq", X, max_pairs=10**6, cutoff=1e9)
    assert e.value.option == "cutoff" and e.value.kind == "pairs"
    assert check_job("lsq", X, max_bytes=32 * MIB, max_pairs=10**6).pairs < 10**6  # the defaults pass
    # the smoothing gauges of FEM and FD are neighbourhoods too (one least-squares fit per particle / node)
    for method in ("fem", "fd"):
        with pytest.raises(JobTooLarge, match=r"smoothing length up to about .* mean particle spacings") as e:
            check_job(method, X, max_pairs=10**6, smoothing_length=40.0)
        assert e.value.option == "smoothing_length"
        assert check_job(method, X, max_pairs=10**6, smoothing_factor=2.0).pairs < 10**6


def test_the_budget_estimate_is_an_upper_bound_of_the_measured_memory():
    """The estimate must not be optimistic: compare with the arrays the FD path really allocates."""
    X = RNG.random((400, 2)) * 20
    est = check_job("fd", X, grid_shape=(300, 300))
    r = fem_strain.compute_strain(X, X * 1.01, "fd", grid_shape=(300, 300), warn=False)
    grid_bytes = sum(np.asarray(v).nbytes for v in r.grid.values())
    assert est.bytes >= grid_bytes > 0


def test_huge_integer_option_is_422_not_500(client):
    r = _post(client, method="lsq", min_neighbours="99999999999999999999")
    assert r.status_code == 422 and "between" in r.json()["error"]["message"], r.text
    with pytest.raises(InputError, match="must be an integer between"):
        fem_strain.compute_strain(GRID, GRID, "lsq", min_neighbours=10**20)


_HOSTILE_VALUES = st.one_of(
    st.sampled_from(["99999999999999999999", "-99999999999999999999", "-1", "0", "1", "2", "1e308", "-1e308",
                     "1e-308", "nan", "inf", "-inf", "1.5", "abc", "", "3x3", "99999x99999", "2x0", "x",
                     "true", "None", "1" * 400, "kdtree", "cells", "l2", "0x10"]),
    st.integers(-10**30, 10**30).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
)
_OPTIONS = sorted({(m["name"], o["name"]) for m in fem_strain.describe_methods() for o in m["options"]})


@hsettings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(_OPTIONS), value=_HOSTILE_VALUES)
def test_no_option_value_gives_a_500(client, option, value):
    method, name = option
    r = _post(client, method=method, **{name: value})
    # 503 busy is a correct answer too: a job stopped by its time limit keeps its slot until the stage in
    # progress ends, so on a loaded machine the next example can find the one slot still taken.
    assert r.status_code in (200, 413, 422, 503), (method, name, value, r.status_code, r.text)
    if r.status_code == 503:
        assert r.json()["error"]["code"] == "busy" and r.headers.get("retry-after"), r.text
    if r.status_code != 200:
        assert r.json()["error"]["message"]


def test_every_option_with_extreme_values_is_refused_cleanly(client):
    """The deterministic sweep behind the hypothesis test: every option x the classic extremes."""
    for method, name in _OPTIONS:
        for value in ("99999999999999999999", "-99999999999999999999", "1e308", "-1", "nan", "abc"):
            r = _post(client, method=method, **{name: value})
            # 503 busy with Retry-After, as in test_no_option_value_gives_a_500: on a loaded machine a job
            # stopped by its time limit can still hold the one slot when the next value arrives
            assert r.status_code in (200, 413, 422, 503), (method, name, value, r.text)
            if r.status_code == 503:
                assert r.json()["error"]["code"] == "busy" and r.headers.get("retry-after"), r.text


# ------------------------------------------------------------------ 3. slow clients, disconnects, wall clock
BOUNDARY = "hostileBOUNDARY"


def _multipart(ref=REF, cur=CUR, **fields) -> bytes:
    parts = []
    for name, value in {"fields": "J", **fields}.items():
        parts.append(f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode())
    for name, fname, data in (("reference", "r.csv", ref), ("current", "c.csv", cur)):
        parts.append(f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"; filename="{fname}"\r\n'
                     f"Content-Type: text/csv\r\n\r\n".encode() + data + b"\r\n")
    return b"".join(parts) + f"--{BOUNDARY}--\r\n".encode()


def _scope(path="/v1/strain"):
    return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
            "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
            "headers": [(b"content-type", f"multipart/form-data; boundary={BOUNDARY}".encode())],
            "client": ("127.0.0.1", 5000), "server": ("127.0.0.1", 80)}


class _Conn:
    """A scripted client: ``script`` yields receive messages (or awaits between them)."""

    def __init__(self, script):
        self.script = script
        self.sent = []

    async def receive(self):
        return await self.script.__anext__()

    async def send(self, message):
        self.sent.append(message)

    @property
    def status(self):
        return next((m["status"] for m in self.sent if m["type"] == "http.response.start"), None)

    def json(self):
        return json.loads(b"".join(m.get("body", b"") for m in self.sent if m["type"] == "http.response.body"))


async def _whole(body, then_wait=None):
    yield {"type": "http.request", "body": body, "more_body": False}
    if then_wait is not None:
        await then_wait()
    else:
        await asyncio.sleep(3600)
    yield {"type": "http.disconnect"}


async def _trickle(body, every_s):
    for k in range(len(body)):
        yield {"type": "http.request", "body": body[k:k + 1], "more_body": True}
        await asyncio.sleep(every_s)
    yield {"type": "http.request", "body": b"", "more_body": False}
    await asyncio.sleep(3600)
    yield {"type": "http.disconnect"}


def test_slow_uploads_do_not_hold_the_job_slot():
    # Two clients trickle their uploads (one byte per 0.5 s: they never finish here) while a third sends
    # its whole request; with one job slot, the third must be answered 200 while both slow ones are still
    # receiving. No fixed short timeout (a loaded CI machine runs everything slower): the waits are bounded
    # by 50x the time the same request takes alone in this process just before, and at least 120 s, and the
    # slow uploads are given an hour, so whichever finishes first says which way it went.
    app = create_app(Settings(max_jobs=1, upload_idle_s=3600, upload_min_bytes_per_s=1, upload_timeout_s=3600))
    body = _multipart()

    async def alone() -> float:
        conn = _Conn(_whole(body))
        t0 = time.monotonic()
        await app(_scope(), conn.receive, conn.send)
        assert conn.status == 200, conn.sent[:1]
        return time.monotonic() - t0

    async def run(limit: float):
        slow = [_Conn(_trickle(body, 0.5)) for _ in range(2)]  # two trickling clients, one job slot
        tasks = [asyncio.ensure_future(app(_scope(), c.receive, c.send)) for c in slow]
        t0 = time.monotonic()
        while app.state.uploads.running < 2:  # both are receiving (progress, not a fixed sleep)
            assert time.monotonic() - t0 < limit and not any(t.done() for t in tasks), "slow uploads never started"
            await asyncio.sleep(0.01)
        good = _Conn(_whole(body))
        answer = asyncio.ensure_future(app(_scope(), good.receive, good.send))
        done, _ = await asyncio.wait([answer, *tasks], timeout=limit, return_when=asyncio.FIRST_COMPLETED)
        receiving = app.state.uploads.running  # when the good request was answered
        for t in tasks:
            t.cancel()
        return good, answer in done, [t in done for t in tasks], receiving

    limit = max(120.0, 50 * asyncio.run(alone()))
    good, answered, slow_done, receiving = asyncio.run(run(limit))
    assert answered, f"the whole request was not answered within {limit:.0f} s while two uploads trickled"
    assert not any(slow_done), "a slow upload ended before the whole request was answered"
    assert good.status == 200, good.sent[:1]
    assert receiving == 2  # both slow uploads still in progress, holding upload slots, not the job slot
    assert app.state.slots.running == 0 and app.state.uploads.running == 0


def test_a_trickling_client_is_cut_off_by_the_minimum_rate():
    app = create_app(Settings(max_jobs=1, upload_idle_s=0.3, upload_min_bytes_per_s=10_000))
    conn = _Conn(_trickle(_multipart(), 0.05))  # 20 bytes/s

    async def run():
        t0 = time.monotonic()
        await asyncio.wait_for(app(_scope(), conn.receive, conn.send), 20)
        return time.monotonic() - t0

    took = asyncio.run(run())
    assert conn.status == 408 and "FEM_STRAIN_UPLOAD_MIN_KBS" in conn.json()["error"]["message"]
    assert took < 10 and app.state.uploads.running == 0


def test_an_idle_upload_is_cut_off_by_the_idle_timeout():
    app = create_app(Settings(max_jobs=1, upload_idle_s=0.3))
    body = _multipart()

    async def stall():
        yield {"type": "http.request", "body": body[:100], "more_body": True}
        await asyncio.sleep(3600)
        yield {"type": "http.disconnect"}

    conn = _Conn(stall())
    asyncio.run(asyncio.wait_for(app(_scope(), conn.receive, conn.send), 20))
    assert conn.status == 408 and "FEM_STRAIN_UPLOAD_IDLE_S" in conn.json()["error"]["message"]


def test_too_many_concurrent_uploads_get_503():
    app = create_app(Settings(max_jobs=1, max_uploads=2, upload_idle_s=30, upload_min_bytes_per_s=1))
    body = _multipart()

    async def run():
        slow = [_Conn(_trickle(body, 0.5)) for _ in range(2)]
        tasks = [asyncio.ensure_future(app(_scope(), c.receive, c.send)) for c in slow]
        await asyncio.sleep(0.3)
        third = _Conn(_whole(body))
        await asyncio.wait_for(app(_scope(), third.receive, third.send), 20)
        for t in tasks:
            t.cancel()
        return third

    third = asyncio.run(run())
    assert third.status == 503 and third.json()["error"]["detail"]["max_uploads"] == 2


def _gated_compute(monkeypatch):
    gate, entered, after = threading.Event(), threading.Event(), []
    real = fem_strain.compute_strain

    def slow(*args, **kwargs):
        entered.set()
        gate.wait(30)
        out = real(*args, **kwargs)
        after.append(1)
        return out

    monkeypatch.setattr(fem_strain, "compute_strain", slow)
    return gate, entered, after


def test_job_past_the_wall_clock_limit_is_413_and_its_slot_is_freed(monkeypatch):
    gate, entered, _ = _gated_compute(monkeypatch)
    app = create_app(Settings(max_jobs=1, max_job_s=0.5))

    async def run():
        conn = _Conn(_whole(_multipart()))
        t0 = time.monotonic()
        await asyncio.wait_for(app(_scope(), conn.receive, conn.send), 20)
        took = time.monotonic() - t0
        assert app.state.slots.running == 1  # the worker is still inside compute: its memory is in use
        gate.set()
        for _ in range(200):
            if app.state.slots.running == 0:
                break
            await asyncio.sleep(0.05)
        return conn, took

    conn, took = asyncio.run(run())
    assert conn.status == 413 and conn.json()["error"]["code"] == "job_timeout"
    assert "FEM_STRAIN_MAX_JOB_S" in conn.json()["error"]["message"] and took < 10
    assert app.state.slots.running == 0


def test_a_disconnect_stops_the_job_frees_the_slot_and_logs_one_info_line(monkeypatch, caplog):
    gate, entered, after = _gated_compute(monkeypatch)
    app = create_app(Settings(max_jobs=1))
    encoded = []
    import service.jobs as jobs

    real_json = jobs.result_json
    monkeypatch.setattr(jobs, "result_json", lambda *a, **k: encoded.append(1) or real_json(*a, **k))

    async def wait_entered():
        while not entered.is_set():
            await asyncio.sleep(0.01)

    async def run():
        conn = _Conn(_whole(_multipart(), then_wait=wait_entered))  # disconnects while the job computes
        await asyncio.wait_for(app(_scope(), conn.receive, conn.send), 20)
        gate.set()
        for _ in range(200):
            if app.state.slots.running == 0:
                break
            await asyncio.sleep(0.05)
        return conn

    with caplog.at_level(logging.INFO):
        asyncio.run(run())
    assert app.state.slots.running == 0
    # stopped inside compute_strain at its first step (the hook), so neither finished nor encoded
    assert after == [] and encoded == []
    records = [r for r in caplog.records if r.name.startswith("service")]
    assert [r.levelno for r in records] == [logging.INFO], [(r.levelname, r.getMessage()) for r in records]
    assert "disconnected" in records[0].getMessage() and not records[0].exc_info


def _gated_mesh(monkeypatch):
    """Block the FEM mesh stage (inside compute_strain) on a gate; record whether recovery ever ran."""
    import fem_strain.methods.fem as fem

    gate, entered, recovered = threading.Event(), threading.Event(), []
    real_mesh, real_recover = fem.cached_mesh, fem.recover

    def slow_mesh(*args, **kwargs):
        entered.set()
        gate.wait(30)
        return real_mesh(*args, **kwargs)

    monkeypatch.setattr(fem, "cached_mesh", slow_mesh)
    monkeypatch.setattr(fem, "recover", lambda *a, **k: recovered.append(1) or real_recover(*a, **k))
    return gate, entered, recovered


async def _seconds_until_free(app, limit_s=10.0) -> float:
    t0 = time.monotonic()
    while app.state.slots.running and time.monotonic() - t0 < limit_s:
        await asyncio.sleep(0.01)
    return time.monotonic() - t0


def test_a_job_past_its_limit_inside_compute_stops_at_the_next_step_and_frees_its_slot(monkeypatch):
    gate, entered, recovered = _gated_mesh(monkeypatch)
    app = create_app(Settings(max_jobs=1, max_job_s=0.5))

    async def run():
        conn = _Conn(_whole(_multipart()))
        await asyncio.wait_for(app(_scope(), conn.receive, conn.send), 20)
        assert entered.is_set() and app.state.slots.running == 1  # answered while the mesh is being built
        gate.set()  # the mesh stage ends: the job must stop there, not run recovery and measures
        return conn, await _seconds_until_free(app)

    conn, free_after = asyncio.run(run())
    err = conn.json()["error"]
    assert conn.status == 413 and err["code"] == "job_timeout" and "FEM_STRAIN_MAX_JOB_S" in err["message"]
    assert app.state.slots.running == 0 and free_after < 2.0
    assert recovered == []  # stopped inside compute_strain, right after the mesh


def test_a_disconnect_inside_compute_stops_at_the_next_step_and_frees_its_slot(monkeypatch, caplog):
    gate, entered, recovered = _gated_mesh(monkeypatch)
    app = create_app(Settings(max_jobs=1))

    async def wait_entered():
        while not entered.is_set():
            await asyncio.sleep(0.01)

    async def run():
        conn = _Conn(_whole(_multipart(), then_wait=wait_entered))  # disconnects while the mesh is built
        await asyncio.wait_for(app(_scope(), conn.receive, conn.send), 20)
        gate.set()
        return conn, await _seconds_until_free(app)

    with caplog.at_level(logging.INFO):
        conn, free_after = asyncio.run(run())
    assert app.state.slots.running == 0 and free_after < 2.0 and recovered == []
    assert conn.status in (None, 499)  # nothing is sent to a client that went away
    records = [r for r in caplog.records if r.name.startswith("service")]
    assert [r.levelno for r in records] == [logging.INFO], [(r.levelname, r.getMessage()) for r in records]


def test_a_disconnect_during_the_upload_is_one_info_line_not_a_500(caplog):
    app = create_app(Settings(max_jobs=1))
    body = _multipart()

    async def gone():
        yield {"type": "http.request", "body": body[:200], "more_body": True}
        yield {"type": "http.disconnect"}

    conn = _Conn(gone())
    with caplog.at_level(logging.INFO):
        asyncio.run(asyncio.wait_for(app(_scope(), conn.receive, conn.send), 20))
    records = [r for r in caplog.records if r.levelno >= logging.INFO and r.name.startswith(("service", "uvicorn"))]
    assert [r.levelno for r in records] == [logging.INFO], [(r.levelname, r.getMessage()) for r in records]
    assert conn.status != 500 and app.state.uploads.running == 0 and app.state.slots.running == 0


# ------------------------------------------------------------------ 4. DEM checkpoints and durable writes
def test_atomic_writes_fsync_the_file_before_the_rename_and_the_folder_after(tmp_path, monkeypatch):
    from fem_strain._atomic import atomic_open

    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: events.append(("fsync", os.path.isdir(f"/proc/self/fd/{fd}")))
                        or real_fsync(fd))
    monkeypatch.setattr(os, "replace", lambda a, b: events.append(("replace",)) or real_replace(a, b))
    with atomic_open(tmp_path / "a.txt", "w") as fh:
        fh.write("data")
    assert events == [("fsync", False), ("replace",), ("fsync", True)]
    fem_strain.write_snapshot(fem_strain.Snapshot(GRID), tmp_path / "s.npz")
    assert events[-3:] == [("fsync", False), ("replace",), ("fsync", True)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A real checkpoint of a few disks after some steps (neighbour list and history present)."""
    from dem.checkpoint import save_checkpoint
    from dem.materials import Material, MaterialTable
    from dem.simulation import Simulation
    from dem.state import ParticleState
    from dem.walls import box_walls

    n = 30
    g = np.stack(np.meshgrid(np.arange(6.0), np.arange(5.0)), -1).reshape(-1, 2) * 2.1e-3 + 1.5e-3
    mats = MaterialTable([Material()])
    sim = Simulation(ParticleState.create(g, np.full(n, 1e-3), mats.densities), mats,
                     box_walls(0, 0.02, 0, 0.02), dt=1e-6)
    sim.run(20)
    path = tmp_path_factory.mktemp("ckpt") / "checkpoint.npz"
    save_checkpoint(path, sim.state_dict(), {"next_index": 1})
    return path


def _corrupt(path, tmp_path, key, value=None, drop=False):
    with np.load(path, allow_pickle=False) as z:
        items = {k: z[k] for k in z.files}
    if drop:
        del items[key]
    else:
        items[key] = value(items[key]) if callable(value) else value
    out = tmp_path / "bad.npz"
    with open(out, "wb") as fh:
        np.savez(fh, **items)
    return out


def test_a_valid_checkpoint_loads(checkpoint):
    from dem.checkpoint import load_checkpoint
    from dem.simulation import Simulation

    sim, run = load_checkpoint(checkpoint)
    assert "nl/pj" in sim and run == {"next_index": 1}
    Simulation.from_state_dict(sim)


@pytest.mark.parametrize("key, value, message", [
    ("sim:nl/pj", lambda a: a + 10_000, r"'sim:nl/pj' holds indices outside"),
    ("sim:nl/start", lambda a: a[::-1].copy(), r"'sim:nl/start' is not a valid CSR index"),
    ("sim:nl/rev_k", lambda a: a - 10_000, r"'sim:nl/rev_k' holds indices outside"),
    ("sim:state/pos", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 3, np.nan, a),
     r"'sim:state/pos' holds non-finite"),
    ("sim:state/radius", lambda a: a[:-1], r"'sim:state/radius' has shape"),
    ("sim:state/material", lambda a: a + 7, r"'sim:state/material' holds indices outside"),
    ("sim:state/vel", lambda a: a.astype(str), r"'sim:state/vel' has dtype"),
    ("sim:dt", np.array(-1.0), r"'sim:dt' must be > 0"),
    ("sim:cap", np.array(10**12), r"'sim:cap' is an absurd"),
    ("sim:materials", np.array("{not json"), r"'sim:materials' is not a valid material table"),
])
def test_corrupted_checkpoints_are_refused_naming_the_member(checkpoint, tmp_path, key, value, message):
    from dem.checkpoint import load_checkpoint

    with pytest.raises(ReadError, match=message) as e:
        load_checkpoint(_corrupt(checkpoint, tmp_path, key, value))
    assert "bad.npz" in str(e.value)


def test_a_missing_checkpoint_member_is_named_not_a_keyerror(checkpoint, tmp_path):
    from dem.checkpoint import load_checkpoint

    for key in ("sim:state/pos", "sim:nl/xi", "sim:walls/p0", "sim:gravity"):
        with pytest.raises(ReadError, match=f"member '{key}' is missing"):
            load_checkpoint(_corrupt(checkpoint, tmp_path, key, drop=True))


def test_dem_resume_of_a_corrupted_checkpoint_is_a_clear_cli_error(checkpoint, tmp_path, capsys):
    from dem.cli import main

    out = tmp_path / "run"
    out.mkdir()
    (out / "config.toml").write_text("")
    bad = _corrupt(checkpoint, tmp_path, "sim:nl/pj", lambda a: a + 10_000)
    os.replace(bad, out / "checkpoint.npz")
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dem: error:") and "checkpoint.npz: member 'sim:nl/pj'" in err and "Traceback" not in err



def test_a_pickle_or_garbage_checkpoint_is_not_an_npz_archive_without_pickle_advice(tmp_path, capsys):
    import pickle

    from dem.checkpoint import load_checkpoint
    from dem.cli import main

    evil = io.BytesIO()
    with zipfile.ZipFile(evil, "w") as z:  # a zip whose member is a pickled object array
        b = io.BytesIO()
        np.save(b, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        z.writestr("sim:state/pos.npy", b.getvalue())
    for data in (pickle.dumps({"sim:state/pos": [1, 2]}), b"garbage" * 10, evil.getvalue()):
        (tmp_path / "checkpoint.npz").write_bytes(data)
        with pytest.raises(ReadError) as e:
            load_checkpoint(tmp_path / "checkpoint.npz")
        assert "allow_pickle" not in str(e.value) and "not an NPZ archive" in str(e.value), str(e.value)
    (tmp_path / "config.toml").write_text("")
    (tmp_path / "checkpoint.npz").write_bytes(pickle.dumps([1]))
    assert main(["run", "--resume", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dem: error:") and "not an NPZ archive" in err and "allow_pickle" not in err, err

# ------------------------------------------------------------------ 5. messages
def test_messages_name_the_problem_not_the_internals(client):
    r = _post(client, reference_frame=str(-10**30))
    assert r.status_code == 422 and "OverflowError" not in r.text and "out of range" in r.text, r.text
    body = _multipart().replace(b'filename="r.csv"', b'filename=""')  # a file part without a name
    r = client.post("/v1/strain", content=body,
                    headers={"content-type": f"multipart/form-data; boundary={BOUNDARY}"})
    assert r.status_code == 415 and "None" not in r.json()["error"]["message"], r.text
    assert "sent without a file name" in r.json()["error"]["message"]
    empty = b'<VTKFile type="UnstructuredGrid"><UnstructuredGrid/><AppendedData encoding="hex"/></VTKFile>'
    r = _post(client, empty, empty, names=("r.vtu", "c.vtu"))  # meshio raises ReadError("")
    assert r.status_code == 422 and "ReadError: )" not in r.text and "no further detail" in r.text, r.text
    huge = _csv(GRID * 1e300)
    r = _post(client, huge, huge)
    assert r.status_code == 422 and "rescale the positions" in r.json()["error"]["message"], r.text
    tiny = _csv(GRID * 1e-300)
    r = _post(client, tiny, tiny, method="fd")
    assert r.status_code == 422 and "rescale the positions" in r.json()["error"]["message"], r.text
