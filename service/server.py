"""``fem-strain serve``: run the service with uvicorn.

    fem-strain serve [--host 127.0.0.1] [--port 8000] [--workers 1] [--max-jobs N]
                     [--max-upload-mb MB] [--max-particles N] [--max-job-mb MB] [--max-job-s S]
                     [--log-level info]

The limit flags override the ``FEM_STRAIN_*`` environment variables
(:mod:`service.config`); with ``--workers`` > 1 each worker process has its own
job limit.

The server's threads allocate from one glibc malloc arena (``MALLOC_ARENA_MAX=1``
unless the environment sets it): jobs run in worker threads, and with a per-thread
arena the library's temporaries were slower there than in a main thread (measured:
``compute_strain`` at 1e5 particles 3-8 ms slower in a worker thread by default, no
slower with one arena), and its GIL switch interval is 0.5 ms instead of 5 ms, so
that the event loop gets the interpreter back promptly while a job thread runs.
"""
from __future__ import annotations

import argparse
import os
import sys

from .config import ENV, Settings

__all__ = ["serve_main", "build_parser", "one_malloc_arena", "keep_freed_memory", "fast_copies_env",
           "exec_with_fast_copies"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fem-strain serve", description="Start the fem-strain HTTP service (uvicorn).")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; 0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes (default 1)")
    p.add_argument("--max-jobs", type=int, help="concurrent strain jobs per worker (FEM_STRAIN_MAX_JOBS)")
    p.add_argument("--max-upload-mb", type=float, help="largest request body in MiB (FEM_STRAIN_MAX_UPLOAD_MB)")
    p.add_argument("--max-particles", type=int, help="most particles per file (FEM_STRAIN_MAX_PARTICLES)")
    p.add_argument("--max-job-mb", type=float, help="memory budget of one job in MiB, checked before allocating "
                   "(FEM_STRAIN_MAX_JOB_MB; default half the machine's memory / max-jobs)")
    p.add_argument("--max-job-s", type=float, help="wall-clock seconds of one job (FEM_STRAIN_MAX_JOB_S, default 120)")
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    return p


