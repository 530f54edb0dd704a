"""POST /v1/strain and POST /v1/strain/plot: multipart uploads in, strain fields out.

The body is parsed here (not by FastAPI's ``File``/``Form`` parameters) so
that the request holds an *upload* slot while its body arrives (a server with
all upload slots taken answers 503 at once) and a *job* slot only once the
upload is complete (slow clients never hold compute), and so that every form
field that is not one of ours is handed to the library as a method option (an
unknown option is the library's 422, with the list of valid ones).

While its job runs in a worker thread, the request watches its connection:
a client that goes away, or a job past ``FEM_STRAIN_MAX_JOB_S``, stops the job
at its next stage or step (see :class:`service.jobs.JobControl`); the slot is freed when
the worker returns. A disconnect is one ``info`` log line, not an error.
"""
from __future__ import annotations

import asyncio
import logging
import time

import anyio
from fastapi import APIRouter, Request, Response
from starlette.datastructures import FormData, UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect

import fem_strain
from fem_strain import CONFIGURATIONS, InputError

from ..errors import ServiceError
from ..jobs import OUTPUT_TYPES, PLOT_TYPES, JobControl, JobStopped, StrainJob, Upload, run_plot, run_strain
from ..schemas import ErrorResponse, PlotResponse, StrainResponse

__all__ = ["build_router"]

COMMON_FIELDS = ("reference", "current", "method", "fields", "format", "reference_format", "current_format",
                 "reference_frame", "current_frame", "output", "common_only", "columns", "plane")
PLOT_FIELDS = ("field", "configuration")
_NONE = ("", "none", "null")
log = logging.getLogger(__name__)
#: status logged for a request whose client went away (nginx's "client closed request"; never sent)
CLIENT_CLOSED = 499
_MAX_FORM_FIELDS = 64
_MAX_TEXT_FIELD = 64 * 1024


def _known_formats() -> str:
    return ", ".join(f"{f['name']} ({' '.join(f['extensions'])})" for f in fem_strain.formats() if f["can_read"])


def _one(form, name, default=None):
    values = form.getlist(name)
    if not values:
        return default
    if len(values) > 1:
        raise ServiceError(422, "invalid_input", f"form field {name!r} given {len(values)} times; give it once")
    v = values[0]
    if isinstance(v, UploadFile) and name not in ("reference", "current"):
        raise ServiceError(422, "invalid_input", f"form field {name!r} must be a text value, not a file")
    return v


def _parse_bool(name, value) -> bool:
    low = str(value).strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off", ""):
        return False
    raise ServiceError(422, "invalid_input", f"form field {name!r} must be true or false, got {value!r}")


def _negotiate(request: Request, output, choices: dict, default: str) -> str:
    """The output format from the ``output`` field, else the Accept header (q-values honoured)."""
    if output is not None:
        out = str(output).strip().lower()
        if out not in choices:
            raise ServiceError(422, "invalid_input", f"output must be one of {', '.join(choices)}; got {output!r}")
        return out
    accept = request.headers.get("accept", "")
    if not accept.strip():
        return default
    by_type = {media: name for name, (media, _) in choices.items()}
    ranked = []
    for k, item in enumerate(accept.split(",")):
        parts = [p.strip() for p in item.split(";")]
        media, q = parts[0].lower(), 1.0
        for p in parts[1:]:
            if p.startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        if q > 0:
            ranked.append((-q, k, media))
    for _, _, media in sorted(ranked):
        if media in by_type:
            return by_type[media]
        if media in ("*/*", "application/*"):
            return default
    raise ServiceError(406, "not_acceptable",
                       f"cannot produce any of Accept: {accept!r}; available: "
                       + ", ".join(m for m, _ in choices.values()) + " (or use the output form field)")


def _parse_frame(form, name) -> int:
    v = _one(form, name, "0")
    try:
        return int(str(v).strip())
    except ValueError:
        raise ServiceError(422, "invalid_input",
                           f"form field {name!r} must be an integer frame index (0 = first, -1 = last), got {v!r}") from None


def _reader_fields(form):
    """The ``columns`` (e.g. ``x=pos_x,y=pos_y,radius=RAD``) and ``plane`` fields, validated by the library."""
    from fem_strain.io import parse_columns

    columns = _one(form, "columns")
    plane = _one(form, "plane")
    plane = None if plane is None or str(plane).strip().lower() in _NONE else str(plane).strip()
    try:
        columns = None if columns is None or not str(columns).strip() else parse_columns(str(columns))
        if plane is not None and plane not in fem_strain.Snapshot.PLANES:
            raise InputError(f"plane must be one of {', '.join(fem_strain.Snapshot.PLANES)}, got {plane!r}")
    except InputError as e:
        raise ServiceError(422, "invalid_input", f"form field: {e}") from None
    return columns, plane


