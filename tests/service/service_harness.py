"""Start the real service (``fem-strain serve``) in a subprocess on a free loopback port.

A test harness (not part of the installed packages): for the tests, the browser test and the load
benchmarks (which put ``tests/`` on ``sys.path``): the server runs as a
user would run it, in its own process, and is always stopped (SIGINT, then
SIGKILL) when the block ends.

    with running_server(env={"FEM_STRAIN_MAX_JOBS": "1"}) as srv:
        httpx.get(srv.url + "/healthz")
"""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass

__all__ = ["free_port", "running_server", "Server", "warm_up", "warm_up_files"]


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class Server:
    url: str
    host: str
    port: int
    process: subprocess.Popen


@contextlib.contextmanager
def running_server(*, env: dict | None = None, args=(), host: str = "127.0.0.1", timeout: float = 60.0,
                   log_path=None):
    """Run ``python -m fem_strain.cli serve --host HOST --port FREE ARGS`` until the block ends."""
    import httpx

    port = free_port(host)
    cmd = [sys.executable, "-m", "fem_strain.cli", "serve", "--host", host, "--port", str(port),
           "--log-level", "warning", *args]
    full_env = dict(os.environ)
    full_env.update(env or {})
    log = open(log_path, "wb") if log_path else subprocess.DEVNULL
    proc = subprocess.Popen(cmd, env=full_env, stdout=log, stderr=log)
    url = f"http://{host}:{port}"
    try:
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited with code {proc.returncode} before answering: {' '.join(cmd)}")
            try:
                if httpx.get(url + "/healthz", timeout=2.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"server did not answer /healthz within {timeout} s")
            time.sleep(0.1)
        yield Server(url, host, port, proc)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # uvicorn shuts down gracefully on SIGINT
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if log_path:
            log.close()


def warm_up_files() -> dict:
    """The two small CSV uploads of a warm-up request: 120 jittered grid points, simple shear 0.1."""
    import numpy as np

    g = np.stack(np.meshgrid(np.arange(12.0), np.arange(10.0)), -1).reshape(-1, 2)
    g += np.random.default_rng(0).uniform(-0.2, 0.2, g.shape)
    text = ("id,x,y\n" + "".join(f"{i},{x!r},{y!r}\n" for i, (x, y) in enumerate(g.tolist()))).encode()
    sheared = ("id,x,y\n" + "".join(f"{i},{x + 0.1 * y!r},{y!r}\n" for i, (x, y) in enumerate(g.tolist()))).encode()
    return {"reference": ("r.csv", text), "current": ("c.csv", sheared)}


def warm_up(url: str, methods=("fem",), plot: bool = True, timeout: float = 900.0) -> None:
    """One small request per method (and a plot) so that numba's first compilation, which can take a
    minute on a cold cache (a fresh clone), happens here and not inside a test's own timeout."""
    import httpx

    files = warm_up_files()
    for m in methods:
        r = httpx.post(url + "/v1/strain", files=files, data={"method": m, "fields": "J"}, timeout=timeout)
        r.raise_for_status()
    if plot:
        httpx.post(url + "/v1/strain/plot", files=files, data={"field": "E12"}, timeout=timeout).raise_for_status()
