"""Load benchmark of the strain service on loopback.

Starts the real server (``fem-strain serve``) on a free loopback port and, for
1e4 and 1e5 particles (a jittered layout under the ``shear_band``
deformation, LAMMPS text dumps by default):

1. **overhead**: median latency of sequential requests against the library doing
   the same work in this process on the same bytes (read both files from memory,
   ``compute_strain``, write the same output with the writer the service uses:
   ``service.stream.write_npz`` of ``npz_arrays`` for NPZ (the bytes of ``to_npz``,
   without numpy.savez's copies), ``to_vtu`` / ``to_csv`` into the list of pieces
   the service sends, or the service's JSON encoder), and against ``compute_strain``
   alone. This process allocates as the server does (one malloc arena, freed memory
   kept: ``service.server.one_malloc_arena`` / ``keep_freed_memory``, applied at start
   and inherited by the servers started here), so neither side pays page faults the
   other does not, and with the server's memcpy setting (``service.server.exec_with_fast_copies``:
   this process re-executes itself with it); the minor page faults of each library stage are recorded. Both sides are warmed up first, so both reuse the cached FEM mesh of the
   reference on every repeat (``--cold-mesh`` turns the cache off on both sides);
   the upload body is built before the clock starts, as the library's input bytes
   are. ``--floor`` also times the same upload and a reply of the same size
   through a bare uvicorn app that does no work. The requests are sent with the standard
   library's ``http.client`` (like curl, it reads a body with a few large reads;
   ``--client httpx`` uses httpx, whose pure-Python HTTP/1.1 reader alone takes
   ~40 ms more for a 17 MB response on this machine: a cost of that client, not
   of the service);
2. **load**: N requests from a bounded async httpx client at concurrency
   ``MAX_JOBS``: requests/s, p50/p99 latency;
3. **overload**: the same at 4x the job limit without retrying: the excess must be
   ``503`` with ``Retry-After``, never a crash (health is checked afterwards);

and reports the server's peak RSS (VmHWM). Prints a table; ``--json PATH`` writes
the numbers.

    python benchmarks/service_load.py [--quick] [--overhead-only] [--outputs npz,json,vtu,csv] [--floor]
                                      [--cold-mesh] [--json out.json]
"""
from __future__ import annotations

import argparse
import asyncio
import http.client
import io
import json
import os
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "service"))
# same OpenMP policy as the server (service.jobs) for the in-process library baseline

import fem_strain
from fem_strain.benchmark import get_deformation, make_layout
from service_harness import running_server  # tests/service/service_harness.py

SUFFIX = {"lammps-dump": ".dump", "npz": ".npz", "csv": ".csv"}


def make_inputs(n: int, fmt: str, folder: Path):
    L = make_layout("jittered", n, seed=0)
    x = get_deformation("shear_band")(L.positions)
    paths = []
    for name, pos in (("ref", L.positions), ("cur", x)):
        p = folder / f"{name}_{n}{SUFFIX[fmt]}"
        fem_strain.write_snapshot(fem_strain.Snapshot(pos), p)
        paths.append(p)
    return len(L.positions), paths[0].read_bytes(), paths[1].read_bytes()


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (all its threads)."""
    import os

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def library_times(ref: bytes, cur: bytes, fmt: str, fields: str, output: str, repeats: int, element_fields=None):
    """Median seconds of (read + compute + write output) and of compute_strain alone, in-process;
    ``library_times.cpu``: CPU seconds of the last repeat (this process, all threads).
    ``element_fields``: the per-triangle values written, as the service's form field (default none)."""
    import resource

    from service.encode import result_json
    from service.schemas import element_choice
    from service.stream import BodyPieces, write_npz

    element = element_choice(element_fields)

    def faults():
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt

    total, compute, stages, stage_faults = [], [], [], []
    for _ in range(repeats):
        c0 = time.process_time()
        f0 = faults()
        t0 = time.perf_counter()
        a = fem_strain.read_snapshot(io.BytesIO(ref), format=fmt)
        b = fem_strain.read_snapshot(io.BytesIO(cur), format=fmt)
        t1 = time.perf_counter()
        f1 = faults()
        res = fem_strain.compute_strain(a, b, fields=fields, warn=False)
        t2 = time.perf_counter()
        f2 = faults()
        if output == "json":
            result_json(res, elapsed_s_fn=lambda: 0.0, element=element)
        else:  # the service's writer into a list of pieces, as the service sends them (to_bytes would join them)
            body = BodyPieces()
            if output == "npz":  # = to_npz's bytes (numpy.savez), the service's writer (streamed or not)
                write_npz(body, res.npz_arrays(element))
            elif output == "csv":
                res.to_csv(body)
            else:
                res.to_vtu(body, element=element)
        t3 = time.perf_counter()
        library_times.cpu = time.process_time() - c0
        total.append(t3 - t0)
        compute.append(t2 - t1)
        stages.append({"read": t1 - t0, "compute": t2 - t1, "encode": t3 - t2})
        stage_faults.append({"read": f1 - f0, "compute": f2 - f1, "encode": faults() - f2})
    library_times.stages = stages  # per repeat: read (both files), compute, encode (seconds)
    library_times.faults = stage_faults  # per repeat: minor page faults of the same stages
    return statistics.median(total), statistics.median(compute)