async def _upload(form, name: str, explicit_format) -> Upload:
    v = _one(form, name)
    if v is None:
        raise ServiceError(422, "missing_field",
                           f"missing file {name!r}: POST multipart/form-data with files 'reference' and 'current'",
                           {"file": name})
    if not isinstance(v, UploadFile):
        raise ServiceError(422, "missing_field", f"form field {name!r} must be a file upload, not a text value",
                           {"file": name})
    filename = v.filename or None
    try:
        fmt = fem_strain.format_for(filename, explicit_format)
    except InputError as e:
        what = f"{name} file {filename!r}" if filename else f"{name} upload (sent without a file name)"
        raise ServiceError(415, "unsupported_format",
                           f"{what}: cannot tell its format ({e}); name the file with a known "
                           f"extension or send the 'format' form field",
                           {"file": name, "filename": filename, "known_formats": _known_formats()}) from None
    frame = _parse_frame(form, f"{name}_frame")
    data = await v.read()
    return Upload(field=name, filename=filename, data=data, format=fmt, frame=frame)


async def _read_form(request: Request) -> FormData:
    """Parse the multipart body with the uploads kept in memory.

    Starlette's default spools file parts over 1 MiB to temporary files; the
    body is already bounded by the size limit, so keeping it in memory costs
    no more than that limit and saves a disk round trip per upload (and leaves
    no temporary file to clean up)."""
    ctype = request.headers.get("content-type", "")
    if not ctype.lower().startswith("multipart/form-data"):
        return await request.form(max_files=2, max_fields=_MAX_FORM_FIELDS, max_part_size=_MAX_TEXT_FIELD)
    parser = MultiPartParser(request.headers, request.stream(), max_files=2, max_fields=_MAX_FORM_FIELDS,
                             max_part_size=_MAX_TEXT_FIELD)
    parser.spool_max_size = request.app.state.settings.max_upload_bytes + 1
    try:
        return await parser.parse()
    except MultiPartException as e:
        raise ServiceError(400, "bad_request", f"malformed multipart body: {e.message}") from None


async def _parse(request: Request, reserved: tuple[str, ...], output_choices: dict, default_output: str):
    started = time.perf_counter()
    timeout = request.app.state.settings.upload_timeout_s
    try:
        with anyio.fail_after(timeout):
            form = await _read_form(request)
    except ClientDisconnect:
        raise _ClientGone("during the upload") from None
    except TimeoutError:
        raise ServiceError(408, "upload_timeout",
                           f"the upload was not received within {timeout:g} s (FEM_STRAIN_UPLOAD_TIMEOUT_S)",
                           {"timeout_s": timeout}, headers={"Connection": "close"}) from None
    try:
        fmt = _one(form, "format")
        fmt = None if fmt is None or str(fmt).strip().lower() in _NONE else str(fmt).strip()
        ref_fmt = _one(form, "reference_format") or fmt
        cur_fmt = _one(form, "current_format") or fmt
        method = str(_one(form, "method", fem_strain.DEFAULT_METHOD)).strip() or fem_strain.DEFAULT_METHOD
        fields = _one(form, "fields")
        fields = None if fields is None or str(fields).strip() == "" else str(fields)
        output = _negotiate(request, _one(form, "output"), output_choices, default_output)
        common_only = _parse_bool("common_only", _one(form, "common_only", "false"))
        columns, plane = _reader_fields(form)
        options = {}
        for key in form.keys():
            if key in reserved or key in options:
                continue
            v = _one(form, key)
            options[key] = None if str(v).strip().lower() in _NONE else str(v).strip()
        extra = {k: _one(form, k) for k in reserved if k not in COMMON_FIELDS}
        reference = await _upload(form, "reference", ref_fmt)
        current = await _upload(form, "current", cur_fmt)
        for up in (reference, current):
            up.columns, up.plane = columns, plane
    finally:
        await form.close()  # spooled upload buffers are released even when parsing fails
    job = StrainJob(reference, current, method, fields, options, common_only, output, started)
    return job, extra


class _ClientGone(Exception):
    def __init__(self, when: str):
        super().__init__(when)
        self.when = when


