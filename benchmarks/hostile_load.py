"""Hostile load on the real service (issue 10): bombs, costly options, slow clients, disconnects, a crowd.

Starts ``fem-strain serve`` on a free **loopback** port (127.0.0.1 only) with
the limits below and runs, each with bounded loops that stop by themselves:

1. **bombs and costly options**, one request each: gzip CSV of one 16 MiB line, a
   gzip of millions of rows, a LAMMPS header declaring 2.1e7 atoms, an NPZ with an
   unused 1 GiB deflated member, a zlib VTU whose block inflates beyond its header,
   FD ``grid_shape=3000x3000``, LSQ ``k=9999`` and ``cutoff=1e9``,
   ``min_neighbours=99999999999999999999``; status, seconds, server peak RSS after;
2. **slow clients**: two sockets trickling one byte every 5 s (the campaign's
   case) while a well-behaved client sends a 1e4-particle request every 0.5 s:
   statuses and p50/p99 latency of the well-behaved requests meanwhile, and when
   the slow clients were cut off;
3. **disconnects**: clients that send a whole 1e5-particle request and close the
   socket at once; the job slots must be free again within seconds, and the log
   must hold one info line per disconnect and no traceback;
4. **crowd**: 20 concurrent 1e5-particle uploads: statuses (200, or 503 with
   Retry-After), no 500, no hang;
5. **read ahead, then stall**: four clients send a whole reference (two a valid
   1e5-particle CSV, two a gzip of 50 M rows) and stall inside the current file's
   part: each reference is read ahead (``FEM_STRAIN_MAX_READ_AHEAD``, set to MAX_JOBS
   here: off by default) under the
   request's read limits, each client is cut off with 408 by the idle timeout, and
   every slot (jobs, uploads, reads ahead) is free afterwards; the peak RSS covers it.

Goal (printed as PASS/FAIL): server peak RSS under ``MAX_JOBS x MAX_JOB_MB +
baseline`` for every input; the well-behaved requests keep getting answers (200
or 503 with Retry-After) while the slow clients are connected; zero 500s.

    python benchmarks/hostile_load.py [--json out.json] [--job-mb 768] [--quick]
"""
from __future__ import annotations

import argparse
import base64
import gzip
import io
import json
import socket
import statistics
import sys
import tempfile
import threading
import time
import zipfile
import zlib
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "service"))

import fem_strain
from fem_strain.benchmark import get_deformation, make_layout
from service_harness import running_server, warm_up  # tests/service/service_harness.py

HOST = "127.0.0.1"  # loopback only
MIB = 1 << 20


def rss_mb(pid: int, key: str = "VmHWM") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def csv_pair(n: int):
    L = make_layout("jittered", n, seed=0)
    x = get_deformation("shear_band")(L.positions)
    out = []
    for pos in (L.positions, x):
        buf = io.BytesIO()
        buf.write(b"id,x,y\n")
        buf.write("".join(f"{i},{a!r},{b!r}\n" for i, (a, b) in enumerate(pos.tolist())).encode())
        out.append(buf.getvalue())
    return out


def npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, arr in arrays.items():
            b = io.BytesIO()
            np.lib.format.write_array(b, np.asarray(arr))
            z.writestr(name + ".npy", b.getvalue())
    return buf.getvalue()