async def fire(url, ref, cur, fmt, fields, output, n_requests, concurrency, element_fields=None):
    """n_requests POSTs with at most `concurrency` in flight. Returns (wall s, latencies of 200s, statuses)."""
    sem = asyncio.Semaphore(concurrency)
    lat, statuses, server_s, stages = [], [], [], []
    suffix = SUFFIX[fmt]
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(timeout=600, limits=limits) as client:
        async def one():
            async with sem:
                t0 = time.perf_counter()
                try:
                    r = await client.post(url + "/v1/strain", files={"reference": ("ref" + suffix, ref),
                                                                    "current": ("cur" + suffix, cur)},
                                          data={"fields": fields, "output": output,
                                                **({"element_fields": element_fields} if element_fields else {})})
                    await r.aread()
                    status = r.status_code
                    if status == 503:
                        assert r.headers.get("retry-after"), "503 without Retry-After"
                except httpx.TransportError as e:  # a crash or a dropped connection
                    status = f"transport error: {type(e).__name__}"
                dt = time.perf_counter() - t0
                statuses.append(status)
                if status == 200:
                    lat.append(dt)
                    server_s.append(float(r.headers["x-elapsed-seconds"]))
                    stages.append(parse_server_timing(r.headers.get("server-timing", "")))

        t0 = time.perf_counter()
        await asyncio.gather(*(one() for _ in range(n_requests)))
        wall = time.perf_counter() - t0
    fire.server_s = server_s  # server-side time of the 200s (handler start -> response ready)
    fire.stages = stages  # the job's stages (Server-Timing header), seconds
    return wall, lat, statuses


def post_stdlib(url, ref, cur, fmt, fields, output, conn=None, element_fields=None):
    """One POST with http.client (a persistent connection ``conn`` when given); like ``fire(..., 1, 1)``."""
    suffix = SUFFIX[fmt]
    b = uuid.uuid4().hex
    text = (("fields", fields), ("output", output)) + ((("element_fields", element_fields),) if element_fields else ())
    parts = [f'--{b}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
             for k, v in text]
    for name, data in (("reference", ref), ("current", cur)):
        parts += [f'--{b}\r\nContent-Disposition: form-data; name="{name}"; filename="{name}{suffix}"\r\n'
                  f"Content-Type: application/octet-stream\r\n\r\n".encode(), data, b"\r\n"]
    parts.append(f"--{b}--\r\n".encode())
    body = b"".join(parts)  # the upload ready in memory, as the library's input bytes are
    t0 = time.perf_counter()
    conn.request("POST", "/v1/strain", body=body, headers={"Content-Type": f"multipart/form-data; boundary={b}"})
    r = conn.getresponse()
    r.read()
    dt = time.perf_counter() - t0
    assert r.status == 200, (r.status, r.read()[:300])
    post_stdlib.last = (body, f"multipart/form-data; boundary={b}", int(r.getheader("content-length") or 0))
    fire.server_s = [float(r.getheader("x-elapsed-seconds"))]
    fire.stages = [parse_server_timing(r.getheader("server-timing", ""))]
    return dt


