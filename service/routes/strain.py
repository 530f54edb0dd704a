"""POST /v1/strain and POST /v1/strain/plot: multipart uploads in, strain fields out.

The body is parsed here (not by FastAPI's ``File``/``Form`` parameters) so
that the request holds an *upload* slot while its body arrives (a server with
all upload slots taken answers 503 at once) and a *job* slot only once the
upload is complete (slow clients never hold compute). The body is received
whole and split in memory (:mod:`service.multipart`); its text fields are then
validated by one pydantic model (:class:`service.schemas.StrainForm` /
:class:`~service.schemas.PlotForm`, also the source of the OpenAPI schema), and
every form field that is not one of the model's is handed to the library as a
method option (an unknown option is the library's 422, with the list of valid ones).

While its job runs in a worker thread, the request watches its connection:
a client that goes away, or a job past ``FEM_STRAIN_MAX_JOB_S``, stops the job
at its next stage or step (see :class:`service.jobs.JobControl`); the slot is freed when
the worker returns. A disconnect is one ``info`` log line, not an error. An NPZ body is
sent while the worker still writes it (:mod:`service.stream`), with its Content-Length.
"""
from __future__ import annotations

import asyncio
import logging
import time

import anyio
from fastapi import APIRouter, Request, Response
from fastapi.responses import StreamingResponse
from pydantic import ValidationError
from starlette.requests import ClientDisconnect

import fem_strain
from fem_strain.result import check_element_fields

from ..errors import ServiceError, from_validation, job_timeout, unsupported_format
from ..jobs import (OUTPUT_TYPES, PLOT_TYPES, STREAMED_OUTPUTS, JobControl, JobStopped, ReadAhead, StrainJob, Upload,
                    run_plot, run_strain)
from ..multipart import FilePart, FirstFilePart, MultipartError, boundary_of, parse_multipart, receive_body
from ..stream import BodyPieces, BodyStream
from ..schemas import AnalysisForm, ErrorResponse, PlotForm, PlotResponse, StrainForm, StrainResponse

__all__ = ["build_router"]

FILE_FIELDS = ("reference", "current")
log = logging.getLogger(__name__)
#: status logged for a request whose client went away (nginx's "client closed request"; never sent)
CLIENT_CLOSED = 499
_MAX_FORM_FIELDS = 64
_MAX_TEXT_FIELD = 64 * 1024


def _negotiate(request: Request, output, choices: dict, default: str) -> str:
    """The output format from the (validated) ``output`` field, else the Accept header (q-values honoured)."""
    if output is not None:
        return output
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


def _upload(files: dict, name: str, form: AnalysisForm) -> Upload:
    """The upload ``name`` as the form reads it (format, frame, columns, plane)."""
    part = files.get(name)
    if part is None:
        raise ServiceError(422, "missing_field",
                           f"missing file {name!r}: POST multipart/form-data with files 'reference' and 'current'",
                           {"file": name})
    filename = part.filename or None
    reference = name == "reference"
    try:
        fmt = fem_strain.format_for(filename, (form.reference_format if reference else form.current_format)
                                    or form.format)
    except fem_strain.InputError as e:
        raise unsupported_format(e, name, filename) from None
    return Upload(field=name, filename=filename, data=part.data, format=fmt,
                  frame=form.reference_frame if reference else form.current_frame, columns=form.column_roles,
                  plane=form.plane, offset=part.offset)


_PART_LIMITS = dict(max_files=len(FILE_FIELDS), max_fields=_MAX_FORM_FIELDS, max_field_size=_MAX_TEXT_FIELD)


