"""Reading the first file of an upload while the rest of the request still arrives (service.jobs.ReadAhead).

The ASGI app is driven directly with a scripted ``receive`` and a ``Content-Length`` (what arrives when
is controlled, not timed by luck): the first file part completes, the test waits until its read has
started (or ended), then sends the rest, fails it or goes away. Checked against the same app with
``max_read_ahead=0`` (the sequential path) on the same bytes: the same answer to the bit, the same error,
and nothing left running or holding memory when the request fails or its client goes away. The splitter
of the arriving body (``FirstFilePart``) is checked against the whole body's parse.
"""
from __future__ import annotations

import asyncio
import gc
import io
import logging
import threading
import time
import weakref

import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st
from test_forms import _content, _encode, _name
from test_hostile_inputs import BOUNDARY, CUR, REF, _Conn, _csv

import fem_strain
import service.jobs as jobs
from service.app import create_app
from service.config import Settings
from service.multipart import FilePart, FirstFilePart, UploadFile, UploadStopped, boundary_of, parse_multipart

LIMITS = dict(max_files=2, max_fields=64, max_field_size=1 << 16)
RNG = np.random.default_rng(11)
P = RNG.random((3000, 2))
BIG_REF = _csv(P)  # big enough that its read is not instant, small enough for a fast test
BIG_CUR = _csv(P @ np.array([[1.05, 0.1], [0.0, 0.97]]).T)


def _body(ref=REF, cur=CUR, before=(("fields", "J,E12"),), after=(), names=("r.csv", "c.csv")) -> bytes:
    def field(k, v):
        return f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()

    parts = [field(k, v) for k, v in before]
    for name, fname, data in (("reference", names[0], ref), ("current", names[1], cur)):
        parts.append(f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"; filename="{fname}"\r\n'
                     f"Content-Type: text/csv\r\n\r\n".encode() + data + b"\r\n")
    parts += [field(k, v) for k, v in after]
    return b"".join(parts) + f"--{BOUNDARY}--\r\n".encode()


def _scope(body: bytes, path="/v1/strain"):
    return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
            "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
            "headers": [(b"content-type", f"multipart/form-data; boundary={BOUNDARY}".encode()),
                        (b"content-length", str(len(body)).encode())],
            "client": ("127.0.0.1", 5000), "server": ("127.0.0.1", 80)}


def _split_at(body: bytes) -> int:
    """Just past the end of the reference part (inside the next part's headers)."""
    return body.index(b'name="current"')


async def _until(cond, limit_s=30.0):
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < limit_s, "timed out waiting"
        await asyncio.sleep(0.002)


def _script(body, cut, between, rest="send"):
    """Send ``body[:cut]``, await ``between()``, then the rest (``rest="send"``), a disconnect, or nothing."""
    async def gen():
        yield {"type": "http.request", "body": body[:cut], "more_body": True}
        await between()
        if rest == "disconnect":
            yield {"type": "http.disconnect"}
            return
        if rest == "stall":
            await asyncio.sleep(3600)
        for k in range(cut, len(body), 4096):  # the rest in pieces, as a socket delivers it
            yield {"type": "http.request", "body": body[k:k + 4096], "more_body": k + 4096 < len(body)}
        await asyncio.sleep(3600)
        yield {"type": "http.disconnect"}

    return gen()


def _sent_body(conn) -> bytes:
    return b"".join(bytes(m.get("body", b"")) for m in conn.sent if m["type"] == "http.response.body")


def _headers(conn) -> dict:
    start = next(m for m in conn.sent if m["type"] == "http.response.start")
    return {k.decode(): v.decode() for k, v in start["headers"]}


def _sequential(body, settings_kw, path="/v1/strain"):
    app = create_app(Settings(max_read_ahead=0, **settings_kw))  # (0 is the default)

    async def whole():
        yield {"type": "http.request", "body": body, "more_body": False}
        await asyncio.sleep(3600)
        yield {"type": "http.disconnect"}

    conn = _Conn(whole())
    asyncio.run(asyncio.wait_for(app(_scope(body, path), conn.receive, conn.send), 60))
    return conn


