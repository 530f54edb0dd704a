"""GET /healthz, /v1/formats, /v1/methods: generated from the library at request time."""
from __future__ import annotations

from fastapi import APIRouter, Request

import fem_strain

from ..schemas import HealthResponse, FormatsResponse, MethodsResponse

router = APIRouter()


@router.get("/healthz", response_model=HealthResponse, tags=["meta"])
async def healthz(request: Request):
    """Liveness: answers on the event loop even while strain jobs run in worker threads."""
    state = request.app.state
    slots = state.slots
    return {"status": "ok", "version": fem_strain.__version__,
            "jobs": {"running": slots.running, "max": slots.n, "rejected": slots.rejected},
            **{name: {"running": pool.running, "max": pool.n}
               for name, pool in (("uploads", state.uploads), ("read_ahead", state.read_ahead))}}


@router.get("/v1/formats", response_model=FormatsResponse, tags=["meta"])
async def formats():
    """Particle file formats the service reads (from the library's registry)."""
    return {"formats": [f for f in fem_strain.formats() if f["can_read"]]}


def methods_document() -> dict:
    """Methods with options (defaults, types, choices) and fields, from ``describe_methods``."""
    fields = {f.pop("name"): f for f in fem_strain.describe_fields()}
    return {"methods": fem_strain.describe_methods(), "fields": fields,
            "default_fields": list(fem_strain.DEFAULT_FIELDS)}


@router.get("/v1/methods", response_model=MethodsResponse, response_model_exclude_unset=True, tags=["meta"])
async def methods():
    """Strain methods, their options with defaults, and the fields each can compute."""
    return methods_document()