class _ReadAheadStarter:
    """``receive_body``'s ``on_chunk``: once the first file part of the body is complete while the rest
    still arrives, start reading it (:class:`service.jobs.ReadAhead`) in a thread of the read-ahead pool.

    Only with a free read-ahead slot (``FEM_STRAIN_MAX_READ_AHEAD``) and a free job slot (with every
    job slot taken the request would most likely be answered 503: no work is spent on it ahead), and
    with the form fields that came before the file (a field sent after it that reads the file
    differently makes the job read it again: :meth:`service.jobs.Upload.read_as`)."""

    def __init__(self, request: Request, model: type[AnalysisForm], boundary: bytes, length: int):
        self._state = request.app.state
        self._model = model
        self._length = length
        self._watch = FirstFilePart(boundary, **_PART_LIMITS)
        self.ahead: ReadAhead | None = None

    def __call__(self, body, n: int) -> None:
        if self._watch.done:
            return
        parts = self._watch.feed(body, n)
        if parts is None or n >= self._length:
            return
        state = self._state
        upload = self._upload(parts)
        if upload is None or state.slots.running >= state.slots.n or not state.read_ahead.try_acquire():
            return
        loop, released = asyncio.get_running_loop(), asyncio.Event()
        self.ahead = ReadAhead(upload, state.settings, lambda: loop.call_soon_threadsafe(released.set))
        task = asyncio.ensure_future(_read_ahead(state, self.ahead, released))
        task.add_done_callback(_retrieve)
        self.ahead.task = task  # (a strong reference: the task runs until the read ends)

    def _upload(self, parts) -> Upload | None:
        name, _ = parts[-1]
        text = {}
        for k, v in parts[:-1]:
            if isinstance(v, FilePart) or k in text:
                return None  # malformed for the form: the whole body's parse reports it
            text[k] = v
        if name not in FILE_FIELDS or name in text:
            return None
        try:
            return _upload({name: parts[-1][1]}, name, self._model.model_validate(text))
        except (ValidationError, ServiceError):
            return None

    def stop(self) -> None:
        if self.ahead is not None:
            self.ahead.stop()


async def _read_ahead(state, ahead: ReadAhead, released: asyncio.Event) -> None:
    """Run the read; hold its slot until the thread has returned *and* its snapshot has been taken by
    the job or dropped (the request ended, failed or read the file otherwise): so at most
    ``FEM_STRAIN_MAX_READ_AHEAD`` snapshots read ahead are in memory at once, however slowly their
    requests' remaining bytes arrive."""
    try:
        await anyio.to_thread.run_sync(ahead.run, limiter=state.read_ahead_limiter)
        await released.wait()
    finally:
        state.read_ahead.release()


async def _read_parts(request: Request, timings: list, starter_for=None) -> list[tuple[str, str | FilePart]]:
    """The form's parts in order: the whole body in memory (bounded by the upload limit), then split.
    Appends the seconds of both steps to ``timings`` (for the ``Server-Timing`` header).
    ``starter_for(boundary, length)``: the ``on_chunk`` of a body of declared length (or None)."""
    ctype = request.headers.get("content-type", "")
    if not ctype.lower().startswith("multipart/form-data"):
        form = await request.form(max_files=0, max_fields=_MAX_FORM_FIELDS, max_part_size=_MAX_TEXT_FIELD)
        return [(k, str(v)) for k, v in form.multi_items()]
    length = request.headers.get("content-length")
    try:
        boundary = boundary_of(ctype)
        length = int(length) if length is not None else None
        on_chunk = starter_for(boundary, length) if starter_for is not None and length else None
        t0 = time.perf_counter()
        body = await receive_body(request.stream(), length, on_chunk)
        t1 = time.perf_counter()
        parts = parse_multipart(body, boundary, **_PART_LIMITS)
        timings += [("receiving the upload", t1 - t0), ("parsing the form", time.perf_counter() - t1)]
        return parts
    except MultipartError as e:
        raise ServiceError(400, "bad_request", f"malformed multipart body: {e}") from None


async def _parse(request: Request, model: type[AnalysisForm], output_choices: dict, default_output: str):
    starter = None

    def starter_for(boundary: bytes, length: int):
        nonlocal starter
        if request.app.state.read_ahead.n > 0:
            starter = _ReadAheadStarter(request, model, boundary, length)
        return starter

    try:
        job, form = await _parse_form(request, model, output_choices, default_output, starter_for)
    except BaseException:
        if starter is not None:
            starter.stop()  # the request failed or went away: its read-ahead stops at its next read
        raise
    ahead = starter.ahead if starter is not None else None
    if ahead is not None:
        target = job.reference if ahead.upload.field == "reference" else job.current
        if ahead.upload.read_as() == target.read_as():
            job.read_ahead = ahead
        else:  # a form field after the file reads it otherwise: the job reads it again
            ahead.stop()
    return job, form