def _with_read_ahead(body, settings_kw, wait_for="ended", rest="send", path="/v1/strain"):
    """The request with the reference read ahead: the rest is sent once its read has started or ended."""
    app = create_app(Settings(**{"max_read_ahead": 2, **settings_kw}))
    state = app.state
    seen, ended = [], threading.Event()
    real_run = jobs.ReadAhead.run

    def run_and_mark(self):
        try:
            real_run(self)
        finally:
            ended.set()

    async def between():
        await _until(lambda: state.read_ahead.running == 1)  # started (the slot is taken before the thread)
        seen.append("started")
        if wait_for == "ended":
            await _until(ended.is_set)
            assert state.read_ahead.running == 1  # the snapshot is held until the job takes it: so is the slot
            seen.append("ended")

    conn = _Conn(_script(body, _split_at(body), between, rest))

    async def run():
        await asyncio.wait_for(app(_scope(body, path), conn.receive, conn.send), 60)
        await _until(lambda: state.read_ahead.running == 0 and state.slots.running == 0)

    jobs.ReadAhead.run = run_and_mark
    try:
        asyncio.run(run())
    finally:
        jobs.ReadAhead.run = real_run
    assert seen and state.uploads.running == 0
    return conn, app


@pytest.mark.parametrize("output", ["npz", "csv", "vtu"])
@pytest.mark.parametrize("wait_for", ["held", "ended"])
def test_results_with_the_read_ahead_are_the_sequential_ones_to_the_bit(monkeypatch, output, wait_for):
    # "held": the reference's read is held until the job wants it, so the upload completes while it is
    # still running and the job reads the current file meanwhile; "ended": read before the upload completes
    body = _body(BIG_REF, BIG_CUR, before=(("fields", "J,E12,F"), ("output", output)))
    want = _sequential(body, {})
    if wait_for == "held":
        gate, _, ended = _gated_reads(monkeypatch)
        real_take, order = jobs.ReadAhead.take, []

        def take(self, control):
            order.append(self.finished)
            gate.set()
            return real_take(self, control)

        monkeypatch.setattr(jobs.ReadAhead, "take", take)
    got, _ = _with_read_ahead(body, {}, "started" if wait_for == "held" else "ended")
    if wait_for == "held":
        assert order == [False] and ended == ["read"]  # taken while still running, then read to the end
    assert want.status == got.status == 200
    timing = _headers(got)["server-timing"]
    assert "read-ahead;dur=" in timing and "read-ahead" not in _headers(want)["server-timing"]
    if wait_for == "held":  # the current file was read while the reference's read went on
        assert timing.index("read-current") < timing.index("read-reference")
    if output == "npz":
        a, b = np.load(io.BytesIO(_sent_body(want))), np.load(io.BytesIO(_sent_body(got)))
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes(), k
    else:
        assert _sent_body(got) == _sent_body(want)


def test_the_plot_route_reads_ahead_too():
    body = _body(BIG_REF, BIG_CUR, before=(("field", "J"),))
    want = _sequential(body, {}, "/v1/strain/plot")
    got, _ = _with_read_ahead(body, {}, path="/v1/strain/plot")
    assert want.status == got.status == 200 and "read-ahead" in _headers(got)["server-timing"]
    assert _sent_body(got) == _sent_body(want)


@pytest.mark.parametrize("wait_for", ["started", "ended"])
def test_a_reference_read_error_is_reported_as_without_the_read_ahead(wait_for):
    bad = BIG_REF[:5000] + b"17,1.0,oops\n" + BIG_REF[5000:][BIG_REF[5000:].index(b"\n") + 1:]
    body = _body(bad, BIG_CUR)
    want = _sequential(body, {})
    got, _ = _with_read_ahead(body, {}, wait_for)
    assert want.status == got.status == 422
    assert got.json() == want.json() and got.json()["error"]["code"] == "unreadable_file"
    assert "reference file 'r.csv'" in got.json()["error"]["message"]
    # both files bad: the reference's error first, as when they are read in turn
    body2 = _body(bad, b"id,x,y\n0,1,zz\n")
    assert _with_read_ahead(body2, {}, wait_for)[0].json() == _sequential(body2, {}).json()


def test_a_bad_current_file_is_reported_while_the_reference_is_still_read_ahead():
    body = _body(BIG_REF, b"id,x,y\n0,1,zz\n")
    want = _sequential(body, {})
    got, _ = _with_read_ahead(body, {}, "started")
    assert want.status == got.status == 422 and got.json() == want.json()
    assert "current file 'c.csv'" in got.json()["error"]["message"]


