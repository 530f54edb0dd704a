"""Request-size limit (ASGI middleware) and the bounded pool of job slots.

The size limit is enforced twice, both before the body is in memory:

* an honest ``Content-Length`` above the limit is refused at once, without
  reading a byte of the body;
* a missing or lying ``Content-Length`` (chunked uploads) is caught by counting
  the bytes as they are received: the request is aborted with ``413`` as soon
  as the count passes the limit, so at most one chunk beyond it is ever held.
"""
from __future__ import annotations

from contextlib import contextmanager

from .errors import ServiceError, send_error

__all__ = ["BodyLimitMiddleware", "BodyTooLarge", "JobSlots"]


def _too_large(limit: int) -> tuple[str, dict]:
    mb = limit / (1024 * 1024)
    return (f"request body larger than the limit of {mb:g} MiB ({limit} bytes); "
            f"send smaller files or raise FEM_STRAIN_MAX_UPLOAD_MB on the server",
            {"limit_bytes": limit})


class BodyTooLarge(ServiceError):
    def __init__(self, limit: int):
        msg, detail = _too_large(limit)
        # close the connection: the rest of the oversized body is not worth receiving
        super().__init__(413, "payload_too_large", msg, detail, headers={"Connection": "close"})


class BodyLimitMiddleware:
    """Pure ASGI middleware: refuse request bodies larger than ``max_bytes`` (413)."""

    def __init__(self, app, max_bytes: int):
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_bytes
        for k, v in scope.get("headers", ()):
            if k == b"content-length":
                try:
                    declared = int(v)
                except ValueError:
                    await send_error(send, 400, "bad_request", "Content-Length is not an integer")
                    return
                if declared > limit:
                    msg, detail = _too_large(limit)
                    await send_error(send, 413, "payload_too_large", msg, detail)
                    return
        received = 0
        started = False

        async def counting_receive():
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        async def tracking_send(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except BodyTooLarge as e:  # raised while a route was still reading the body
            if started:
                raise
            await send_error(send, e.status, e.code, e.message, e.detail)  # (send_error closes too)


class JobSlots:
    """At most ``n`` jobs at once; used only from the event loop thread (no lock needed)."""

    def __init__(self, n: int, retry_after_s: int):
        self.n = int(n)
        self.retry_after_s = int(retry_after_s)
        self.running = 0
        self.rejected = 0

    @contextmanager
    def slot(self):
        """Hold a slot for the duration of the block, or raise 503 with ``Retry-After``."""
        if self.running >= self.n:
            self.rejected += 1
            raise ServiceError(
                503, "busy",
                f"the server is running its maximum of {self.n} strain job(s); retry in {self.retry_after_s} s",
                {"max_jobs": self.n, "retry_after_s": self.retry_after_s},
                headers={"Retry-After": str(self.retry_after_s)},
            )
        self.running += 1
        try:
            yield
        finally:
            self.running -= 1
