"""``fem-strain serve``: run the service with uvicorn.

    fem-strain serve [--host 127.0.0.1] [--port 8000] [--workers 1] [--max-jobs N]
                     [--max-upload-mb MB] [--max-particles N] [--log-level info]

The limit flags override the ``FEM_STRAIN_*`` environment variables
(:mod:`service.config`); with ``--workers`` > 1 each worker process has its own
job limit.
"""
from __future__ import annotations

import argparse
import os

from .config import ENV, Settings

__all__ = ["serve_main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fem-strain serve", description="Start the fem-strain HTTP service (uvicorn).")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; 0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes (default 1)")
    p.add_argument("--max-jobs", type=int, help="concurrent strain jobs per worker (FEM_STRAIN_MAX_JOBS)")
    p.add_argument("--max-upload-mb", type=float, help="largest request body in MiB (FEM_STRAIN_MAX_UPLOAD_MB)")
    p.add_argument("--max-particles", type=int, help="most particles per file (FEM_STRAIN_MAX_PARTICLES)")
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    return p


def serve_main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run uvicorn until interrupted; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0 <= args.port <= 65535:
        parser.error(f"--port must be in 0..65535, got {args.port}")
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    overrides = {"FEM_STRAIN_MAX_JOBS": args.max_jobs, "FEM_STRAIN_MAX_UPLOAD_MB": args.max_upload_mb,
                 "FEM_STRAIN_MAX_PARTICLES": args.max_particles}
    for var, value in overrides.items():
        if value is not None:
            os.environ[var] = str(value)  # also seen by worker processes
    try:
        settings = Settings.from_env()
    except ValueError as e:
        parser.error(str(e))
    assert set(overrides) <= set(ENV)

    import uvicorn

    if args.workers > 1:
        uvicorn.run("service.app:app", host=args.host, port=args.port, workers=args.workers,
                    log_level=args.log_level)
    else:
        from .app import create_app

        uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level)
    return 0


if __name__ == "__main__":  # python -m service.server
    raise SystemExit(serve_main())