def test_a_form_field_after_the_files_that_reads_them_otherwise_is_honoured():
    # the reference's columns are named px, py: read ahead without `columns` (sent after the files) it
    # fails; the job must read it again with the mapping, not report the read-ahead's error
    ref = BIG_REF.replace(b"id,x,y", b"id,px,py", 1)
    cur = BIG_CUR.replace(b"id,x,y", b"id,px,py", 1)
    body = _body(ref, cur, after=(("columns", "x=px,y=py"), ("output", "csv")))
    want = _sequential(body, {})
    got, _ = _with_read_ahead(body, {}, "ended")
    assert want.status == got.status == 200, got.sent[:1]
    assert "read-ahead" not in _headers(got)["server-timing"]  # not used
    assert _sent_body(got) == _sent_body(want)


def test_the_read_ahead_is_bounded_by_the_requests_read_limits():
    # the particle limit applies to the read ahead as to the job's reads: the same 413, at the same point
    body = _body(BIG_REF, BIG_CUR)
    want = _sequential(body, {"max_particles": 1000})
    got, _ = _with_read_ahead(body, {"max_particles": 1000}, "ended")
    assert want.status == got.status == 413 and got.json() == want.json()
    assert got.json()["error"]["code"] == "too_many_particles"


def _gated_reads(monkeypatch, only="reference"):
    """Hold every read of the ``only`` upload after its first bytes until ``gate`` is set; record how
    each ended."""
    gate, entered, ended = threading.Event(), threading.Event(), []
    real = fem_strain.read_snapshot

    def held(stream, *args, **kwargs):
        if not getattr(stream, "name", "").startswith(only):
            return real(stream, *args, **kwargs)
        stream.read(16)  # a read happens (an UploadStopped here would end it too)
        stream.seek(0)
        entered.set()
        gate.wait(30)
        try:
            snap = real(stream, *args, **kwargs)
        except UploadStopped:
            ended.append("stopped")
            raise
        ended.append("read")
        return snap

    monkeypatch.setattr(fem_strain, "read_snapshot", held)
    return gate, entered, ended


def _tracked(monkeypatch):
    made = []
    real_init = jobs.ReadAhead.__init__

    def init(self, *a, **k):
        real_init(self, *a, **k)
        made.append(weakref.ref(self))

    monkeypatch.setattr(jobs.ReadAhead, "__init__", init)
    return made


@pytest.mark.parametrize("rest", ["disconnect", "too_large", "too_slow"])
def test_a_request_that_fails_or_goes_away_during_the_second_part_stops_the_read_and_frees_it(
        monkeypatch, caplog, rest):
    gate, entered, ended = _gated_reads(monkeypatch)
    made = _tracked(monkeypatch)
    body = _body(BIG_REF, BIG_CUR)
    kw = {"upload_idle_s": 0.3} if rest == "too_slow" else {}
    if rest == "too_large":  # an honest Content-Length under the limit, then more bytes than declared
        kw["max_upload_bytes"] = len(body) + 10
    app = create_app(Settings(max_jobs=1, max_read_ahead=1, **kw))
    state = app.state

    async def between():
        await _until(entered.is_set)

    async def script():
        cut = _split_at(body)
        yield {"type": "http.request", "body": body[:cut], "more_body": True}
        await between()
        if rest == "disconnect":
            yield {"type": "http.disconnect"}
        elif rest == "too_large":
            yield {"type": "http.request", "body": body[cut:] + b"x" * 64, "more_body": True}
        await asyncio.sleep(3600)  # too_slow: nothing more arrives
        yield {"type": "http.disconnect"}

    conn = _Conn(script())

    async def run():
        await asyncio.wait_for(app(_scope(body), conn.receive, conn.send), 60)
        assert state.read_ahead.running == 1  # the read is still held inside its first read...
        gate.set()  # ...and must stop at its next one, not parse the file
        await _until(lambda: state.read_ahead.running == 0)

    with caplog.at_level(logging.INFO):
        asyncio.run(run())
    assert ended == ["stopped"]
    assert state.read_ahead.running == state.uploads.running == state.slots.running == 0
    if rest == "disconnect":
        assert conn.status in (None, 499)
        records = [r for r in caplog.records if r.name.startswith("service")]
        assert [r.levelno for r in records] == [logging.INFO], [(r.levelname, r.getMessage()) for r in records]
    else:
        code = {"too_large": (413, "payload_too_large"), "too_slow": (408, "upload_timeout")}[rest]
        assert (conn.status, conn.json()["error"]["code"]) == code  # the one error shape
    gc.collect()
    assert len(made) == 1 and made[0]() is None  # nothing keeps the read-ahead (or a snapshot) alive


