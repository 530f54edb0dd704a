"""The NPZ response is written by the job's worker while the event loop sends it (service.stream).

Checked: the streamed archive holds exactly the library's arrays (names, dtypes, values) and its
Content-Length, known before it is written, is numpy.savez's exact length; the
writer never queues more than its bound and stops when told to while it waits; a failure in the
middle cuts the body short (never a complete-looking truncated body); a client that goes away
while the body streams stops the writer, frees the job slot and is one info log line; uploads are
read from views of the request body (no copy), with the file semantics the readers use.
"""
from __future__ import annotations

import asyncio
import io
import logging
import threading
import time

import numpy as np
import pytest
from test_hostile_inputs import _Conn, _multipart, _scope

import fem_strain
from service.app import create_app
from service.config import Settings
from service.multipart import UploadFile
from service.stream import BodyPieces, BodyStream, npz_size, write_npz

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _csv(points) -> bytes:
    rows = "".join(f"{k},{float(x)!r},{float(y)!r}\n" for k, (x, y) in enumerate(points))
    return ("id,x,y\n" + rows).encode()


def test_the_streamed_npz_holds_the_library_arrays():
    from fastapi.testclient import TestClient

    rng = np.random.default_rng(3)
    X = rng.random((400, 2))
    x = X @ np.array([[1.1, 0.2], [0.0, 0.95]]).T
    ref, cur = _csv(X), _csv(x)
    bodies = {}
    for streamed in (True, False):  # FEM_STRAIN_STREAM_RESPONSES=0: encoded whole, with a Content-Length
        with TestClient(create_app(Settings(stream_responses=streamed))) as client:
            r = client.post("/v1/strain", files={"reference": ("r.csv", ref), "current": ("c.csv", cur)},
                            data={"output": "npz", "fields": "E12,J"})
        assert r.status_code == 200 and r.headers["content-type"] == "application/x-npz"
        assert int(r.headers["content-length"]) == len(r.content)  # streamed: known before it was written
        bodies[streamed] = r.content
    fixed = np.load(io.BytesIO(bodies[False]), allow_pickle=False)
    got = np.load(io.BytesIO(bodies[True]), allow_pickle=False)
    assert sorted(got.files) == sorted(fixed.files)
    a = fem_strain.read_snapshot(io.BytesIO(ref), format="csv")
    b = fem_strain.read_snapshot(io.BytesIO(cur), format="csv")
    # the service's default: no per-triangle values (tests/service/test_element_fields.py: the other choices)
    want = np.load(io.BytesIO(fem_strain.compute_strain(a, b, fields="E12,J", warn=False).to_bytes("npz",
                                                                                                  element=False)),
                   allow_pickle=False)
    assert sorted(got.files) == sorted(want.files)
    for name in want.files:
        assert got[name].dtype == want[name].dtype and got[name].shape == want[name].shape, name
        assert np.array_equal(got[name], want[name], equal_nan=got[name].dtype.kind == "f"), name
        assert np.array_equal(fixed[name], want[name], equal_nan=got[name].dtype.kind == "f"), name
    np.testing.assert_allclose(got["J"], np.linalg.det([[1.1, 0.2], [0.0, 0.95]]), rtol=1e-12)


class _Sink:
    """A non-seekable file (like the response stream): what numpy.savez writes there, counted."""

    def __init__(self):
        self.n = 0

    def write(self, data):
        self.n += len(data)
        return len(data)

    def read(self, size=-1):
        raise io.UnsupportedOperation

    def flush(self):
        pass


def _savez_size(arrays) -> int:
    sink = _Sink()
    np.savez(sink, **arrays)
    return sink.n


def test_npz_size_is_the_length_numpy_savez_writes():
    rng = np.random.default_rng(0)
    big = rng.random((300, 2, 2))
    cases = [
        {},
        {"a": np.arange(5)},
        {"method": np.array("fem"), "scalar": np.float64(3.5), "flags": rng.random(7) > 0.5},
        {"empty": np.zeros((0, 3)), "int8": np.ones(9, np.int8), "i32": np.ones((4, 3), np.int32)},
        {"view": big[:, 0, 1], "fortran": np.asfortranarray(rng.random((6, 5))), "tensor": big},
        {"long_shape_" + "x" * 40: np.zeros((1,) * 20), "élément_ü": np.arange(3.0)},  # a UTF-8 member name
        {f"m{k}": np.arange(k) for k in range(70)},
    ]
    for arrays in cases:
        assert npz_size(arrays) == _savez_size(arrays), list(arrays)
    assert npz_size({"objects": np.array([{"a": 1}], dtype=object)}) is None  # pickled: not predictable