async def _parse_form(request: Request, model: type[AnalysisForm], output_choices: dict, default_output: str,
                      starter_for=None):
    started = time.perf_counter()
    timeout = request.app.state.settings.upload_timeout_s
    upload_timings = []
    try:
        with anyio.fail_after(timeout):
            parts = await _read_parts(request, upload_timings, starter_for)
    except ClientDisconnect:
        raise _ClientGone("during the upload") from None
    except TimeoutError:
        raise ServiceError(408, "upload_timeout",
                           f"the upload was not received within {timeout:g} s (FEM_STRAIN_UPLOAD_TIMEOUT_S)",
                           {"timeout_s": timeout}, headers={"Connection": "close"}) from None
    files, text = {}, {}
    for name, value in parts:
        if name in files or name in text:
            n = sum(1 for k, _ in parts if k == name)
            raise ServiceError(422, "invalid_input", f"form field {name!r} given {n} times; give it once")
        if name in FILE_FIELDS:
            if not isinstance(value, FilePart):
                raise ServiceError(422, "missing_field", f"form field {name!r} must be a file upload, not a text "
                                   "value", {"file": name})
            files[name] = value
        elif isinstance(value, FilePart):
            raise ServiceError(422, "invalid_input", f"form field {name!r} must be a text value, not a file")
        else:
            text[name] = value
    try:
        form = model.model_validate(text)
    except ValidationError as e:
        raise from_validation(e) from None
    output = _negotiate(request, form.output, output_choices, default_output)
    try:
        element = check_element_fields(form.element, output, form.method)
    except fem_strain.InputError as e:  # of a csv response, or of fd/lsq (no triangles): before any work
        hint = " (or json)" if output == "csv" else ""
        raise ServiceError(422, "invalid_input", f"{e}{hint}", {"field": "element_fields"}) from None
    reference = _upload(files, "reference", form)
    current = _upload(files, "current", form)
    job = StrainJob(reference, current, form.method, form.fields, form.options, form.common_only, output, started,
                    upload_timings, element)
    return job, form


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


async def _run_job(request: Request, fn, *args, streamed: bool = False) -> Response | tuple | _Streaming:
    """Run ``fn(*args, control)`` in a worker thread under a job slot, watching the client and the clock.

    Returns ``fn``'s result, or the Response for a client that went away; a job past the wall-clock
    limit is answered with 413 ``job_timeout`` at once (its worker stops at its next stage or step).
    With ``streamed``, the job (``args[0]``) gets a :class:`~service.stream.BodyStream` to write its
    body into, and a :class:`_Streaming` is returned as soon as the body starts (the worker is still
    writing it; the disconnect watcher and the job's task are handed over)."""
    state = request.app.state
    settings = state.settings
    state.slots.acquire()  # 503 if full: the upload is complete, nothing else is waiting on this slot
    control = JobControl(time.monotonic() + settings.max_job_s)
    stream = None
    if streamed:
        stream = BodyStream(asyncio.get_running_loop(), check=lambda: control.step_done("sending"))
        args[0].stream = stream

    async def work():
        try:
            out = await anyio.to_thread.run_sync(fn, *args, control, limiter=state.limiter)
            control.mark("sending")  # closes the last stage's timing
            return out
        finally:
            state.slots.release()  # when the worker returns, not before: its memory is still in use until then

    task = asyncio.ensure_future(work())
    watcher = asyncio.ensure_future(_wait_disconnect(request))
    waiting = {task, watcher}
    started = None
    if stream is not None:
        started = asyncio.ensure_future(stream.started.wait())
        waiting.add(started)
    handed_over = False
    try:
        done, _ = await asyncio.wait(waiting, timeout=settings.max_job_s, return_when=asyncio.FIRST_COMPLETED)
        if stream is not None and stream.head is not None:  # the body has started (the job may be done too)
            handed_over = True
            return _Streaming(stream, task, watcher, control)
    except asyncio.CancelledError:  # the server is shutting down or the connection task was cancelled
        control.stop("disconnect")
        task.add_done_callback(_retrieve)
        raise
    finally:
        if started is not None:
            started.cancel()
        if not handed_over:
            watcher.cancel()
    if task in done:
        try:
            return task.result() + (control.timings,)
        except JobStopped as e:
            if e.reason == "disconnect":
                return _client_gone(request, f"before {e.stage}")
            raise job_timeout(settings.max_job_s, e.stage) from None
    task.add_done_callback(_retrieve)
    if watcher in done and not watcher.cancelled():
        control.stop("disconnect")
        return _client_gone(request, f"while {control.stage}")
    control.stop("timeout")
    raise job_timeout(settings.max_job_s, control.stage)


class _Streaming:
    """A job whose body is being written (see :func:`_run_job`): the stream, the job's task, the
    disconnect watcher and the control, for :class:`_StreamedBody`."""

    def __init__(self, stream: BodyStream, task: asyncio.Future, watcher: asyncio.Future, control: JobControl):
        self.stream, self.task, self.watcher, self.control = stream, task, watcher, control


_SEND_CHUNK = 1 << 20