#: a bare ASGI app on the same server stack (uvicorn + httptools, the service's protocol class
#: ``service.protocol.ServiceHttpProtocol``, or uvicorn's own with ``plain``): reads the whole body,
#: answers ``?n=BYTES`` ready-made bytes with a Content-Length in 1 MiB slices, as the service sends its bodies
_FLOOR_APP = """
import sys, uvicorn
sys.path.insert(0, sys.argv[2])
from urllib.parse import parse_qs
from service.protocol import ServiceHttpProtocol
_replies = {}
async def app(scope, receive, send):
    if scope["type"] != "http":
        return
    while (await receive()).get("more_body"):
        pass
    n = int(parse_qs(scope["query_string"].decode())["n"][0])
    body = memoryview(_replies.setdefault(n, bytes(n)))
    await send({"type": "http.response.start", "status": 200,
                "headers": [(b"content-length", str(n).encode())]})
    for k in range(0, max(n, 1), 1 << 20):
        await send({"type": "http.response.body", "body": body[k:k + (1 << 20)], "more_body": k + (1 << 20) < n})
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), log_level="warning", lifespan="off",
            http="httptools" if sys.argv[3] == "plain" else ServiceHttpProtocol)
"""


#: no HTTP stack at all: one blocking socket, the body read with ``recv_into`` into one buffer, the reply
#: sent with ``sendall`` (the least any Python server can do to move the same bytes over loopback)
_RAW_FLOOR = """
import socket, sys
s = socket.socket()
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("127.0.0.1", int(sys.argv[1])))
s.listen(8)
replies = {}
while True:
    c, _ = s.accept()
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    f = c.makefile("rb")
    while True:
        line = f.readline()
        if not line:
            break
        n = int(line.split()[1].decode().split("n=")[1])
        length = 0
        while True:
            h = f.readline()
            if h in (b"\\r\\n", b""):
                break
            k, _, v = h.partition(b":")
            if k.strip().lower() == b"content-length":
                length = int(v)
        view, got = memoryview(bytearray(length)), 0
        while got < length:
            got += f.readinto(view[got:])
        c.sendall(b"HTTP/1.1 200 OK\\r\\ncontent-length: %d\\r\\n\\r\\n" % n)
        reply = memoryview(replies.setdefault(n, bytes(n)))
        for k in range(0, n, 1 << 20):  # in 1 MiB slices, as the others send
            c.sendall(reply[k:k + (1 << 20)])
    c.close()
"""


def transport_floor(body: bytes, ctype: str, reply_bytes: int, repeats: int, protocol: str = "service") -> float:
    """Median seconds for ``body`` up and ``reply_bytes`` down through a bare uvicorn app (no work):
    what any service on this server stack pays to move the same bytes over loopback. ``protocol``:
    ``service`` (the service's HTTP protocol class, as the service runs), ``plain`` (uvicorn's), or
    ``raw`` (no HTTP server: a blocking socket, :data:`_RAW_FLOOR`)."""
    import subprocess

    from service_harness import free_port

    port = free_port()
    root = str(Path(__file__).resolve().parent.parent)
    code = _RAW_FLOOR if protocol == "raw" else _FLOOR_APP
    proc = subprocess.Popen([sys.executable, "-c", code, str(port), root, protocol])
    try:
        conn = None
        for _ in range(100):
            try:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
                conn.request("GET", "/?n=1")
                conn.getresponse().read()
                break
            except OSError:
                conn = None
                time.sleep(0.1)
        lat = []
        for _ in range(repeats + 2):
            t0 = time.perf_counter()
            conn.request("POST", f"/?n={reply_bytes}", body=body, headers={"Content-Type": ctype})
            r = conn.getresponse()
            assert len(r.read()) == reply_bytes
            lat.append(time.perf_counter() - t0)
        return statistics.median(lat[2:])
    finally:
        proc.terminate()
        proc.wait(10)


def parse_server_timing(header: str) -> dict:
    """``read-reference;dur=12.3, compute;dur=45.6`` -> {"read-reference": 0.0123, "compute": 0.0456}."""
    out = {}
    for item in header.split(","):
        name, _, rest = item.strip().partition(";dur=")
        if name and rest:
            out[name] = out.get(name, 0.0) + float(rest) / 1000
    return out