class _Collect(_Sink):
    def __init__(self):
        super().__init__()
        self.parts = []

    def write(self, data):
        self.parts.append(bytes(data))
        return super().write(data)


def test_write_npz_writes_the_bytes_of_numpy_savez_without_copying_the_arrays(monkeypatch):
    monkeypatch.setattr(time, "time", lambda: 1.7e9)  # the ZIP members' timestamps, equal on both sides
    rng = np.random.default_rng(1)
    big = rng.random((300_000, 2))  # 4.8 MB: several 1 MiB slices
    cases = [
        {},
        {"big": big, "ids": np.arange(300_000), "valid": big[:, 0] > 0.5, "method": np.array("fem")},
        {"view": big[::3, 1], "fortran": np.asfortranarray(rng.random((6, 5))), "empty": np.zeros((0, 3)),
         "scalar": np.float64(2.5), "objects": np.array([{"a": 1}], dtype=object), "élément": np.arange(3.0)},
        {"long_shape_" + "x" * 40: np.zeros((1,) * 20)},
    ]
    for arrays in cases:
        want, got = _Collect(), _Collect()
        np.savez(want, **arrays)
        write_npz(got, arrays)
        assert b"".join(got.parts) == b"".join(want.parts), list(arrays)
    body = BodyPieces()
    write_npz(body, {"big": big})
    body.finish()
    views = [p for p in body.pieces if isinstance(p, memoryview)]
    assert len(views) == -(-big.nbytes // (1 << 20)) and all(p.readonly and p.obj is not None for p in views)  # slices of `big` itself
    assert np.shares_memory(np.frombuffer(views[0], np.uint8), big)
    assert np.array_equal(np.load(io.BytesIO(b"".join(bytes(p) for p in body.pieces)))["big"], big)

def test_npz_size_of_a_strain_result():
    rng = np.random.default_rng(5)
    X = rng.random((500, 2))
    a = fem_strain.Snapshot(X, radius=np.full(500, 0.01), attrs={"layer": (X[:, 1] * 4).astype(np.int64)})
    b = fem_strain.Snapshot(X + 0.01 * np.sin(4 * X))
    for fields in (None, "E12,J"):
        arrays = fem_strain.compute_strain(a, b, fields=fields, warn=False).npz_arrays()
        assert npz_size(arrays) == _savez_size(arrays)


def _drain(stream: BodyStream, taken: list, delay: float = 0.0):
    async def consume():
        async for piece in stream.pieces():
            taken.append(piece)
            await asyncio.sleep(delay)

    return consume()


def test_the_writer_waits_for_room_and_keeps_the_order():
    piece = 100 * 1024  # above the coalescing size: each write is one piece
    peak = []

    async def run():
        stream = BodyStream(asyncio.get_running_loop(), max_buffered=2 * piece)

        def writer():
            for k in range(6):
                stream.write(bytes([k]) * piece)
                peak.append(stream._queued)
            stream.write(b"tail")  # small: gathered, sent by finish()
            stream.finish()

        taken = []
        t = threading.Thread(target=writer)
        t.start()
        await _drain(stream, taken, delay=0.02)
        t.join(5)
        return taken

    taken = asyncio.run(run())
    assert b"".join(taken) == b"".join(bytes([k]) * piece for k in range(6)) + b"tail"
    assert max(peak) <= 2 * piece


def test_a_writer_waiting_for_room_stops_when_its_check_raises():
    stop = threading.Event()
    outcome = []

    def check():
        if stop.is_set():
            raise RuntimeError("stopped")

    async def run():
        stream = BodyStream(asyncio.get_running_loop(), max_buffered=1, check=check)

        def writer():
            try:
                for _ in range(3):
                    stream.write(b"x" * 100_000)
            except RuntimeError as e:
                outcome.append(str(e))

        t = threading.Thread(target=writer)
        t.start()  # nobody takes the pieces: the second write waits for room
        await asyncio.sleep(0.2)
        assert t.is_alive()
        stop.set()
        await asyncio.to_thread(t.join, 5)
        return t.is_alive()

    assert asyncio.run(run()) is False and outcome == ["stopped"]


def test_a_body_of_another_length_than_announced_is_refused():
    async def run():
        stream = BodyStream(asyncio.get_running_loop())
        stream.write(b"x" * 10)
        with pytest.raises(RuntimeError, match="10 bytes, not the 11 announced"):
            stream.finish(11)
        stream.finish(10)

    asyncio.run(run())


def test_a_failure_in_the_middle_cuts_the_body_short():
    async def run():
        stream = BodyStream(asyncio.get_running_loop())
        stream.write(b"a" * 100_000)
        stream.fail(MemoryError("while encoding"))
        taken = []
        with pytest.raises(MemoryError, match="while encoding"):
            await _drain(stream, taken)
        return taken

    assert asyncio.run(run()) == [b"a" * 100_000]  # what was written went out, then the error


def test_a_client_gone_while_the_body_streams_stops_the_writer(monkeypatch, caplog):
    import service.jobs as jobs

    finished = []
    real = jobs.write_npz

    def slow_npz(stream, arrays):
        stream.write(b"PK" + b"\0" * 200_000)  # the body has started...
        for _ in range(1000):  # ...and the client goes away meanwhile: wait until the job is told so
            try:
                stream._check()
            except Exception:
                break
            time.sleep(0.01)
        stream.write(b"\0" * 200_000)  # must stop here: its next piece
        real(stream, arrays)
        finished.append(1)

    monkeypatch.setattr(jobs, "write_npz", slow_npz)  # the NPZ writer the service streams
    app = create_app(Settings(max_jobs=1))

    async def run():
        conn = _Conn(None)

        async def script():
            yield {"type": "http.request", "body": _multipart(output="npz"), "more_body": False}
            while not any(m["type"] == "http.response.body" for m in conn.sent):
                await asyncio.sleep(0.01)
            yield {"type": "http.disconnect"}

        conn.script = script()
        await asyncio.wait_for(app(_scope(), conn.receive, conn.send), 20)
        for _ in range(200):
            if app.state.slots.running == 0:
                break
            await asyncio.sleep(0.02)
        return conn

    with caplog.at_level(logging.INFO):
        conn = asyncio.run(run())
    assert conn.status == 200 and finished == []  # the writer stopped at its next piece
    assert not any(m["type"] == "http.response.body" and not m.get("more_body") for m in conn.sent)
    assert app.state.slots.running == 0
    records = [r for r in caplog.records if r.name.startswith("service")]
    assert [r.levelno for r in records] == [logging.INFO], [(r.levelname, r.getMessage()) for r in records]
    assert "disconnected" in records[0].getMessage()


def test_an_upload_file_reads_its_view_like_a_bytes_file():
    data = b"line one\nline two\n\nlast without newline"
    body = bytearray(b"xx" + data + b"yy")
    f, ref = UploadFile(memoryview(body)[2:-2].toreadonly(), "upload"), io.BytesIO(data)
    assert f.name == "upload" and f.readable() and f.seekable() and not f.writable()
    for op in (lambda g: g.read(4), lambda g: g.readline(), lambda g: g.tell(), lambda g: g.read(0),
               lambda g: g.seek(-3, io.SEEK_END), lambda g: g.read(), lambda g: g.read(), lambda g: g.seek(0),
               lambda g: [g.readline() for _ in range(5)], lambda g: g.seek(5, io.SEEK_SET),
               lambda g: g.seek(2, io.SEEK_CUR), lambda g: g.read(100)):
        assert op(f) == op(ref)
    buf = bytearray(6)
    f.seek(0)
    assert f.readinto(buf) == 6 and bytes(buf) == data[:6]
    with pytest.raises(ValueError):
        f.seek(-1)