class _ChunkedBody(Response):
    """A complete body (``bytes``, or the pieces of a :class:`~service.stream.BodyPieces`) sent in
    1 MiB slices, with Content-Length.

    Handing the server one 15 MB ``bytes`` makes asyncio's transport buffer it
    whole and shift the remainder after every partial socket send (quadratic
    memmoves); slices let the server's flow control pace the writes instead.
    The slices are views of the body, not copies (uvicorn's h11 and httptools
    writers and the test client take any bytes-like object)."""

    def __init__(self, body, media_type: str, headers: dict):
        pieces = (body.pieces if isinstance(body, BodyPieces) else [body]) or [b""]
        self._pieces = pieces
        super().__init__(content=pieces[0] if len(pieces) == 1 else b"", media_type=media_type, headers=headers)
        if len(pieces) != 1:
            size = str(sum(len(p) for p in pieces)).encode()
            self.raw_headers = [(k, size if k == b"content-length" else v) for k, v in self.raw_headers]

    async def __call__(self, scope, receive, send):
        await send({"type": "http.response.start", "status": self.status_code, "headers": self.raw_headers})
        last = len(self._pieces) - 1
        for k, piece in enumerate(self._pieces):
            view = memoryview(piece)
            for start in range(0, max(len(view), 1), _SEND_CHUNK):
                end = start + _SEND_CHUNK
                await send({"type": "http.response.body", "body": view[start:end],
                            "more_body": end < len(view) or k < last})


class _StreamedBody(StreamingResponse):
    """A body sent while its job's worker writes it (no Content-Length: chunked), in 1 MiB slices.

    A client that goes away meanwhile stops the writer (it raises JobStopped at its next piece);
    a writer that fails or runs out of time cuts the body short and the connection is closed, so
    the client sees an incomplete response, never a complete-looking truncated one."""

    def __init__(self, streaming: _Streaming, request: Request, headers: dict, media: str):
        self._job = streaming
        self._request = request
        super().__init__(self._job.stream.pieces(), headers=headers, media_type=media)

    async def __call__(self, scope, receive, send):
        job = self._job
        job.watcher.add_done_callback(lambda w: w.cancelled() or job.control.stop("disconnect"))
        job.task.add_done_callback(_retrieve)
        try:
            await send({"type": "http.response.start", "status": self.status_code, "headers": self.raw_headers})
            async for piece in self.body_iterator:
                view = memoryview(piece)
                for start in range(0, len(view), _SEND_CHUNK):
                    await send({"type": "http.response.body", "body": view[start:start + _SEND_CHUNK],
                                "more_body": True})
            await send({"type": "http.response.body", "body": b"", "more_body": False})
        except JobStopped as e:
            if e.reason == "disconnect":
                _client_gone(self._request, f"while {e.stage}")
                return  # (uvicorn closes the connection quietly: the client is gone)
            log.warning("strain job stopped (%s) while %s its response; the body was cut short", e.reason, e.stage)
            raise
        finally:
            job.control.stop("disconnect")  # no-op once the writer has finished; else it stops at its next piece
            job.watcher.cancel()


def _stop_read_ahead(job: StrainJob) -> None:
    """A job that ended (or never ran: 503, a failure) leaves no read-ahead running (a no-op once taken)."""
    if job.read_ahead is not None:
        job.read_ahead.stop()


def _job_timings(job: StrainJob, timings: list) -> list:
    """The stages of the upload, the read-ahead (it overlapped the receipt) and the job."""
    ahead = job.read_ahead
    extra = [("reading ahead", ahead.seconds)] if ahead is not None and ahead.seconds is not None else []
    return job.upload_timings + extra + timings


_TIMING_NAMES = {"receiving the upload": "receive", "parsing the form": "parse", "reading ahead": "read-ahead",
                 "reading the reference file": "read-reference", "reading the current file": "read-current",
                 "checking the job budget": "budget", "computing strain": "compute",
                 "encoding the response": "encode", "drawing the plot": "plot"}