def test_a_busy_server_neither_reads_ahead_nor_holds_the_read(monkeypatch):
    gate = threading.Event()
    real = fem_strain.compute_strain
    monkeypatch.setattr(fem_strain, "compute_strain", lambda *a, **k: gate.wait(30) and real(*a, **k))
    made = _tracked(monkeypatch)
    app = create_app(Settings(max_jobs=1, max_read_ahead=1))
    state = app.state
    small = _body()

    async def whole(body):
        yield {"type": "http.request", "body": body, "more_body": False}
        await asyncio.sleep(3600)
        yield {"type": "http.disconnect"}

    async def run():
        first = _Conn(whole(small))
        task = asyncio.ensure_future(app(_scope(small), first.receive, first.send))
        await _until(lambda: state.slots.running == 1)  # the one job slot is taken
        body = _body(BIG_REF, BIG_CUR)
        second = _Conn(_script(body, _split_at(body), lambda: asyncio.sleep(0.2)))
        await asyncio.wait_for(app(_scope(body), second.receive, second.send), 60)
        gate.set()
        await asyncio.wait_for(task, 60)
        return first, second

    first, second = asyncio.run(run())
    assert first.status == 200 and second.status == 503 and made == []


def test_a_job_that_waits_for_the_read_ahead_stops_it_when_the_client_goes_away(monkeypatch, caplog):
    # the upload completes while the reference is still read ahead (held here): the job reads the current
    # file, then waits for the reference; the client goes away: the job stops there and frees its slot,
    # and the read ahead stops at its next read
    gate, entered, ended = _gated_reads(monkeypatch)
    made = _tracked(monkeypatch)
    app = create_app(Settings(max_jobs=1, max_read_ahead=1))
    state = app.state
    body = _body(BIG_REF, BIG_CUR)
    waiting = []
    real_take = jobs.ReadAhead.take
    monkeypatch.setattr(jobs.ReadAhead, "take", lambda self, control: waiting.append(1) or real_take(self, control))

    async def script():
        cut = _split_at(body)
        yield {"type": "http.request", "body": body[:cut], "more_body": True}
        await _until(entered.is_set)
        yield {"type": "http.request", "body": body[cut:], "more_body": False}
        await _until(lambda: waiting)  # the job has read the current file and waits for the reference
        yield {"type": "http.disconnect"}

    conn = _Conn(script())

    async def run():
        await asyncio.wait_for(app(_scope(body), conn.receive, conn.send), 60)
        await _until(lambda: state.slots.running == 0)  # the job stopped while the read is still held
        assert state.read_ahead.running == 1 and not ended
        gate.set()
        await _until(lambda: state.read_ahead.running == 0)

    with caplog.at_level(logging.INFO):
        asyncio.run(run())
    assert ended == ["stopped"] and conn.status in (None, 499)
    assert state.slots.running == state.read_ahead.running == state.uploads.running == 0
    records = [r for r in caplog.records if r.name.startswith("service")]
    assert [r.levelno for r in records] == [logging.INFO], [(r.levelname, r.getMessage()) for r in records]
    gc.collect()
    assert len(made) == 1 and made[0]() is None


# ------------------------------------------------------------------ the splitter of the arriving body
_FIELDS = st.dictionaries(_name, st.text(max_size=40), max_size=4)
_FILES = st.dictionaries(st.sampled_from(["reference", "current"]), st.tuples(_name, _content), min_size=1,
                         max_size=2)