def pct(values, q):
    return float(np.percentile(values, q)) if values else float("nan")


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _load() -> str:
    import os

    return "load average " + " ".join(f"{v:.1f}" for v in os.getloadavg())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="10000,100000", help="particle counts (comma list)")
    p.add_argument("--format", default="lammps-dump", choices=list(SUFFIX), help="input file format")
    p.add_argument("--fields", default="E12,J,distortion", help="fields requested")
    p.add_argument("--outputs", default="npz,json", help="outputs for the overhead measurement")
    p.add_argument("--element-fields", default=None, metavar="NAMES",
                   help="per-triangle values asked of the overhead measurement's npz/vtu/json replies, as the "
                        "service's element_fields (true/all or a comma list; default none, the service's default; "
                        "csv always without)")
    p.add_argument("--max-jobs", type=int, default=2)
    p.add_argument("--requests", type=int, default=0, help="requests per load phase (default by size)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--quick", action="store_true", help="1e4 only, fewer repeats")
    p.add_argument("--overhead-only", action="store_true", help="skip the load and overload phases")
    p.add_argument("--client", default="http.client", choices=("http.client", "httpx"),
                   help="HTTP client of the overhead measurement (load phases always use httpx)")
    p.add_argument("--cold-mesh", action="store_true",
                   help="disable the FEM mesh cache on both sides (every request and every library repeat "
                        "builds its mesh; default: both reuse it after the warm-up, as a repeat on the same "
                        "reference does)")
    p.add_argument("--floor", action="store_true",
                   help="also time the same upload and a reply of the same size through a bare uvicorn app "
                        "(with the service's HTTP protocol class, and again with uvicorn's own) "
                        "that does no work (the transport floor of this server stack)")
    p.add_argument("--json", dest="json_path")
    args = p.parse_args(argv)
    # the server's allocator settings here too (and, through the environment, in the servers started
    # here: the service and the transport floor's bare app), so that both sides are the same work;
    # first the server's memcpy setting (a glibc tunable read at start-up: this process runs again with it)
    from service.server import exec_with_fast_copies, keep_freed_memory, one_malloc_arena

    if argv is None:
        exec_with_fast_copies()
    one_malloc_arena()
    keep_freed_memory()
    sizes = [10_000] if args.quick else [int(float(s)) for s in args.sizes.split(",")]
    repeats = 3 if args.quick else args.repeats
    outputs = args.outputs.split(",")
    report = {"format": args.format, "fields": args.fields, "element_fields": args.element_fields,
              "max_jobs": args.max_jobs, "client": args.client, "sizes": [],
              "malloc_env": {k: os.environ.get(k) for k in ("MALLOC_ARENA_MAX", "MALLOC_TRIM_THRESHOLD_",
                                                             "MALLOC_MMAP_THRESHOLD_")},
              "max_read_ahead": os.environ.get("FEM_STRAIN_MAX_READ_AHEAD", "0 (default: off)"),
              "glibc_tunables": os.environ.get("GLIBC_TUNABLES", "")}

    env = {"FEM_STRAIN_MAX_JOBS": str(args.max_jobs), "FEM_STRAIN_MAX_UPLOAD_MB": "1024",
           "FEM_STRAIN_RETRY_AFTER_S": "1"}
    report["mesh_cache"] = not args.cold_mesh
    if args.cold_mesh:
        from fem_strain.mesh import MESH_CACHE_ENV, set_mesh_cache_bytes

        env[MESH_CACHE_ENV] = "0"
        set_mesh_cache_bytes(0)
    with tempfile.TemporaryDirectory() as tmp, running_server(env=env, log_path=Path(tmp) / "server.log") as srv:
        folder = Path(tmp)
        for n_req in sizes:
            n, ref, cur = make_inputs(n_req, args.format, folder)
            row = {"n_particles": n, "upload_mb": (len(ref) + len(cur)) / 2**20, "overhead": {}}
            # warm both sides (numba caches, first-call imports)
            asyncio.run(fire(srv.url, ref, cur, args.format, args.fields, outputs[0], 1, 1))
            library_times(ref, cur, args.format, args.fields, outputs[0], 1)
            split = urlsplit(srv.url)
            conn = http.client.HTTPConnection(split.hostname, split.port, timeout=600)
            for out in outputs:
                # interleaved (library, service, library, ...): a shared machine's load drifts, and the
                # ratio must compare runs made under the same load
                lib, comp, lat, server, stage_runs, cpu_lib, cpu_srv = [], [], [], [], [], [], []
                lib_stages, lib_faults = [], []
                for _ in range(repeats):
                    element = None if out == "csv" else args.element_fields
                    a, b = library_times(ref, cur, args.format, args.fields, out, 1, element)
                    lib_stages += library_times.stages
                    lib_faults += library_times.faults
                    lib.append(a)
                    comp.append(b)
                    cpu_lib.append(library_times.cpu)
                    c0 = cpu_seconds(srv.process.pid)
                    if args.client == "httpx":
                        _, one, st = asyncio.run(fire(srv.url, ref, cur, args.format, args.fields, out, 1, 1,
                                                      element))
                        assert all(s == 200 for s in st), st
                        lat += one
                    else:
                        lat.append(post_stdlib(srv.url, ref, cur, args.format, args.fields, out, conn, element))
                    cpu_srv.append(cpu_seconds(srv.process.pid) - c0)
                    server += fire.server_s
                    stage_runs += fire.stages
                lib_total, lib_compute = statistics.median(lib), statistics.median(comp)
                svc = statistics.median(lat)
                row["overhead"][out] = {"library_s": lib_total, "compute_strain_s": lib_compute, "service_s": svc,
                                        "server_side_s": statistics.median(server),
                                        "ratios": [b / a - 1.0 for a, b in zip(lib, lat)],
                                        "server_stages_s": {k: statistics.median(r.get(k, 0.0) for r in stage_runs)
                                                            for k in (stage_runs[0] if stage_runs else {})},
                                        "library_stages_s": {k: statistics.median(r[k] for r in lib_stages)
                                                             for k in lib_stages[0]},
                                        "library_stage_faults": {k: statistics.median(r[k] for r in lib_faults)
                                                                 for k in lib_faults[0]},
                                        "overhead_vs_library": svc / lib_total - 1.0,
                                        # median of the paired (interleaved) ratios: robust to the load drifting
                                        "overhead_paired": statistics.median(b / a - 1.0 for a, b in zip(lib, lat)),
                                        # CPU seconds: the server process per request against this process's
                                        # library run (both all threads; far less sensitive to the load)
                                        "cpu_library_s": statistics.median(cpu_lib),
                                        "cpu_server_s": statistics.median(cpu_srv),
                                        "cpu_overhead": statistics.median(cpu_srv) / statistics.median(cpu_lib) - 1,
                                        "service_over_compute": svc / lib_compute}
                if args.floor and args.client == "http.client":
                    up, ctype, down = post_stdlib.last
                    floor = transport_floor(up, ctype, down, repeats)
                    plain = transport_floor(up, ctype, down, repeats, protocol="plain")
                    raw = transport_floor(up, ctype, down, repeats, protocol="raw")
                    row["overhead"][out].update(response_bytes=down, transport_floor_s=floor,
                                                floor_over_library=floor / lib_total,
                                                transport_floor_plain_uvicorn_s=plain, transport_floor_raw_s=raw,
                                                raw_floor_over_library=raw / lib_total)
            if args.overhead_only:
                report["sizes"].append(row)
                continue
            n_load = args.requests or (24 if n < 50_000 else 8)
            wall, lat, st = asyncio.run(fire(srv.url, ref, cur, args.format, args.fields, "npz", n_load,
                                             args.max_jobs))
            row["load"] = {"requests": n_load, "concurrency": args.max_jobs, "ok": st.count(200),
                           "requests_per_s": len(lat) / wall, "p50_s": pct(lat, 50), "p99_s": pct(lat, 99)}
            conc = 4 * args.max_jobs
            wall, lat, st = asyncio.run(fire(srv.url, ref, cur, args.format, args.fields, "npz", 2 * conc, conc))
            other = [s for s in st if s not in (200, 503)]
            health = httpx.get(srv.url + "/healthz", timeout=30)
            row["overload"] = {"requests": 2 * conc, "concurrency": conc, "ok": st.count(200),
                               "busy_503": st.count(503), "other": [str(s) for s in other],
                               "healthy_after": health.status_code == 200 and srv.process.poll() is None}
            report["sizes"].append(row)
        report["server_peak_rss_mb"] = peak_rss_mb(srv.process.pid)

    print(f"fem-strain service load benchmark (FEM_STRAIN_MAX_READ_AHEAD {report['max_read_ahead']}): "
          f"{args.format} input, fields {args.fields}, element_fields "
          f"{args.element_fields or 'none'}, "
          f"MAX_JOBS={args.max_jobs}, loopback, {args.client} client, mesh cache "
          f"{'off (cold meshes)' if args.cold_mesh else 'on (both sides)'}; medians of {repeats} interleaved repeats; "
          f"{_load()} at the end; GLIBC_TUNABLES {report['glibc_tunables'] or '(none)'}")
    print(f"{'particles':>10} {'output':>6} {'library s':>10} {'compute s':>10} {'service s':>10} "
          f"{'(server)':>9} {'overhead':>9} {'paired':>7} {'svc/compute':>11} {'CPU lib s':>9} {'CPU srv s':>9} "
          f"{'CPU ovh':>7}")
    for row in report["sizes"]:
        for out, o in row["overhead"].items():
            print(f"{row['n_particles']:>10} {out:>6} {o['library_s']:>10.3f} {o['compute_strain_s']:>10.3f} "
                  f"{o['service_s']:>10.3f} {o['server_side_s']:>9.3f} {100 * o['overhead_vs_library']:>8.1f}% "
                  f"{100 * o['overhead_paired']:>6.1f}% "
                  f"{o['service_over_compute']:>11.2f} {o['cpu_library_s']:>9.3f} {o['cpu_server_s']:>9.3f} "
                  f"{100 * o['cpu_overhead']:>6.1f}%")
    floors = [(row["n_particles"], out, o) for row in report["sizes"] for out, o in row["overhead"].items()
              if "transport_floor_s" in o]
    if floors:
        print("\ntransport floor (same upload, reply of the same size, no work): a bare uvicorn app with the service's "
              "protocol, in brackets with uvicorn's own; raw = one blocking socket, no HTTP server:")
        for n, out, o in floors:
            print(f"{n:>10} {out:>6}  {o['response_bytes'] / 1e6:6.1f} MB reply  floor {1000 * o['transport_floor_s']:6.1f} ms"
                  f" ({1000 * o['transport_floor_plain_uvicorn_s']:.1f})"
                  f" = {100 * o['floor_over_library']:5.1f} % of the library's time, raw "
                  f"{1000 * o['transport_floor_raw_s']:5.1f} ms = {100 * o['raw_floor_over_library']:5.1f} %; "
                  f"service - library {1000 * (o['service_s'] - o['library_s']):6.1f} ms")
    print("\nserver-side stages (Server-Timing, medians, ms; read-ahead overlaps receive) | the library's in this "
          "process (and their minor page faults):")
    for row in report["sizes"]:
        for out, o in row["overhead"].items():
            st = ", ".join(f"{k} {1000 * v:.1f}" for k, v in o.get("server_stages_s", {}).items())
            ls = ", ".join(f"{k} {1000 * v:.1f}" for k, v in o.get("library_stages_s", {}).items())
            lf = "/".join(f"{v:.0f}" for v in o.get("library_stage_faults", {}).values())
            print(f"{row['n_particles']:>10} {out:>6}  {st} | {ls} (page faults {lf})")
    print(f"\n{'particles':>10} {'upload MB':>9} {'req':>4} {'conc':>4} {'req/s':>7} {'p50 s':>7} {'p99 s':>7}   "
          f"overload: {'req':>3} {'conc':>4} {'200':>4} {'503':>4} {'other':>5} healthy")
    for row in report["sizes"]:
        if "load" not in row:
            continue
        ld, ov = row["load"], row["overload"]
        print(f"{row['n_particles']:>10} {row['upload_mb']:>9.1f} {ld['requests']:>4} {ld['concurrency']:>4} "
              f"{ld['requests_per_s']:>7.2f} {ld['p50_s']:>7.3f} {ld['p99_s']:>7.3f}   "
              f"          {ov['requests']:>3} {ov['concurrency']:>4} {ov['ok']:>4} {ov['busy_503']:>4} "
              f"{len(ov['other']):>5} {ov['healthy_after']}")
    print(f"\nserver peak RSS (VmHWM): {report['server_peak_rss_mb']:.0f} MB")
    print("overhead = service median latency / library (read + compute_strain + same writer) - 1; paired = "
          "median over the repeats of (service / library of the same repeat) - 1; CPU = CPU seconds of the "
          "server process per request against the library's in this process; "
          "(server) = server-side part of it; svc/compute = service latency / compute_strain alone")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=2))
    bad = [r for r in report["sizes"] if "overload" in r and (r["overload"]["other"]
                                                              or not r["overload"]["healthy_after"])]
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
