"""The real server: ``fem-strain serve`` (uvicorn) in a subprocess on a free loopback port,
real files written by ``fem_strain.write_snapshot``, a real HTTP client (httpx, raw sockets, curl)."""
from __future__ import annotations

import io
import select
import shutil
import socket
import subprocess
import threading
import time

import httpx
import numpy as np
import pytest

import fem_strain
from fem_strain.benchmark import get_deformation, make_layout
from service_harness import running_server, warm_up

A = np.array([[1.1, 0.25], [0.0, 0.9]])


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    log = tmp_path_factory.mktemp("srv") / "server.log"
    with running_server(env={"FEM_STRAIN_MAX_JOBS": "1", "FEM_STRAIN_MAX_UPLOAD_MB": "24",
                             "FEM_STRAIN_RETRY_AFTER_S": "3"}, log_path=log) as srv:
        warm_up(srv.url)  # numba's first compile (cold cache) happens here, not under the tests' timeouts
        yield srv
    assert srv.process.returncode == 0, log.read_text()[-2000:]  # SIGINT: a clean uvicorn shutdown


@pytest.fixture(scope="module")
def dumps(tmp_path_factory):
    d = tmp_path_factory.mktemp("dumps")
    L = make_layout("packing", 2000, seed=2)
    fem_strain.write_snapshot(fem_strain.Snapshot(L.positions, radius=L.radius), d / "reference.dump")
    fem_strain.write_snapshot(fem_strain.Snapshot(L.positions @ A.T, radius=L.radius), d / "snapshot_0001.dump")
    return d


@pytest.fixture(scope="module")
def big(tmp_path_factory):
    """1e5 particles as LAMMPS text (~6 MB): a job that takes a while."""
    d = tmp_path_factory.mktemp("big")
    L = make_layout("jittered", 100_000, seed=0)
    x = get_deformation("shear_band")(L.positions)
    fem_strain.write_snapshot(fem_strain.Snapshot(L.positions), d / "ref.dump")
    fem_strain.write_snapshot(fem_strain.Snapshot(x), d / "cur.dump")
    return (d / "ref.dump").read_bytes(), (d / "cur.dump").read_bytes(), len(L.positions)


def _files(d):
    return {"reference": ("reference.dump", (d / "reference.dump").read_bytes()),
            "current": ("snapshot_0001.dump", (d / "snapshot_0001.dump").read_bytes())}


def test_real_server_computes_strain(server, dumps):
    r = httpx.post(server.url + "/v1/strain", files=_files(dumps), data={"fields": "F,J"}, timeout=60)
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["n_particles"] == 2000
    F = np.array(doc["fields"]["F"], dtype=float)
    ok = np.array(doc["valid"])
    np.testing.assert_allclose(F[ok], np.tile(A.ravel(), (ok.sum(), 1)), atol=1e-8)
    np.testing.assert_allclose(np.array(doc["fields"]["J"], dtype=float)[ok], np.linalg.det(A), atol=1e-8)
    r = httpx.post(server.url + "/v1/strain", files=_files(dumps), data={"fields": "J"},
                   headers={"Accept": "application/x-npz"}, timeout=60)
    with np.load(io.BytesIO(r.content), allow_pickle=False) as z:
        assert z["ids"].shape == (2000,)
    r = httpx.post(server.url + "/v1/strain/plot", files=_files(dumps), data={"field": "E12"}, timeout=60)
    assert r.status_code == 200 and r.content.startswith(b"\x89PNG")
    assert httpx.get(server.url + "/v1/formats").status_code == 200
    assert httpx.get(server.url + "/docs").status_code == 200


def test_real_server_runs_in_the_fast_copies_environment(server):
    # fem-strain serve re-executed itself (same pid) with glibc's memcpy tunable where it applies
    import os
    from pathlib import Path

    from service.server import fast_copies_env

    raw = Path(f"/proc/{server.process.pid}/environ").read_bytes().split(b"\0")
    environ = dict(item.decode().split("=", 1) for item in raw if b"=" in item)
    expected = fast_copies_env(dict(os.environ))  # (None: not an AMD x86-64 glibc, or already chosen here)
    wanted = os.environ.get("GLIBC_TUNABLES") if expected is None else expected["GLIBC_TUNABLES"]
    assert environ.get("GLIBC_TUNABLES") == wanted


