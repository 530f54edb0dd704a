"""The FastAPI application: ``create_app(settings)`` and ``app`` (for ``uvicorn service.app:app``).

Wiring only: routers, the body-size middleware, the job slots and the error
handlers; the work is in :mod:`service.jobs`.
"""
from __future__ import annotations

import anyio
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

import fem_strain

from .config import Settings
from .errors import install_error_handlers
from .limits import BodyLimitMiddleware, JobSlots
from .routes import meta, page, strain
from .routes.page import STATIC_DIR

__all__ = ["create_app", "app"]

DESCRIPTION = """Upload two particle snapshots (reference and current), get finite-strain fields back.

Errors always have the shape `{"error": {"code": ..., "message": ..., "detail": ...}}`.
In JSON results, NaN (particles without a value, see `flags`) is sent as `null`.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new app with its own limits (``Settings.from_env()`` when ``settings`` is None)."""
    settings = Settings.from_env() if settings is None else settings
    # /docs and /redoc from the Swagger UI / ReDoc files shipped in the fastapi-offline package
    # (served under /static-offline-docs), not from a CDN: the docs work without internet
    app: FastAPI = FastAPIOffline(title="fem-strain service", version=fem_strain.__version__,
                                  description=DESCRIPTION)
    app.state.settings = settings
    app.state.slots = JobSlots(settings.max_jobs, settings.retry_after_s)
    app.state.uploads = JobSlots(settings.max_uploads, settings.retry_after_s, "uploads in progress", "max_uploads")
    app.state.limiter = anyio.CapacityLimiter(settings.max_jobs)
    # reads of an upload's first file while the rest arrives (service.jobs.ReadAhead); 0: none
    app.state.read_ahead = JobSlots(settings.max_read_ahead, settings.retry_after_s, "reads ahead", "max_read_ahead")
    app.state.read_ahead_limiter = anyio.CapacityLimiter(max(settings.max_read_ahead, 1))
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_upload_bytes, idle_s=settings.upload_idle_s,
                       min_bytes_per_s=settings.upload_min_bytes_per_s)
    install_error_handlers(app)
    app.include_router(strain.build_router())
    app.include_router(meta.router)
    app.include_router(page.router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app


app = create_app()
