"""One JSON error shape for every error the service returns.

``{"error": {"code": str, "message": str, "detail": object | null}}``, encoded by the
service's one JSON encoder (orjson, :func:`service.encode.dumps`), as its results are.

``code`` is a stable machine-readable word (``payload_too_large``,
``too_many_particles``, ``job_too_large``, ``unsupported_format``, ``unreadable_file``,
``invalid_input``, ``missing_field``, ``validation_error``, ``busy``, ``upload_timeout``,
``not_found``, ``method_not_allowed``, ``not_acceptable``, ``bad_request``,
``internal_error``); ``message`` is meant for a person and says what to change;
``detail`` carries structured context (which upload, the limit, FastAPI's
validation errors) or ``null``.

Library exceptions map to statuses here and nowhere else (:func:`from_library`;
:mod:`service.jobs` raises them, wrapped in :class:`~service.jobs.JobFailed` where
the mapping needs to know which upload or which options): ``ReadLimitError`` ->
413 (``too_many_particles`` / ``payload_too_large``, naming the setting),
``JobTooLarge`` and ``MemoryError`` -> 413 ``job_too_large``, ``ReadError`` -> 422
``unreadable_file`` (the message names the upload and the line), ``InputError`` ->
422 ``invalid_input``, numeric failures (overflow...) -> 422; a job past its
wall-clock limit -> 413 ``job_timeout``; invalid form fields (the pydantic models of
:mod:`service.schemas`) -> 422 ``invalid_input``; unknown formats -> 415; a full job
queue -> 503 with ``Retry-After``. Anything else is a bug: 500 with a generic
message (the traceback goes to the log, never to the client).
"""
from __future__ import annotations

import logging
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

import fem_strain
from fem_strain import InputError, ReadError
from fem_strain.io import ReadLimitError
from fem_strain.methods.budget import JobTooLarge

from .encode import dumps
from .jobs import NUMERIC_FAILURES, JobFailed

__all__ = ["ServiceError", "ErrorResponse", "error_body", "error_response", "from_library", "from_validation", "job_timeout",
           "unsupported_format", "install_error_handlers", "send_error"]

log = logging.getLogger(__name__)

_STATUS_CODES = {
    400: "bad_request",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    408: "upload_timeout",
    413: "payload_too_large",
    415: "unsupported_format",
    422: "invalid_input",
    503: "busy",
    500: "internal_error",
}


class ServiceError(Exception):
    """An error with an HTTP status, a stable code, a message and optional detail."""

    def __init__(self, status: int, code: str, message: str, detail=None, headers: dict | None = None):
        super().__init__(message)
        self.status = int(status)
        self.code = code
        self.message = message
        self.detail = detail
        self.headers = dict(headers or {})


def error_body(code: str, message: str, detail=None) -> dict:
    return {"error": {"code": code, "message": message, "detail": detail}}


class ErrorResponse(JSONResponse):
    """A JSON error response encoded by the service's one JSON encoder (:func:`service.encode.dumps`:
    UTF-8, numpy values and non-finite floats in ``detail`` as numbers and ``null``)."""

    def render(self, content) -> bytes:
        return dumps(content)


def error_response(status: int, code: str, message: str, detail=None, headers=None) -> ErrorResponse:
    return ErrorResponse(error_body(code, message, detail), status_code=status, headers=headers)


#: ReadLimits field -> (error code, the settings that set it on this server)
_READ_LIMITS = {"max_particles": ("too_many_particles", "FEM_STRAIN_MAX_PARTICLES"),
                "max_decompressed_bytes": ("payload_too_large", "FEM_STRAIN_MAX_UPLOAD_MB / FEM_STRAIN_MAX_JOB_MB"),
                "max_line_bytes": ("payload_too_large", None),
                "max_npz_members": ("payload_too_large", None)}


