"""Limits of the service: request size (honest, absent and lying Content-Length), particle count,
bounded concurrent jobs (503 + Retry-After) and /healthz answering while a job runs.

The size tests drive the ASGI app directly with a counting ``receive`` so that
"refused before the whole body is read" is measured, not assumed.
"""
from __future__ import annotations

import asyncio
import os
import platform
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import fem_strain
from service.app import create_app
from service.config import Settings

LIMIT = 256 * 1024
CHUNK = 64 * 1024
BOUNDARY = "XyZbOuNdArY"
PART_HEAD = (f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="reference"; filename="r.csv"\r\n'
             "Content-Type: text/csv\r\n\r\nid,x,y\n").encode()
SQ = b"id,x,y\n0,0,0\n1,1,0\n2,0,1\n3,1,1\n"


def _scope(headers):
    return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
            "scheme": "http", "path": "/v1/strain", "raw_path": b"/v1/strain", "query_string": b"",
            "root_path": "", "headers": headers, "client": ("127.0.0.1", 5000), "server": ("127.0.0.1", 80)}


def _drive(app, headers, n_chunks):
    """Run one request through the ASGI app; the body is PART_HEAD then n_chunks of CHUNK bytes.
    Returns (status, json body, number of body messages the app pulled)."""
    pulled = 0
    sent = []

    async def receive():
        nonlocal pulled
        if pulled > n_chunks:
            return {"type": "http.request", "body": b"", "more_body": False}
        body = PART_HEAD if pulled == 0 else b"1,2,3\n" * (CHUNK // 6)
        pulled += 1
        return {"type": "http.request", "body": body, "more_body": True}

    async def send(message):
        sent.append(message)

    asyncio.run(app(_scope(headers), receive, send))
    start = next(m for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    import json

    return start["status"], json.loads(body), pulled


@pytest.fixture(scope="module")
def small_app():
    return create_app(Settings(max_upload_bytes=LIMIT, max_particles=100, max_jobs=1, retry_after_s=7))


def _ctype():
    return (b"content-type", f"multipart/form-data; boundary={BOUNDARY}".encode())


def test_honest_content_length_over_the_limit_is_refused_unread(small_app):
    status, body, pulled = _drive(small_app, [_ctype(), (b"content-length", str(10**12).encode())], 10**6)
    assert status == 413 and body["error"]["code"] == "payload_too_large"
    assert str(LIMIT) in body["error"]["message"] or "0.25 MiB" in body["error"]["message"]
    assert body["error"]["detail"] == {"limit_bytes": LIMIT}
    assert pulled == 0  # not a single body message was read


def test_absent_content_length_is_cut_while_streaming(small_app):
    status, body, pulled = _drive(small_app, [_ctype()], 10**4)  # ~640 MB offered, chunked
    assert status == 413 and body["error"]["code"] == "payload_too_large"
    assert pulled <= LIMIT // CHUNK + 2  # stopped one chunk past the limit


def test_lying_content_length_is_cut_while_streaming(small_app):
    status, body, pulled = _drive(small_app, [_ctype(), (b"content-length", b"1000")], 10**4)
    assert status == 413 and body["error"]["code"] == "payload_too_large"
    assert pulled <= LIMIT // CHUNK + 2


def test_body_under_the_limit_passes_the_counter(small_app):
    # a few chunks, under the limit: the request reaches the route (422: the current file is missing)
    status, body, pulled = _drive(small_app, [_ctype()], 2)
    assert status == 422 and body["error"]["code"] == "missing_field"


def test_testclient_over_the_limit(small_app, make_client):
    c = make_client(small_app)
    big = b"id,x,y\n" + b"0,0,0\n" * (LIMIT // 6 + 10)
    r = c.post("/v1/strain", files={"reference": ("r.csv", big), "current": ("c.csv", SQ)})
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"

    def gen():  # chunked: httpx sends no Content-Length for a generator (TestClient buffers it;
        for _ in range(64):  # the bound on what is read is measured in the ASGI-level tests above)
            yield b"x" * CHUNK

    r = c.post("/v1/strain", content=gen(), headers={"content-type": f"multipart/form-data; boundary={BOUNDARY}"})
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"


def test_too_many_particles_is_413_with_the_limit(small_app, make_client):
    c = make_client(small_app)
    rows = "".join(f"{i},{i % 11},{i // 11}\n" for i in range(150))
    text = ("id,x,y\n" + rows).encode()
    r = c.post("/v1/strain", files={"reference": ("r.csv", text), "current": ("c.csv", text)})
    assert r.status_code == 413, r.text
    e = r.json()["error"]
    assert e["code"] == "too_many_particles" and "150 particles, more than the limit of 100" in e["message"], e
    assert "at most 100" in e["message"] and "FEM_STRAIN_MAX_PARTICLES" in e["message"]
    assert e["detail"]["limit"] == 100


def test_busy_server_answers_503_and_healthz_stays_up(monkeypatch, make_client):
    app = create_app(Settings(max_jobs=1, retry_after_s=7))
    gate = threading.Event()
    entered = threading.Event()
    real = fem_strain.compute_strain

    def slow(*args, **kwargs):  # a "large job": blocks its worker thread until released
        entered.set()
        assert gate.wait(30)
        return real(*args, **kwargs)

    monkeypatch.setattr(fem_strain, "compute_strain", slow)
    files = {"reference": ("r.csv", SQ), "current": ("c.csv", SQ)}
    c = make_client(app)
    first = {}
    t = threading.Thread(target=lambda: first.setdefault("r", c.post("/v1/strain", files=files, data={"fields": "J"})))
    t.start()
    try:
        assert entered.wait(30)
        # the job runs in a worker thread: the event loop still serves health checks
        h = c.get("/healthz")
        assert h.status_code == 200 and h.json()["jobs"] == {"running": 1, "max": 1, "rejected": 0}
        r = c.post("/v1/strain", files=files)
        assert r.status_code == 503 and r.headers["retry-after"] == "7"
        assert r.json()["error"]["code"] == "busy" and r.json()["error"]["detail"]["max_jobs"] == 1
        r = c.post("/v1/strain/plot", files=files)
        assert r.status_code == 503
        assert c.get("/healthz").json()["jobs"]["rejected"] == 2
    finally:
        gate.set()
        t.join(30)
    assert first["r"].status_code == 200, first["r"].text
    np.testing.assert_allclose(first["r"].json()["fields"]["J"], 1.0)
    # the slot is released: the next job runs
    assert c.post("/v1/strain", files=files, data={"fields": "J"}).status_code == 200
    assert c.get("/healthz").json()["jobs"]["running"] == 0


def test_slot_is_released_after_failures(make_client):
    app = create_app(Settings(max_jobs=1))
    c = make_client(app)
    for _ in range(3):
        r = c.post("/v1/strain", files={"reference": ("r.csv", b"garbage"), "current": ("c.csv", SQ)})
        assert r.status_code == 422
    r = c.post("/v1/strain", files={"reference": ("r.csv", SQ), "current": ("c.csv", SQ)}, data={"fields": "J"})
    assert r.status_code == 200
    assert c.get("/healthz").json()["jobs"]["running"] == 0


def test_a_trickling_upload_times_out_and_frees_its_slot():
    app = create_app(Settings(max_jobs=1, upload_timeout_s=0.5))
    pulled = 0
    sent = []

    async def receive():  # one chunk, then nothing more for a long time
        nonlocal pulled
        pulled += 1
        if pulled == 1:
            return {"type": "http.request", "body": PART_HEAD, "more_body": True}
        await asyncio.sleep(30)
        return {"type": "http.disconnect"}

    async def send(message):
        sent.append(message)

    async def run():
        t0 = time.monotonic()
        await app(_scope([_ctype()]), receive, send)
        return time.monotonic() - t0

    took = asyncio.run(run())
    assert took < 20  # the request was abandoned, not waited for (generous bound: no timing claim)
    start = next(m for m in sent if m["type"] == "http.response.start")
    assert start["status"] == 408
    assert app.state.slots.running == 0


def test_settings_from_environment():
    s = Settings.from_env({"FEM_STRAIN_MAX_UPLOAD_MB": "0.5", "FEM_STRAIN_MAX_PARTICLES": "1000",
                           "FEM_STRAIN_MAX_JOBS": "3", "FEM_STRAIN_RETRY_AFTER_S": "2"})
    assert (s.max_upload_bytes, s.max_particles, s.max_jobs, s.retry_after_s) == (512 * 1024, 1000, 3, 2)
    d = Settings.from_env({})
    assert (d.max_upload_bytes, d.max_particles, d.max_jobs) == (256 * 1024 * 1024, 1_000_000, 2)
    with pytest.raises(ValueError, match="FEM_STRAIN_MAX_JOBS"):
        Settings.from_env({"FEM_STRAIN_MAX_JOBS": "many"})
    assert Settings.from_env({"FEM_STRAIN_UPLOAD_TIMEOUT_S": "2.5"}).upload_timeout_s == 2.5
    with pytest.raises(ValueError, match="FEM_STRAIN_MAX_PARTICLES"):
        Settings.from_env({"FEM_STRAIN_MAX_PARTICLES": "0"})
    # the job budgets: from the environment, else half the machine's memory per job slot; upload slots
    # 2 x MAX_JOBS + 2 (a job slot is only taken once an upload is complete)
    j = Settings.from_env({"FEM_STRAIN_MAX_JOB_MB": "64", "FEM_STRAIN_MAX_JOB_S": "7.5", "FEM_STRAIN_MAX_JOBS": "3"})
    assert (j.max_job_bytes, j.max_job_s, j.max_uploads) == (64 * 1024 * 1024, 7.5, 8)
    from service.config import machine_memory_bytes

    assert d.max_job_bytes == machine_memory_bytes() // 2 // d.max_jobs and d.max_job_s == 120.0
    assert d.read_limits().max_decompressed_bytes == min(4 * d.max_upload_bytes, d.max_job_bytes)
    with pytest.raises(ValueError, match="FEM_STRAIN_MAX_JOB_MB"):
        Settings.from_env({"FEM_STRAIN_MAX_JOB_MB": "-1"})
    assert d.stream_responses is True
    assert Settings.from_env({"FEM_STRAIN_STREAM_RESPONSES": "0"}).stream_responses is False
    with pytest.raises(ValueError, match="FEM_STRAIN_STREAM_RESPONSES.*0 or 1"):
        Settings.from_env({"FEM_STRAIN_STREAM_RESPONSES": "sometimes"})


def test_the_server_process_uses_one_malloc_arena_unless_the_operator_chose(monkeypatch):
    from service.server import one_malloc_arena

    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    assert one_malloc_arena() is False and os.environ["MALLOC_ARENA_MAX"] == "4"  # left as set
    monkeypatch.delenv("MALLOC_ARENA_MAX")
    applied = one_malloc_arena()
    assert os.environ["MALLOC_ARENA_MAX"] == "1"  # for uvicorn's worker processes
    assert applied is (platform.libc_ver()[0] == "glibc")


def test_the_server_copies_without_rep_movsb_on_amd_unless_the_operator_chose(monkeypatch):
    # glibc's tunable is read at start-up only: fem-strain serve re-executes itself in this environment
    from service.server import fast_copies_env

    amd = dict(vendor="AuthenticAMD", machine="x86_64", libc="glibc")
    off = "glibc.cpu.x86_rep_movsb_threshold=1099511627776"  # 2**40: above any copy
    assert fast_copies_env({"PATH": "/bin"}, **amd) == {"PATH": "/bin", "GLIBC_TUNABLES": off}
    assert fast_copies_env({"GLIBC_TUNABLES": "glibc.malloc.check=0"}, **amd)["GLIBC_TUNABLES"] == \
        "glibc.malloc.check=0:" + off  # the operator's other tunables kept
    assert fast_copies_env({"GLIBC_TUNABLES": "glibc.malloc.check=0:glibc.cpu.x86_rep_movsb_threshold=2112"},
                           **amd) is None  # the operator's choice (and no second re-execution)
    assert fast_copies_env({}, vendor="GenuineIntel", machine="x86_64", libc="glibc") is None  # not measured there
    assert fast_copies_env({}, vendor="AuthenticAMD", machine="aarch64", libc="glibc") is None
    assert fast_copies_env({}, vendor="AuthenticAMD", machine="x86_64", libc="") is None  # musl: no such tunable
    # only the server's own command line is run again (a program calling serve_main itself is left alone)
    import sys

    from service.server import _own_command_line

    monkeypatch.setattr(sys, "argv", ["/venv/bin/fem-strain", "serve", "--port", "9000"])
    assert _own_command_line(["--port", "9000"]) and _own_command_line(None)
    assert not _own_command_line(["--port", "9001"])
    monkeypatch.setattr(sys, "argv", ["/venv/bin/fem-strain", "serve"])
    assert _own_command_line([])
    monkeypatch.setattr(sys, "argv", ["my_script.py"])
    assert not _own_command_line([]) and not _own_command_line(["--port", "1"])
    ld_so = Path("/lib64/ld-linux-x86-64.so.2")
    if ld_so.exists() and platform.libc_ver()[0] == "glibc":  # glibc itself reads the value as meant
        import subprocess

        out = subprocess.run([str(ld_so), "--list-tunables"], env={"GLIBC_TUNABLES": off}, capture_output=True,
                             text=True).stdout
        assert "glibc.cpu.x86_rep_movsb_threshold: 0x10000000000 " in out, out


_FAULTS_AFTER_FREE = """
import resource, sys
sys.path.insert(0, sys.argv[1])
if sys.argv[2] == "1":
    from service.server import keep_freed_memory
    assert keep_freed_memory()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
block = b"x" * (24 << 20)  # a response-sized body, every page written
del block
f0 = faults()
block = b"y" * (24 << 20)  # the next request's
print(faults() - f0)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")
def test_the_server_reuses_freed_memory_without_page_faults(monkeypatch):
    # a body freed and allocated again: by default glibc returns it to the kernel and the new one
    # page-faults on every 4 KiB page; keep_freed_memory() keeps it (what made reads in the
    # server slower than in a fresh process)
    import subprocess
    import sys

    for var in ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_"):
        monkeypatch.delenv(var, raising=False)
    root = str(Path(__file__).resolve().parents[2])
    default, kept = (int(subprocess.run([sys.executable, "-c", _FAULTS_AFTER_FREE, root, flag], check=True,
                                        capture_output=True, text=True).stdout) for flag in ("0", "1"))
    pages = (24 << 20) // 4096
    assert default > pages // 2 and kept < pages // 20, (default, kept)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "1000")
    from service.server import keep_freed_memory

    assert keep_freed_memory() is False and os.environ["MALLOC_TRIM_THRESHOLD_"] == "1000"  # left as set