def _client_gone(request: Request, when: str) -> Response:
    client = request.client
    log.info("client %s disconnected %s of %s %s; job stopped", f"{client.host}:{client.port}" if client else "?",
             when, request.method, request.url.path)
    return Response(status_code=CLIENT_CLOSED)


async def _wait_disconnect(request: Request) -> None:
    """Return when the client disconnects (the body has been read: only ``http.disconnect`` is left)."""
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


def _retrieve(task: asyncio.Task) -> None:
    if not task.cancelled():
        task.exception()  # an abandoned job's JobStopped: retrieved, so asyncio does not log it


async def _run_job(request: Request, fn, *args) -> Response | tuple:
    """Run ``fn(*args, control)`` in a worker thread under a job slot, watching the client and the clock.

    Returns ``fn``'s result, or the Response for a client that went away; a job past the wall-clock
    limit is answered with 413 ``job_timeout`` at once (its worker stops at its next stage or step)."""
    state = request.app.state
    settings = state.settings
    state.slots.acquire()  # 503 if full: the upload is complete, nothing else is waiting on this slot
    control = JobControl(time.monotonic() + settings.max_job_s)

    async def work():
        try:
            out = await anyio.to_thread.run_sync(fn, *args, control, limiter=state.limiter)
            control.mark("sending")  # closes the last stage's timing
            return out
        finally:
            state.slots.release()  # when the worker returns, not before: its memory is still in use until then

    task = asyncio.ensure_future(work())
    watcher = asyncio.ensure_future(_wait_disconnect(request))
    try:
        done, _ = await asyncio.wait({task, watcher}, timeout=settings.max_job_s,
                                     return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:  # the server is shutting down or the connection task was cancelled
        control.stop("disconnect")
        task.add_done_callback(_retrieve)
        raise
    finally:
        watcher.cancel()
    if task in done:
        try:
            return task.result() + (control.timings,)
        except JobStopped as e:
            if e.reason == "disconnect":
                return _client_gone(request, f"before {e.stage}")
            raise _job_timeout(settings, e.stage) from None
    task.add_done_callback(_retrieve)
    if watcher in done and not watcher.cancelled():
        control.stop("disconnect")
        return _client_gone(request, f"while {control.stage}")
    control.stop("timeout")
    raise _job_timeout(settings, control.stage)


def _job_timeout(settings, stage: str) -> ServiceError:
    return ServiceError(413, "job_timeout",
                        f"the job ran longer than this server's limit of {settings.max_job_s:g} s per job "
                        f"(FEM_STRAIN_MAX_JOB_S); it was stopped while {stage}. Use fewer particles, a coarser "
                        "grid or smaller neighbourhoods", {"max_job_s": settings.max_job_s, "stage": stage})


_SEND_CHUNK = 1 << 20


class _ChunkedBody(Response):
    """A complete body sent in 1 MiB slices (with Content-Length).

    Handing the server one 15 MB ``bytes`` makes asyncio's transport buffer it
    whole and shift the remainder after every partial socket send (quadratic
    memmoves); slices let the server's flow control pace the writes instead."""

    async def __call__(self, scope, receive, send):
        await send({"type": "http.response.start", "status": self.status_code, "headers": self.raw_headers})
        view = memoryview(self.body)
        for start in range(0, max(len(view), 1), _SEND_CHUNK):
            end = start + _SEND_CHUNK
            await send({"type": "http.response.body", "body": bytes(view[start:end]), "more_body": end < len(view)})


_TIMING_NAMES = {"reading the reference file": "read-reference", "reading the current file": "read-current",
                 "checking the job budget": "budget", "computing strain": "compute",
                 "encoding the response": "encode", "drawing the plot": "plot"}


def _response(body: bytes, media: str, filename: str, n: int, started: float, timings=()) -> Response:
    headers = {"X-Particles": str(n), "X-Elapsed-Seconds": f"{time.perf_counter() - started:.6f}"}
    if timings:  # the job's stages, for browsers' network panels and benchmarks/service_load.py
        headers["Server-Timing"] = ", ".join(f"{_TIMING_NAMES.get(stage, 'other')};dur={1000 * s:.1f}"
                                             for stage, s in timings)
    if not media.startswith("application/json"):
        headers["Content-Disposition"] = f'attachment; filename="{filename}"'
    return _ChunkedBody(content=body, media_type=media, headers=headers)


def _form_schema(plot: bool) -> dict:
    """OpenAPI multipart schema, with method options generated from the library."""
    opts = {}
    for m in fem_strain.describe_methods():
        for o in m["options"]:
            opts.setdefault(o["name"], f"{m['name']}: {o['description']} (default {o['default']!r})")
    props = {
        "reference": {"type": "string", "format": "binary", "description": "reference (undeformed) particle file"},
        "current": {"type": "string", "format": "binary", "description": "current (deformed) particle file"},
        "method": {"type": "string", "default": fem_strain.DEFAULT_METHOD, "enum": [m["name"] for m in fem_strain.describe_methods()]},
        "fields": {"type": "string", "description": "comma list of fields; default "
                   + ",".join(fem_strain.DEFAULT_FIELDS) + " (see GET /v1/methods)"},
        "format": {"type": "string", "description": "input format of both files (default: from the file names)"},
        "reference_format": {"type": "string"},
        "current_format": {"type": "string"},
        "reference_frame": {"type": "integer", "default": 0, "description": "frame of a multi-frame reference file (-1: last)"},
        "current_frame": {"type": "integer", "default": 0, "description": "frame of a multi-frame current file (-1: last)"},
        "common_only": {"type": "boolean", "default": False,
                        "description": "analyse the particles present in both files instead of refusing different ids"},
        "columns": {"type": "string", "description": "column roles of both files, e.g. x=pos_x,y=pos_y,radius=RAD "
                    "(default: the usual names and aliases, any case)"},
        "plane": {"type": "string", "enum": ["xy", "xz", "yz"],
                  "description": "project 3D positions on this plane (3D data are refused without it)"},
    }
    if plot:
        props["field"] = {"type": "string", "default": "E12", "description": "scalar field to draw"}
        props["configuration"] = {"type": "string", "enum": list(CONFIGURATIONS), "default": CONFIGURATIONS[0]}
        props["output"] = {"type": "string", "enum": list(PLOT_TYPES), "description": "default: from Accept, else png"}
    else:
        props["output"] = {"type": "string", "enum": list(OUTPUT_TYPES), "description": "default: from Accept, else json"}
    for name, desc in opts.items():
        props.setdefault(name, {"type": "string", "description": "method option, " + desc})
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {
        "schema": {"type": "object", "required": ["reference", "current"], "properties": props}}}}}