def from_library(exc: BaseException) -> ServiceError:
    """The HTTP error of a library exception raised by a job (a :class:`JobFailed` carries its context)."""
    upload, options = None, None
    if isinstance(exc, JobFailed):
        upload, options, exc = exc.upload, exc.options, exc.error
    where = {"file": upload.field, "filename": upload.filename} if upload is not None else None
    if isinstance(exc, ReadLimitError):
        code, var = _READ_LIMITS.get(exc.limit, ("payload_too_large", None))
        message = str(exc)
        if exc.limit == "max_particles":
            message = f"{message}; this server accepts at most {exc.maximum} per file ({var})"
        elif var:
            message = f"{message}; set on this server by {var}"
        return ServiceError(413, code, message, {**(where or {}), "limit": exc.maximum, "limit_name": exc.limit})
    if isinstance(exc, JobTooLarge):
        var = "FEM_STRAIN_MAX_JOB_MB" if exc.kind == "bytes" else "FEM_STRAIN_MAX_JOB_S"
        return ServiceError(413, "job_too_large", f"{exc} (this server's budget per job: {var})",
                            {"option": exc.option, "needed": exc.needed, "limit": exc.limit, "unit": exc.kind})
    if isinstance(exc, ReadError):
        return ServiceError(422, "unreadable_file", str(exc), where)
    if isinstance(exc, InputError):
        if upload is not None:  # a reader's InputError (bad columns, plane...) about this upload
            return ServiceError(422, "unreadable_file", f"{upload.source}: {exc}", where)
        return ServiceError(422, "invalid_input", str(exc))
    if isinstance(exc, MemoryError):  # options that ask for a huge grid/neighbourhood, or a file too big
        return ServiceError(
            413, "job_too_large",
            f"the computation needs more memory than this server can give ({exc or 'MemoryError'}); "
            "use fewer particles or smaller method options (e.g. a coarser grid_spacing / smaller grid_shape)")
    if isinstance(exc, NUMERIC_FAILURES):
        text = str(exc)
        if len(text) > 200:
            text = text[:200] + "..."
        return ServiceError(
            422, "invalid_input",
            f"the computation failed numerically with these inputs ({type(exc).__name__}: {text}); "
            f"check the magnitudes of the method options {sorted(options or ()) or '(none given)'} and the "
            "coordinates")
    raise TypeError(f"not a library failure: {type(exc).__name__}") from exc


def unsupported_format(exc: InputError, field: str, filename: str | None) -> ServiceError:
    """415 for an upload whose format ``fem_strain.format_for`` cannot tell (``exc``)."""
    what = f"{field} file {filename!r}" if filename else f"{field} upload (sent without a file name)"
    known = ", ".join(f"{f['name']} ({' '.join(f['extensions'])})" for f in fem_strain.formats() if f["can_read"])
    return ServiceError(415, "unsupported_format",
                        f"{what}: cannot tell its format ({exc}); name the file with a known "
                        f"extension or send the 'format' form field",
                        {"file": field, "filename": filename, "known_formats": known})


def from_validation(exc: ValidationError) -> ServiceError:
    """422 ``invalid_input`` for form fields refused by a :mod:`service.schemas` model (first one named)."""
    errors = []
    for e in exc.errors(include_url=False):
        msg = str(e["ctx"]["error"]) if e.get("type") == "value_error" and "error" in e.get("ctx", {}) else e["msg"]
        errors.append({"loc": [str(p) for p in e.get("loc", ())], "msg": msg, "type": str(e.get("type", ""))})
    first = errors[0]
    name = ".".join(first["loc"])
    # a check across fields (a model validator: vmin < vmax) has no location; its message names the fields
    message = f"form field {name!r}: {first['msg']}" if name else first["msg"]
    return ServiceError(422, "invalid_input", message, errors)


def job_timeout(max_job_s: float, stage: str) -> ServiceError:
    return ServiceError(413, "job_timeout",
                        f"the job ran longer than this server's limit of {max_job_s:g} s per job "
                        f"(FEM_STRAIN_MAX_JOB_S); it was stopped while {stage}. Use fewer particles, a coarser "
                        "grid or smaller neighbourhoods", {"max_job_s": max_job_s, "stage": stage})


async def send_error(send, status: int, code: str, message: str, detail=None, headers=None) -> None:
    """Send a complete error response on a raw ASGI ``send`` (for middleware, before routing)."""
    body = dumps(error_body(code, message, detail))
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
           (b"connection", b"close")]
    raw += [(k.lower().encode(), str(v).encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


def install_error_handlers(app: FastAPI) -> None:
    """Route every exception type to the one error shape."""

    @app.exception_handler(ServiceError)
    async def _service(request: Request, exc: ServiceError):
        return error_response(exc.status, exc.code, exc.message, exc.detail, exc.headers)

    @app.exception_handler(InputError)  # library errors raised by a job
    @app.exception_handler(JobFailed)
    async def _library(request: Request, exc: Exception):
        e = from_library(exc)
        return error_response(e.status, e.code, e.message, e.detail)

    @app.exception_handler(ValidationError)  # the form models of service.schemas
    async def _form(request: Request, exc: ValidationError):
        e = from_validation(exc)
        return error_response(e.status, e.code, e.message, e.detail)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = [
            {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
            for e in exc.errors()
        ]
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        where = ".".join(str(p) for p in first["loc"])
        return error_response(422, "validation_error", f"{where}: {first['msg']}" if where else first["msg"],
                              errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        status = exc.status_code
        code = _STATUS_CODES.get(status, "http_error")
        if isinstance(exc.detail, str) and exc.detail:
            message = exc.detail
        else:
            message = HTTPStatus(status).phrase if status in HTTPStatus._value2member_map_ else "error"
        if status == 404:
            message = f"no such resource: {request.method} {request.url.path} (see /docs for the API)"
        elif status == 405:
            message = f"method {request.method} is not allowed on {request.url.path}"
        return error_response(status, code, message, None, getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        log.exception("internal error on %s %s", request.method, request.url.path)
        return error_response(500, "internal_error",
                              "internal server error; this is a bug in the service, please report it")