def test_real_server_refuses_a_huge_declared_body_without_reading_it(server):
    # headers only: a server waiting for the body would never answer
    with socket.create_connection((server.host, server.port), timeout=10) as s:
        s.sendall(b"POST /v1/strain HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                  b"Content-Length: 1000000000000\r\n\r\n")
        reply = b""
        while part := s.recv(65536):  # "connection: close": read to the end
            reply += part
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
    assert b'"payload_too_large"' in reply


def test_real_server_cuts_a_chunked_upload_over_the_limit(server):
    chunk = b"0,0,0\n" * 10922  # ~64 KiB
    frame = f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n"
    head = b'--b\r\nContent-Disposition: form-data; name="reference"; filename="r.csv"\r\n\r\n'
    offered = 256 * 1024 * 1024  # 256 MiB offered (chunked, no Content-Length) against a limit of 24 MiB
    sent, reply = 0, b""
    deadline = time.monotonic() + 60
    with socket.create_connection((server.host, server.port), timeout=30) as s:
        s.sendall(b"POST /v1/strain HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n"
                  b"Content-Type: multipart/form-data; boundary=b\r\n\r\n"
                  + f"{len(head):x}\r\n".encode() + head + b"\r\n")
        s.setblocking(False)
        while sent < offered and time.monotonic() < deadline:
            readable, writable, _ = select.select([s], [s], [], 2)
            if readable:
                break
            if writable:
                try:
                    sent += s.send(frame)
                except (BlockingIOError, InterruptedError):
                    continue
                except (BrokenPipeError, ConnectionResetError):
                    break
        s.setblocking(True)
        s.settimeout(10)
        try:
            while True:  # the server closes the connection after the 413
                part = s.recv(65536)
                if not part:
                    break
                reply += part
        except (TimeoutError, ConnectionResetError):
            pass
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
    assert b'"payload_too_large"' in reply
    assert sent < 128 * 1024 * 1024  # answered long before the offered body was sent


def test_healthz_answers_while_a_large_job_runs_and_overload_is_503(server, big, dumps):
    done = {}

    def job():
        done["r"] = httpx.post(server.url + "/v1/strain", timeout=300,
                               files={"reference": ("ref.dump", big[0]), "current": ("cur.dump", big[1])},
                               data={"fields": "E12,J"})

    t = threading.Thread(target=job)
    t.start()
    seen_running, busy = 0, []
    try:
        while t.is_alive():
            h = httpx.get(server.url + "/healthz", timeout=10)
            assert h.status_code == 200
            if h.json()["jobs"]["running"] >= 1:
                seen_running += 1
                r = httpx.post(server.url + "/v1/strain", files=_files(dumps), data={"fields": "J"}, timeout=60)
                if r.status_code == 503:
                    busy.append(r)
                else:
                    assert r.status_code == 200, r.text  # only if the large job had just finished
            time.sleep(0.02)
    finally:
        t.join(300)
    assert done["r"].status_code == 200, done["r"].text[:300]
    assert done["r"].json()["n_particles"] == big[2]
    assert seen_running >= 1, "no health check was answered during the large job"
    assert busy, "a second job beyond FEM_STRAIN_MAX_JOBS=1 was not refused"
    assert busy[0].headers["retry-after"] == "3" and busy[0].json()["error"]["code"] == "busy"
    assert httpx.get(server.url + "/healthz").json()["status"] == "ok"


README_MAKE_FILES = ("import fem_strain as fs; from fem_strain.benchmark import make_layout, get_deformation; "
                     "L = make_layout('packing', 5000); "
                     "fs.write_snapshot(fs.Snapshot(L.positions, radius=L.radius), 'reference.dump'); "
                     "fs.write_snapshot(fs.Snapshot(get_deformation('shear_band')(L.positions), radius=L.radius), "
                     "'snapshot_0001.dump')")
README_CURL = ("curl -sS -F reference=@reference.dump -F current=@snapshot_0001.dump -F fields=E12,J "
               "-F output=csv -o strain.csv {url}/v1/strain")
README_CURL_PLOT = "curl -sS -F reference=@reference.dump -F current=@snapshot_0001.dump -F field=E12 -o e12.png {url}/v1/strain/plot"


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl not installed")
def test_readme_curl_examples_work_as_written(server, tmp_path):
    import sys

    dumps = tmp_path
    subprocess.run([sys.executable, "-c", README_MAKE_FILES], cwd=dumps, check=True, timeout=120)
    for cmd, out in ((README_CURL, "strain.csv"), (README_CURL_PLOT, "e12.png")):
        subprocess.run(cmd.format(url=server.url), shell=True, cwd=dumps, check=True, timeout=120)
        data = (dumps / out).read_bytes()
        if out.endswith(".csv"):
            header = data.split(b"\n", 1)[0].decode().split(",")
            assert header[:5] == ["id", "X", "Y", "x", "y"] and "E12" in header and "J" in header
            assert data.count(b"\n") == 1 + fem_strain.read_snapshot(dumps / "reference.dump").n_particles
        else:
            assert data.startswith(b"\x89PNG")
    r = subprocess.run(f"curl -sS -F reference=@reference.dump -F current=@reference.dump -F method=nope "
                       f"{server.url}/v1/strain", shell=True, cwd=dumps, capture_output=True, timeout=60)
    assert b'"code":"invalid_input"' in r.stdout and b"unknown method" in r.stdout
