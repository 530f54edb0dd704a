"""The work of one request, run in a worker thread (never on the event loop).

Everything here is synchronous and CPU-bound: parse the two uploads with the
library's readers, check the particle limit, ``compute_strain``, and encode the
response with the library's writers (``StrainResult.to_bytes``, ``plot_field``)
or :mod:`service.encode` for JSON. Uploads stay in memory: nothing from a
request ever becomes a path on disk (the VTU reader's own temporary file is
created and removed by the library).
"""
from __future__ import annotations

import base64
import io
import logging
import threading
import time
from dataclasses import dataclass

# fem_strain sets OMP_WAIT_POLICY=PASSIVE before numba's first parallel launch: spinning OpenMP
# threads would steal the CPU from the other job and the event loop on a small shared server.
import fem_strain  # noqa: E402
import numba  # noqa: E402
from fem_strain import InputError, ReadError  # noqa: E402
from fem_strain.measures import DEFAULT_FIELDS, FIELDS, field_info  # noqa: E402

from .config import Settings  # noqa: E402
from .encode import finite_or_null, result_json  # noqa: E402
from .errors import ServiceError, from_library  # noqa: E402

__all__ = ["Upload", "StrainJob", "run_strain", "run_plot", "OUTPUT_TYPES"]

#: output name -> (media type, file suffix)
OUTPUT_TYPES = {
    "json": ("application/json", ".json"),
    "npz": ("application/x-npz", ".npz"),
    "vtu": ("application/x-vtu+xml", ".vtu"),
    "csv": ("text/csv", ".csv"),
}
PLOT_TYPES = {"png": ("image/png", ".png"), "json": ("application/json", ".json")}

_numba_lock = threading.Lock()
log = logging.getLogger(__name__)


@dataclass
class Upload:
    """One uploaded file: form field name, client's file name (only ever shown in messages), bytes, format."""

    field: str
    filename: str | None
    data: bytes
    format: str
    frame: int = 0
    columns: dict | None = None  # column roles (``columns=`` of read_snapshot)
    plane: str | None = None  # projection of 3D data (``plane=`` of read_snapshot)

    @property
    def source(self) -> str:
        return f"{self.field} file {self.filename!r}" if self.filename else f"{self.field} upload"


@dataclass
class StrainJob:
    reference: Upload
    current: Upload
    method: str
    fields: str | None
    options: dict
    common_only: bool
    output: str
    started: float  # time.perf_counter() when the request arrived


class _NamedBytes(io.BytesIO):
    """In-memory upload whose ``name`` is what the library's error messages call it."""

    def __init__(self, data: bytes, name: str):
        super().__init__(data)
        self.name = name


def _read(up: Upload, settings: Settings):
    try:
        snap = fem_strain.read_snapshot(_NamedBytes(up.data, up.source), format=up.format, frame=up.frame,
                                        columns=up.columns, plane=up.plane)
    except ReadError as e:
        raise ServiceError(422, "unreadable_file", str(e), {"file": up.field, "filename": up.filename}) from None
    except InputError as e:
        raise ServiceError(422, "unreadable_file", f"{up.source}: {e}", {"file": up.field, "filename": up.filename}) from None
    if snap.n_particles > settings.max_particles:
        raise ServiceError(
            413, "too_many_particles",
            f"{up.source} has {snap.n_particles} particles; this server accepts at most "
            f"{settings.max_particles} per file (FEM_STRAIN_MAX_PARTICLES)",
            {"file": up.field, "n_particles": snap.n_particles, "limit": settings.max_particles},
        )
    return snap


def _numba_is_threadsafe() -> bool:
    # numba's "workqueue" layer aborts the process on concurrent parallel launches; tbb/omp are safe.
    try:
        return numba.threading_layer() != "workqueue"
    except ValueError:  # no parallel kernel has run yet: layer unknown, be careful once
        return False


