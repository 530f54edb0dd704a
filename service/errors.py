"""One JSON error shape for every error the service returns.

``{"error": {"code": str, "message": str, "detail": object | null}}``

``code`` is a stable machine-readable word (``payload_too_large``,
``too_many_particles``, ``job_too_large``, ``unsupported_format``, ``unreadable_file``,
``invalid_input``, ``missing_field``, ``validation_error``, ``busy``, ``upload_timeout``,
``not_found``, ``method_not_allowed``, ``not_acceptable``, ``bad_request``,
``internal_error``); ``message`` is meant for a person and says what to change;
``detail`` carries structured context (which upload, the limit, FastAPI's
validation errors) or ``null``.

Library exceptions map to statuses here and nowhere else: ``ReadError`` -> 422
(the message names the upload and the line), ``InputError`` -> 422; limits
-> 413; unknown formats -> 415; a full job queue -> 503 with ``Retry-After``.
Anything else is a bug: 500 with a generic message (the traceback goes to the
log, never to the client).
"""
from __future__ import annotations

import json
import logging
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from fem_strain import InputError, ReadError

__all__ = ["ServiceError", "error_body", "error_response", "install_error_handlers", "send_error"]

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


def error_response(status: int, code: str, message: str, detail=None, headers=None) -> JSONResponse:
    return JSONResponse(error_body(code, message, detail), status_code=status, headers=headers)


def from_library(exc: InputError, status: int = 422) -> ServiceError:
    code = "unreadable_file" if isinstance(exc, ReadError) else "invalid_input"
    return ServiceError(status, code, str(exc))


async def send_error(send, status: int, code: str, message: str, detail=None, headers=None) -> None:
    """Send a complete error response on a raw ASGI ``send`` (for middleware, before routing)."""
    body = json.dumps(error_body(code, message, detail)).encode()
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

    @app.exception_handler(InputError)  # a library error that escaped a route's own mapping
    async def _input(request: Request, exc: InputError):
        e = from_library(exc)
        return error_response(e.status, e.code, e.message)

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