@hsettings(max_examples=150, deadline=None)
@given(fields=_FIELDS, files=_FILES, chunk=st.integers(1, 97))
def test_the_first_file_part_found_while_arriving_is_the_whole_bodys(fields, files, chunk):
    body, ctype = _encode(fields, files)
    boundary = boundary_of(ctype)
    whole = parse_multipart(body, boundary, **LIMITS)
    watch, found, buf = FirstFilePart(boundary, **LIMITS), None, bytearray(len(body))
    for n in range(chunk, len(body) + chunk, chunk):
        n = min(n, len(body))
        buf[:n] = body[:n]
        got = watch.feed(buf, n)
        if got is not None:
            found = (got, n)
            break
    if found is None:  # only when the first file is the last part: it ends with the body
        assert len(files) == 1
        return
    parts, n = found
    k = len(parts) - 1
    name, part = parts[k]
    assert isinstance(part, FilePart) and whole[k][0] == name
    assert (part.offset, bytes(part.data), part.filename) == (whole[k][1].offset, bytes(whole[k][1].data),
                                                              whole[k][1].filename)
    assert parts[:k] == whole[:k] and all(not isinstance(v, FilePart) for _, v in whole[:k])
    assert part.offset + len(part.data) + 2 <= n  # complete when it was found: its delimiter had arrived


@hsettings(max_examples=100, deadline=None)
@given(fields=_FIELDS, files=_FILES, cut=st.floats(0, 1))
def test_parsing_up_to_end_is_parsing_the_cut_body(fields, files, cut):
    body, ctype = _encode(fields, files)
    end = int(cut * len(body))
    boundary = boundary_of(ctype)

    def parse(b, **kw):
        try:
            return [(k, (v.filename, bytes(v.data), v.offset) if isinstance(v, FilePart) else v)
                    for k, v in parse_multipart(b, boundary, **LIMITS, **kw)]
        except ValueError as e:
            return str(e)

    assert parse(bytearray(body), end=end) == parse(body[:end])


def test_an_upload_file_stops_at_its_next_read_once_told():
    stop = threading.Event()
    f = UploadFile(b"0123456789", "u", stop)
    assert f.read(3) == b"012"
    stop.set()
    for call in (lambda: f.read(1), lambda: f.readline(), lambda: f.readinto(bytearray(2))):
        with pytest.raises(UploadStopped):
            call()


def test_the_read_ahead_setting():
    assert Settings().max_read_ahead == 0 and Settings(max_read_ahead=3).max_read_ahead == 3  # off by default
    assert Settings.from_env({"FEM_STRAIN_MAX_READ_AHEAD": "2"}).max_read_ahead == 2
    assert Settings.from_env({"FEM_STRAIN_MAX_READ_AHEAD": "0"}).max_read_ahead == 0
    for bad in ("-1", "x"):
        with pytest.raises(ValueError, match="FEM_STRAIN_MAX_READ_AHEAD"):
            Settings.from_env({"FEM_STRAIN_MAX_READ_AHEAD": bad})
    with pytest.raises(ValueError, match="max_read_ahead"):
        Settings(max_read_ahead=-1)


def test_a_snapshot_read_ahead_holds_its_slot_until_taken_or_dropped(monkeypatch):
    # two clients send a whole reference and stall inside the current file's part; with one read-ahead
    # slot, the first one's read ends but its snapshot (still held for its job) keeps the slot, so the
    # second is not read ahead: at most FEM_STRAIN_MAX_READ_AHEAD snapshots wait in memory. The idle
    # timeout cuts both off (408) and frees everything.
    made = _tracked(monkeypatch)
    app = create_app(Settings(max_jobs=2, max_read_ahead=1, upload_idle_s=1.0))
    state = app.state
    body = _body(BIG_REF, BIG_CUR)
    cut = _split_at(body) + 20

    def stall():
        async def gen():
            yield {"type": "http.request", "body": body[:cut], "more_body": True}
            await asyncio.sleep(3600)
            yield {"type": "http.disconnect"}
        return _Conn(gen())

    async def run():
        first = stall()
        t1 = asyncio.ensure_future(app(_scope(body), first.receive, first.send))
        await _until(lambda: made and made[0]() is not None and made[0]().finished)
        assert state.read_ahead.running == 1  # read, not yet taken: the slot is still held
        second = stall()
        t2 = asyncio.ensure_future(app(_scope(body), second.receive, second.send))
        await asyncio.wait_for(asyncio.gather(t1, t2), 60)
        await _until(lambda: state.read_ahead.running == 0)
        return first, second

    first, second = asyncio.run(run())
    assert first.status == second.status == 408 and len(made) == 1
    assert state.read_ahead.running == state.uploads.running == state.slots.running == 0
    gc.collect()
    assert made[0]() is None