def npz_with_huge_unused_member(positions) -> bytes:
    """positions + a member declaring 1 GiB of zeros, streamed through zipfile (never held whole)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        b = io.BytesIO()
        np.lib.format.write_array(b, positions)
        z.writestr("positions.npy", b.getvalue())
        with z.open("junk.npy", "w", force_zip64=True) as fh:
            header = io.BytesIO()
            np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                          "shape": (1 << 27,)})
            fh.write(header.getvalue())
            zeros = bytes(8 * MIB)
            for _ in range(128):
                fh.write(zeros)
    return buf.getvalue()


def vtu_lying_block(positions) -> bytes:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "a.vtu"
        fem_strain.write_snapshot(fem_strain.Snapshot(positions), p)
        good = p.read_bytes()
    declared = positions.shape[0] * 24
    bomb = zlib.compress(bytes(256 * MIB), 9)
    header = base64.b64encode(np.array([1, declared, declared, len(bomb)], np.uint32).tobytes())
    start = good.index(b'Name="Points"')
    body0 = good.index(b">", start) + 1
    body1 = good.index(b"</DataArray>", body0)
    return good[:body0] + header + base64.b64encode(bomb) + good[body1:]


def post(url, ref, cur, names=("r.csv", "c.csv"), timeout=300, **data):
    t0 = time.perf_counter()
    try:
        r = httpx.post(url + "/v1/strain", files={"reference": (names[0], ref), "current": (names[1], cur)},
                       data={"fields": "J", "output": "npz", **data}, timeout=timeout)
        status, code = r.status_code, (r.json()["error"]["code"] if r.status_code >= 400 else "")
        if status == 503 and not r.headers.get("retry-after"):
            code = "503 WITHOUT Retry-After"
    except httpx.TransportError as e:
        status, code = "transport", type(e).__name__
    return status, code, time.perf_counter() - t0


def multipart(ref: bytes, cur: bytes, boundary="hostileload", names=("reference.csv", "current.csv")):
    parts = [f'--{boundary}\r\nContent-Disposition: form-data; name="fields"\r\n\r\nJ\r\n'.encode()]
    for name, fname, data in (("reference", names[0], ref), ("current", names[1], cur)):
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{fname}"\r\n'
                     "Content-Type: text/csv\r\n\r\n".encode() + data + b"\r\n")
    body = b"".join(parts) + f"--{boundary}--\r\n".encode()
    head = (f"POST /v1/strain HTTP/1.1\r\nHost: {HOST}\r\nContent-Type: multipart/form-data; boundary={boundary}"
            f"\r\nContent-Length: {len(body)}\r\n\r\n").encode()
    return head, body


def slow_client(port, head, body, every_s, stop, result):
    """Trickle one byte every ``every_s`` until the server answers or closes, or ``stop`` is set."""
    t0 = time.monotonic()
    s = socket.create_connection((HOST, port))
    s.settimeout(every_s)
    s.sendall(head)
    answer = b""
    try:
        for k in range(len(body)):
            if stop.is_set():
                break
            try:
                s.sendall(body[k:k + 1])
            except OSError:
                break
            try:
                chunk = s.recv(65536)
                if not chunk:
                    break
                answer += chunk
                break
            except TimeoutError:
                continue
    finally:
        s.close()
    status = answer.split(b" ", 2)[1].decode() if answer.startswith(b"HTTP/") else "closed"
    result.append({"status": status, "after_s": round(time.monotonic() - t0, 1)})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--max-jobs", type=int, default=2)
    p.add_argument("--job-mb", type=float, default=768, help="FEM_STRAIN_MAX_JOB_MB of the server")
    p.add_argument("--idle-s", type=float, default=10, help="FEM_STRAIN_UPLOAD_IDLE_S of the server")
    p.add_argument("--slow-every-s", type=float, default=5.0, help="seconds between the slow clients' bytes")
    p.add_argument("--crowd", type=int, default=20)
    p.add_argument("--quick", action="store_true", help="smaller crowd and uploads (1e4), shorter slow phase")
    p.add_argument("--json", dest="json_path")
    args = p.parse_args(argv)
    big_n = 10_000 if args.quick else 100_000
    crowd = 6 if args.quick else args.crowd
    env = {"FEM_STRAIN_MAX_JOBS": str(args.max_jobs), "FEM_STRAIN_MAX_JOB_MB": str(args.job_mb),
           "FEM_STRAIN_MAX_UPLOAD_MB": "64", "FEM_STRAIN_UPLOAD_IDLE_S": str(args.idle_s),
           "FEM_STRAIN_MAX_JOB_S": "120", "FEM_STRAIN_RETRY_AFTER_S": "1",
           # (off by default) on here, so that every case also runs through the read ahead
           "FEM_STRAIN_MAX_READ_AHEAD": str(args.max_jobs)}
    report = {"settings": env, "bombs": [], "host": HOST}
    small_ref, small_cur = csv_pair(10_000)
    big_ref, big_cur = csv_pair(big_n)
    pos = make_layout("jittered", 2000, seed=1).positions

    with tempfile.TemporaryDirectory() as tmp, running_server(env=env, host=HOST, args=("--log-level", "info"),
                                                              log_path=Path(tmp) / "server.log") as srv:
        pid = srv.process.pid
        warm_up(srv.url, methods=("fem", "fd", "lsq"), plot=False)
        post(srv.url, small_ref, small_cur)
        baseline = rss_mb(pid, "VmRSS")
        report["baseline_rss_mb"] = baseline
        print(f"server pid {pid} on {srv.url}; baseline RSS after warm-up {baseline:.0f} MB", flush=True)

        # ---------------------------------------------------------------- 1. bombs and costly options
        lam_head = b"ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\n21000000\nITEM: ATOMS id x y\n"
        cases = [
            ("gzip CSV, one 16 MiB line", gzip.compress(b"id,x,y\n" + b"1," * (8 * MIB) + b"\n"), small_cur,
             ("r.csv.gz", "c.csv"), {}),
            ("gzip CSV, 50 M rows", gzip.compress(b"id,x,y\n" + b"0,0,0\n" * 50_000_000, 1), small_cur,
             ("r.csv.gz", "c.csv"), {}),
            ("gzip dump declaring 2.1e7 atoms", gzip.compress(lam_head + b"1 0 0\n" * 100_000), small_cur,
             ("r.dump.gz", "c.csv"), {}),
            ("NPZ with unused 1 GiB member", npz_with_huge_unused_member(pos), npz_bytes(positions=pos),
             ("r.npz", "c.npz"), {}),
            ("VTU zlib block inflating 256 MiB", vtu_lying_block(pos), small_cur, ("r.vtu", "c.csv"), {}),
            ("fd grid_shape=3000x3000", small_ref, small_cur, ("r.csv", "c.csv"),
             {"method": "fd", "grid_shape": "3000x3000"}),
            ("fd 1500x1500 kdtree k=30", small_ref, small_cur, ("r.csv", "c.csv"),
             {"method": "fd", "grid_shape": "1500x1500", "knn": "kdtree", "k": "30"}),
            ("lsq k=9999 (1e4 particles)", small_ref, small_cur, ("r.csv", "c.csv"), {"method": "lsq", "k": "9999"}),
            ("lsq cutoff=1e9 (1e5 particles)", big_ref, big_cur, ("r.csv", "c.csv"),
             {"method": "lsq", "cutoff": "1e9"}),
            ("lsq min_neighbours=1e20", small_ref, small_cur, ("r.csv", "c.csv"),
             {"method": "lsq", "min_neighbours": "99999999999999999999"}),
        ]
        for name, ref, cur, names, opts in cases:
            status, code, dt = post(srv.url, ref, cur, names, **opts)
            row = {"case": name, "upload_kb": round((len(ref) + len(cur)) / 1024), "status": status, "code": code,
                   "seconds": round(dt, 2), "peak_rss_mb": round(rss_mb(pid))}
            report["bombs"].append(row)
            print(f"  {name:<36} {row['upload_kb']:>8} KB -> {status} {code:<20} {dt:6.2f} s  "
                  f"peak RSS {row['peak_rss_mb']} MB", flush=True)

        # ---------------------------------------------------------------- 2. slow clients
        head, body = multipart(small_ref, small_cur)
        stop, slow_results = threading.Event(), []
        slow = [threading.Thread(target=slow_client, args=(srv.port, head, body, args.slow_every_s, stop,
                                                            slow_results)) for _ in range(2)]
        for t in slow:
            t.start()
        time.sleep(1.0)
        good, t_end = [], time.monotonic() + (15 if args.quick else max(3 * args.idle_s, 30))
        while time.monotonic() < t_end and len(good) < 200:
            status, code, dt = post(srv.url, small_ref, small_cur, timeout=60)
            good.append((status, dt))
            time.sleep(0.5)
        stop.set()
        for t in slow:
            t.join(2 * args.slow_every_s + 5)
        lat = [dt for s, dt in good if s == 200]
        report["slow_clients"] = {
            "slow": slow_results, "well_behaved": len(good),
            "statuses": {str(s): sum(1 for g in good if g[0] == s) for s in {g[0] for g in good}},
            "p50_s": statistics.median(lat) if lat else None,
            "p99_s": float(np.percentile(lat, 99)) if lat else None}
        print(f"  slow clients: {slow_results}; well-behaved requests meanwhile: "
              f"{report['slow_clients']['statuses']}, p50 {report['slow_clients']['p50_s']:.3f} s, "
              f"p99 {report['slow_clients']['p99_s']:.3f} s", flush=True)

        # ---------------------------------------------------------------- 3. disconnects
        head, body = multipart(big_ref, big_cur)
        freed = []
        for _ in range(4):  # one after the other, so that each one finds a free job slot
            s = socket.create_connection((HOST, srv.port))
            s.sendall(head + body)
            s.close()  # gone at once: during the upload or the first stages of its job
            t0 = time.monotonic()
            time.sleep(0.05)
            while time.monotonic() - t0 < 60:
                if httpx.get(srv.url + "/healthz", timeout=10).json()["jobs"]["running"] == 0:
                    freed.append(time.monotonic() - t0)
                    break
                time.sleep(0.05)
        freed_after = max(freed) if len(freed) == 4 else None
        report["disconnects"] = {"clients": 4, "slots_free_after_s": [round(f, 2) for f in freed]}
        print(f"  disconnects: 4 clients gone; job slots free again after {report['disconnects']['slots_free_after_s']} s",
              flush=True)

        # ---------------------------------------------------------------- 4. crowd
        results = []

        def one():
            results.append(post(srv.url, big_ref, big_cur, timeout=600))

        threads = [threading.Thread(target=one) for _ in range(crowd)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(900)
        wall = time.perf_counter() - t0
        statuses = {}
        for s, code, _ in results:
            statuses[f"{s} {code}".strip()] = statuses.get(f"{s} {code}".strip(), 0) + 1
        lat = [dt for s, _, dt in results if s == 200]
        report["crowd"] = {"clients": crowd, "particles": big_n, "statuses": statuses, "wall_s": round(wall, 1),
                           "p50_s": statistics.median(lat) if lat else None,
                           "p99_s": float(np.percentile(lat, 99)) if lat else None}
        print(f"  crowd: {crowd} x {big_n} particles at once -> {statuses} in {wall:.1f} s", flush=True)

        # ---------------------------------------------------------------- 5. read ahead, then stall
        # the first file of an upload is read while the rest arrives (FEM_STRAIN_MAX_READ_AHEAD, on here):
        # clients that send a whole reference (a valid 1e5-particle one, or a bomb) and then stall
        # inside the current file's part hold a read ahead each until the idle timeout cuts them off
        bomb = gzip.compress(b"id,x,y\n" + b"0,0,0\n" * 50_000_000, 1)
        stalled = []
        for ref, names in ((big_ref, ("r.csv", "c.csv")), (bomb, ("r.csv.gz", "c.csv")),
                           (big_ref, ("r.csv", "c.csv")), (bomb, ("r.csv.gz", "c.csv"))):
            h, b = multipart(ref, big_cur, names=names)
            s = socket.create_connection((HOST, srv.port))
            s.settimeout(3 * args.idle_s + 30)
            s.sendall(h + b[:b.index(b'name="current"') + 200])  # the reference whole, the current just begun
            stalled.append(s)
            time.sleep(0.3)
        ahead_seen = max(httpx.get(srv.url + "/healthz", timeout=10).json()["read_ahead"]["running"]
                         for _ in range(3))
        answers = []
        for s in stalled:
            try:
                data = s.recv(65536)
                answers.append(data.split(b" ", 2)[1].decode() if data.startswith(b"HTTP/") else "closed")
            except OSError as e:
                answers.append(type(e).__name__)
            s.close()
        health = httpx.get(srv.url + "/healthz", timeout=10).json()
        report["read_ahead_stall"] = {"clients": len(stalled), "answers": answers,
                                      "read_ahead_running_seen": ahead_seen,
                                      "after": {k: health[k]["running"] for k in ("jobs", "uploads", "read_ahead")},
                                      "peak_rss_mb": round(rss_mb(pid))}
        print(f"  read ahead then stall: {len(stalled)} clients (2 x 1e5 CSV, 2 x gzip 50 M rows) -> {answers}; "
              f"read-ahead slots seen in use {ahead_seen}, afterwards {report['read_ahead_stall']['after']}; "
              f"peak RSS {report['read_ahead_stall']['peak_rss_mb']} MB", flush=True)

        report["peak_rss_mb"] = rss_mb(pid)
        time.sleep(0.5)
        log_text = (Path(tmp) / "server.log").read_text(errors="replace")
    report["log"] = {"tracebacks": log_text.count("Traceback"), "internal_errors": log_text.count("internal error"),
                     "disconnect_lines": log_text.count("disconnected"),
                     "status_500": log_text.count('" 500')}
    bound = args.max_jobs * args.job_mb + baseline
    all_statuses = [b["status"] for b in report["bombs"]] + [s for s, _ in good] + [s for s, _, _ in results]
    n500 = sum(1 for s in all_statuses if s == 500) + report["log"]["status_500"]
    checks = {
        f"peak RSS {report['peak_rss_mb']:.0f} MB < MAX_JOBS x MAX_JOB_MB + baseline = {bound:.0f} MB":
            report["peak_rss_mb"] < bound,
        "well-behaved requests answered (200 or 503+Retry-After) while slow clients connected":
            bool(good) and all(s in (200, 503) for s, _ in good),
        "zero 500s, no transport errors": n500 == 0 and "transport" not in all_statuses,
        "no traceback in the server log": report["log"]["tracebacks"] == 0,
        "job slots freed after disconnects": freed_after is not None,
        "one info line per disconnect": report["log"]["disconnect_lines"] >= report["disconnects"]["clients"],
        "stalled uploads after a read ahead cut off with 408, every slot free afterwards":
            all(a == "408" for a in report["read_ahead_stall"]["answers"])
            and not any(report["read_ahead_stall"]["after"].values()),
    }
    report["checks"] = checks
    print(f"\nlog: {report['log']}")
    for text, ok in checks.items():
        print(f"{'PASS' if ok else 'FAIL'}  {text}")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=2, default=str))
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