def _response(body: bytes | _Streaming, media: str, filename: str, n: int, started: float, timings=(),
              request: Request | None = None, size: int | None = None) -> Response:
    """The 200 response: ``body`` complete, or a :class:`_Streaming` job still writing it (then
    ``X-Elapsed-Seconds`` and ``Server-Timing`` cover the time until its body starts, and ``size``,
    when known, is its Content-Length; else it goes out chunked)."""
    headers = {"X-Particles": str(n), "X-Elapsed-Seconds": f"{time.perf_counter() - started:.6f}"}
    if isinstance(body, _Streaming) and size is not None:
        headers["Content-Length"] = str(size)
    if timings:  # the job's stages, for browsers' network panels and benchmarks/service_load.py
        headers["Server-Timing"] = ", ".join(f"{_TIMING_NAMES.get(stage, 'other')};dur={1000 * s:.1f}"
                                             for stage, s in timings)
    if not media.startswith("application/json"):
        headers["Content-Disposition"] = f'attachment; filename="{filename}"'
    if isinstance(body, _Streaming):
        return _StreamedBody(body, request, headers, media)
    return _ChunkedBody(body, media, headers)


def _form_schema(model: type[AnalysisForm]) -> dict:
    """OpenAPI multipart schema: the two files, the model's fields, and the method options (from the library)."""
    props = {
        "reference": {"type": "string", "format": "binary", "description": "reference (undeformed) particle file"},
        "current": {"type": "string", "format": "binary", "description": "current (deformed) particle file"},
    }
    for name, prop in model.model_json_schema()["properties"].items():
        prop = dict(prop)
        prop.pop("title", None)
        alts = [a for a in prop.pop("anyOf", ()) if a.get("type") != "null"]  # optional: a form field left out
        if len(alts) == 1:
            prop = {**alts[0], **prop}
        props[name] = prop
    for m in fem_strain.describe_methods():
        for o in m["options"]:
            props.setdefault(o["name"], {"type": "string", "description": f"method option, {m['name']}: "
                                         f"{o['description']} (default {o['default']!r})"})
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {
        "schema": {"type": "object", "required": list(FILE_FIELDS), "properties": props}}}}}


_ERRORS = {s: {"model": ErrorResponse} for s in (400, 406, 408, 413, 415, 422, 503)}


def build_router() -> APIRouter:
    router = APIRouter(tags=["strain"])

    @router.post(
        "/v1/strain",
        openapi_extra=_form_schema(StrainForm),
        responses={200: {"model": StrainResponse, "content": {m: {} for m, _ in OUTPUT_TYPES.values()}},
                   **_ERRORS},
        response_class=Response,
    )
    async def strain(request: Request):
        """Strain of `current` relative to `reference` (multipart upload).

        Response by the `output` field or the Accept header: JSON (default;
        NaN as null, tensors as [T11, T12, T21, T22] per particle), NPZ, VTU
        or CSV (the library's writers). Per-triangle (FEM element) values
        only with `element_fields` (NPZ, VTU, JSON `elements`; the triangles
        themselves are always in NPZ and VTU). Every other form field is a
        method option (see GET /v1/methods)."""
        state = request.app.state
        try:
            with state.uploads.slot():
                job, _ = await _parse(request, StrainForm, OUTPUT_TYPES, "json")
        except _ClientGone as e:
            return _client_gone(request, e.when)
        try:
            out = await _run_job(request, run_strain, job, state.settings,
                                 streamed=state.settings.stream_responses and job.output in STREAMED_OUTPUTS)
        finally:
            _stop_read_ahead(job)
        if isinstance(out, Response):
            return out
        if isinstance(out, _Streaming):
            media, fname, n, timings, size = out.stream.head
            return _response(out, media, fname, n, job.started, _job_timings(job, timings), request, size)
        body, media, fname, n, timings = out
        return _response(body, media, fname, n, job.started, _job_timings(job, timings))

    @router.post(
        "/v1/strain/plot",
        openapi_extra=_form_schema(PlotForm),
        responses={200: {"model": PlotResponse, "content": {"image/png": {}}}, **_ERRORS},
        response_class=Response,
    )
    async def strain_plot(request: Request):
        """A PNG strain map of one scalar field on the deformed configuration (matplotlib), or with
        `output=json` that PNG base64-encoded plus summary statistics (used by the web page)."""
        state = request.app.state
        try:
            with state.uploads.slot():
                job, form = await _parse(request, PlotForm, PLOT_TYPES, "png")
        except _ClientGone as e:
            return _client_gone(request, e.when)
        field, configuration = form.field.strip(), form.configuration
        scale = {"vmin": form.vmin, "vmax": form.vmax, "cmap": form.cmap}
        try:
            out = await _run_job(request, run_plot, job, state.settings, field, configuration, scale)
        finally:
            _stop_read_ahead(job)
        if isinstance(out, Response):
            return out
        body, media, fname, n, timings = out
        return _response(body, media, fname, n, job.started, _job_timings(job, timings))

    return router