_ERRORS = {s: {"model": ErrorResponse} for s in (400, 406, 408, 413, 415, 422, 503)}


def build_router() -> APIRouter:
    router = APIRouter(tags=["strain"])

    @router.post(
        "/v1/strain",
        openapi_extra=_form_schema(False),
        responses={200: {"model": StrainResponse, "content": {m: {} for m, _ in OUTPUT_TYPES.values()}},
                   **_ERRORS},
        response_class=Response,
    )
    async def strain(request: Request):
        """Strain of `current` relative to `reference` (multipart upload).

        Response by the `output` field or the Accept header: JSON (default;
        NaN as null, tensors as [T11, T12, T21, T22] per particle), NPZ, VTU
        or CSV (the library's writers). Every other form field is a method
        option (see GET /v1/methods)."""
        state = request.app.state
        try:
            with state.uploads.slot():
                job, _ = await _parse(request, COMMON_FIELDS, OUTPUT_TYPES, "json")
        except _ClientGone as e:
            return _client_gone(request, e.when)
        out = await _run_job(request, run_strain, job, state.settings)
        if isinstance(out, Response):
            return out
        body, media, fname, n, timings = out
        return _response(body, media, fname, n, job.started, timings)

    @router.post(
        "/v1/strain/plot",
        openapi_extra=_form_schema(True),
        responses={200: {"model": PlotResponse, "content": {"image/png": {}}}, **_ERRORS},
        response_class=Response,
    )
    async def strain_plot(request: Request):
        """A PNG strain map of one scalar field on the deformed configuration (matplotlib), or with
        `output=json` that PNG base64-encoded plus summary statistics (used by the web page)."""
        state = request.app.state
        try:
            with state.uploads.slot():
                job, extra = await _parse(request, COMMON_FIELDS + PLOT_FIELDS, PLOT_TYPES, "png")
        except _ClientGone as e:
            return _client_gone(request, e.when)
        field = str(extra.get("field") or "E12").strip()
        configuration = str(extra.get("configuration") or CONFIGURATIONS[0]).strip()
        if configuration not in CONFIGURATIONS:
            raise ServiceError(422, "invalid_input",
                               f"configuration must be 'current' or 'reference', got {configuration!r}")
        out = await _run_job(request, run_plot, job, state.settings, field, configuration)
        if isinstance(out, Response):
            return out
        body, media, fname, n, timings = out
        return _response(body, media, fname, n, job.started, timings)

    return router