def _compute(job: StrainJob, settings: Settings, fields):
    ref = _read(job.reference, settings)
    cur = _read(job.current, settings)
    try:
        if _numba_is_threadsafe():
            return fem_strain.compute_strain(ref, cur, job.method, fields, common_only=job.common_only,
                                             warn=False, **job.options)
        with _numba_lock:
            return fem_strain.compute_strain(ref, cur, job.method, fields, common_only=job.common_only,
                                             warn=False, **job.options)
    except InputError as e:
        raise from_library(e) from None
    except MemoryError as e:  # options that ask for a huge grid/neighbourhood, or a file too big for this server
        raise _out_of_memory(e) from None
    except (ValueError, OverflowError, ZeroDivisionError, FloatingPointError) as e:
        # (InputError, a ValueError, is handled above.) Arithmetic or array sizes blown up by extreme
        # input values or options (fd grid_spacing=1e308 -> OverflowError, =1e9 -> numpy "array is too
        # big"): the request's fault, so 422, but logged with the traceback, because the library should
        # have refused the value itself with an InputError
        log.warning("numeric failure in compute_strain (method %s, options %s)", job.method, job.options,
                    exc_info=True)
        raise ServiceError(
            422, "invalid_input",
            f"the computation failed numerically with these inputs ({type(e).__name__}: {e}); "
            f"check the magnitudes of the method options {sorted(job.options) or '(none given)'} and the coordinates",
        ) from None


def _out_of_memory(e) -> ServiceError:
    return ServiceError(
        413, "job_too_large",
        f"the computation needs more memory than this server can give ({e or 'MemoryError'}); "
        "use fewer particles or smaller method options (e.g. a coarser grid_spacing / smaller grid_shape)",
    )


def run_strain(job: StrainJob, settings: Settings) -> tuple[bytes, str, str, int]:
    """-> (body, media type, download file name, n_particles)."""
    result = _compute(job, settings, job.fields)
    media, suffix = OUTPUT_TYPES[job.output]
    try:
        if job.output == "json":
            body = result_json(result, elapsed_s_fn=lambda: time.perf_counter() - job.started)
        else:
            body = result.to_bytes(job.output)
    except MemoryError as e:
        raise _out_of_memory(e) from None
    return body, media, f"strain{suffix}", result.n_particles


def _scalar_defaults(method: str) -> list[str]:
    return [f for f in DEFAULT_FIELDS if f in FIELDS and FIELDS[f].kind == "scalar"]


def run_plot(job: StrainJob, settings: Settings, field: str, configuration: str) -> tuple[bytes, str, str, int]:
    """A PNG of ``field`` on the deformed (or reference) configuration, or JSON with it base64-encoded
    and the summary statistics of ``job.fields`` (default: the plotted field and the scalar defaults)."""
    from fem_strain.plot import plot_field

    try:
        info = field_info(field)
    except InputError as e:
        raise from_library(e) from None
    if info.kind != "scalar":
        raise ServiceError(422, "invalid_input",
                           f"field {field!r} is a tensor; plot one of its components (e.g. E11, E12) or a scalar")
    if job.fields is None:
        names = [field] + [f for f in _scalar_defaults(job.method) if f != field]
    else:
        names = [field] + [f.strip() for f in job.fields.split(",") if f.strip() and f.strip() != field]
    result = _compute(job, settings, tuple(names))
    buf = io.BytesIO()
    try:
        plot_field(result, field, buf, configuration=configuration)
    except InputError as e:
        raise from_library(e) from None
    png = buf.getvalue()
    if job.output == "png":
        return png, "image/png", f"{field}.png", result.n_particles
    doc = {
        "n_particles": result.n_particles,
        "method": result.method,
        "field": field,
        "configuration": configuration,
        "image_png_base64": base64.b64encode(png).decode("ascii"),
        "summary": finite_or_null(result.summary()),
        "n_invalid": int((~result.valid).sum()),
        "flags": {k: int(v.sum()) for k, v in result.flags.items()},
        "warnings": list(result.warnings),
        "elapsed_s": round(time.perf_counter() - job.started, 6),
    }
    import json

    return json.dumps(doc).encode(), "application/json", f"{field}.json", result.n_particles