def serve_main(argv: list[str] | None = None) -> int:
    """Start the HTTP service (uvicorn).

    ``fem-strain serve ARGV`` (registered in ``pyproject.toml``'s ``fem_strain.commands``
    entry-point group): parses ``argv``, runs until interrupted, returns the exit code.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0 <= args.port <= 65535:
        parser.error(f"--port must be in 0..65535, got {args.port}")
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    overrides = {"FEM_STRAIN_MAX_JOBS": args.max_jobs, "FEM_STRAIN_MAX_UPLOAD_MB": args.max_upload_mb,
                 "FEM_STRAIN_MAX_PARTICLES": args.max_particles, "FEM_STRAIN_MAX_JOB_MB": args.max_job_mb,
                 "FEM_STRAIN_MAX_JOB_S": args.max_job_s}
    for var, value in overrides.items():
        if value is not None:
            os.environ[var] = str(value)  # also seen by worker processes
    try:
        settings = Settings.from_env()
    except ValueError as e:
        parser.error(str(e))
    assert set(overrides) <= set(ENV)
    if _own_command_line(argv):
        # run this command line again with copies that do not hit the CPU's slow case; returns only when
        # nothing is to change (or the exec failed). A program calling serve_main itself keeps its process.
        exec_with_fast_copies()
    one_malloc_arena()
    keep_freed_memory()
    # the event loop waits for the GIL while a job thread computes or encodes: at CPython's default
    # 5 ms it could answer a streamed body's next piece, or a thread's result, only that often
    sys.setswitchinterval(SWITCH_INTERVAL_S)

    import uvicorn

    from .protocol import ServiceHttpProtocol

    log_config = _log_config(args.log_level)
    if args.workers > 1:
        uvicorn.run("service.app:app", host=args.host, port=args.port, workers=args.workers,
                    log_level=args.log_level, log_config=log_config, http=ServiceHttpProtocol)
    else:
        from .app import create_app

        uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level,
                    log_config=log_config, http=ServiceHttpProtocol)
    return 0


#: GIL switch interval of the server process (CPython's default is 5 ms)
SWITCH_INTERVAL_S = 0.0005


def one_malloc_arena() -> bool:
    """Make this process's threads (and, through the environment, uvicorn's worker processes)
    allocate from glibc's main malloc arena, unless ``MALLOC_ARENA_MAX`` is already set.
    Returns whether it was applied here (False on a C library without ``mallopt``)."""
    if "MALLOC_ARENA_MAX" in os.environ:
        return False  # the operator's choice (glibc read it at start-up)
    os.environ["MALLOC_ARENA_MAX"] = "1"  # read at start-up by worker processes (--workers > 1)
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to do
        return False
    m_arena_max = -8  # glibc's M_ARENA_MAX
    return bool(mallopt(m_arena_max, 1))


#: glibc's mallopt parameters and the environment variables that set them at start-up
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MALLOC_ENV = {"MALLOC_TRIM_THRESHOLD_": (_M_TRIM_THRESHOLD, 256 << 20),
               "MALLOC_MMAP_THRESHOLD_": (_M_MMAP_THRESHOLD, 32 << 20)}


def keep_freed_memory() -> bool:
    """Keep up to 256 MiB of freed heap in the process for the next request instead of returning
    it to the kernel at once (glibc's trim threshold), and serve blocks up to 32 MiB (glibc's
    largest mmap threshold) from the heap, unless ``MALLOC_TRIM_THRESHOLD_`` or
    ``MALLOC_MMAP_THRESHOLD_`` is already set. Returns whether it was applied here.

    Why: every response frees 10-20 MB at 1e5 particles; glibc then trims the heap, and the next
    request's buffers (its upload, the arrays read from it, the strain arrays) come back as fresh
    pages, each a page fault (about 4 us on this VM). Measured in the server at 1e5 particles
    after a CSV reply: reading the reference took 2,122 faults and 17.7 ms of CPU (0 faults and
    11-12 ms in a process that had not trimmed), ``compute_strain`` 1,344 faults; with these
    settings 0 and 0, and the CSV encoding 37,000 -> 14,000 faults. The process's peak memory is
    unchanged; what it holds between requests is at most this much more."""
    if any(var in os.environ for var in _MALLOC_ENV):
        return False  # the operator's choice (glibc read it at start-up)
    for var, (_, value) in _MALLOC_ENV.items():
        os.environ[var] = str(value)  # read at start-up by worker processes (--workers > 1)
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    return all([bool(mallopt(param, value)) for param, value in _MALLOC_ENV.values()])


#: glibc's tunable for the size above which memcpy/memmove use ``rep movsb``, and the value set: above
#: glibc's non-temporal threshold (where ``rep movsb`` stops anyway), so that it is never used
_MOVSB_TUNABLE = "glibc.cpu.x86_rep_movsb_threshold"
_MOVSB_OFF = 1 << 40


def _cpu_vendor() -> str:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("vendor_id"):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return ""


def fast_copies_env(environ=None, *, vendor: str | None = None, machine: str | None = None,
                    libc: str | None = None) -> dict | None:
    """The environment to re-execute this process in so that glibc's memcpy never uses ``rep movsb``
    (``GLIBC_TUNABLES=glibc.cpu.x86_rep_movsb_threshold=2**40``, added to what ``GLIBC_TUNABLES``
    already holds), or None when nothing is to change: not glibc on an x86-64 AMD CPU, or the operator
    already chose that tunable.

    Why: on this project's AMD EPYC VM (glibc 2.36) a ``rep movsb`` copy of 256 KiB takes 185-195 us
    instead of 10-12 us when the destination sits 8-16 bytes past the source's alignment within a
    64-byte line (``(dst - src) % 64`` in 8..16), which is where glibc's heap and Python's object
    headers put a fresh ``bytes`` or ``bytearray`` copied from another; glibc's vector loop copies
    the same in 10-12 us whatever the alignment. Every upload and reply is copied several times on
    its way (the socket's chunks, the HTTP server's body buffer, the body assembled in one buffer),
    and so is much of the library's work. The tunable is read only when a process starts (no
    runtime switch), hence the re-execution. Measured (2026-12-24, 01:43 UTC): a bare uvicorn app
    moving this service's 9.7 MB upload and 11.5 MB reply took 24.1 / 23.9 ms by default against
    16.5 / 16.1 ms with the tunable (raw sockets 10.5-10.8 ms either way); details in
    ``docs/measurements/service.md``. Not measured on Intel CPUs, hence AMD only."""
    import platform

    environ = os.environ if environ is None else environ
    machine = platform.machine() if machine is None else machine
    libc = platform.libc_ver()[0] if libc is None else libc
    vendor = _cpu_vendor() if vendor is None else vendor
    if machine.lower() not in ("x86_64", "amd64") or libc != "glibc" or vendor != "AuthenticAMD":
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    if any(item.partition("=")[0] == _MOVSB_TUNABLE for item in tunables.split(":")):
        return None  # the operator's choice, or this process was already re-executed
    env = dict(environ)
    env["GLIBC_TUNABLES"] = ":".join(filter(None, (tunables, f"{_MOVSB_TUNABLE}={_MOVSB_OFF}")))
    return env


def _own_command_line(argv: list[str] | None) -> bool:
    """Whether ``serve_main(argv)`` serves this process's own command line: ``python -m service.server ...``
    (``argv`` None) or ``fem-strain serve ARGV`` (``argv`` the arguments after ``serve``), so that running the
    command line again runs the same server."""
    if argv is None:
        return True
    k = len(sys.argv) - len(argv)
    return k >= 1 and list(argv) == sys.argv[k:] and sys.argv[k - 1] == "serve"


def exec_with_fast_copies(argv: list[str] | None = None) -> None:
    """Re-execute this process (``sys.orig_argv``: the same interpreter, options and arguments) in
    :func:`fast_copies_env`'s environment when it has one; returns only when there is nothing to change
    or the exec failed (then the process goes on as it is). Call it before starting threads or
    opening sockets: nothing of this process survives the exec but its pid and open files."""
    env = fast_copies_env()
    if env is None:
        return
    argv = list(sys.orig_argv if argv is None else argv)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, argv, env)
    except OSError:  # e.g. a sandbox forbidding exec: go on, only slower
        return


def _log_config(level: str) -> dict:
    """uvicorn's logging setup plus the service's own loggers (disconnects, numeric failures) on the same
    handler; without it they would go nowhere (no root handler). The library's per-result warnings stay
    out of the server log: they are in each response's ``warnings``."""
    import copy

    from uvicorn.config import LOGGING_CONFIG

    cfg = copy.deepcopy(LOGGING_CONFIG)
    cfg["loggers"]["service"] = {"handlers": ["default"], "level": level.upper(), "propagate": False}
    return cfg


if __name__ == "__main__":  # python -m service.server
    raise SystemExit(serve_main())
