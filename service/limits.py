"""Upload guard (ASGI middleware: size, idle timeout, minimum rate) and the bounded pools of slots.

The size limit is enforced twice, both before the body is in memory:

* an honest ``Content-Length`` above the limit is refused at once, without
  reading a byte of the body;
* a missing or lying ``Content-Length`` (chunked uploads) is caught by counting
  the bytes as they are received: the request is aborted with ``413`` as soon
  as the count passes the limit, so at most one chunk beyond it is ever held.

While the body is arriving, every ``receive`` waits at most ``idle_s`` for the
next piece, and after that grace period the mean rate must stay above
``min_bytes_per_s``: a client trickling a byte every few seconds is cut off
with ``408`` instead of holding its upload slot for the whole upload timeout.
Two pools bound the work: *upload* slots (requests receiving their body) and
*job* slots (computations); a job slot is taken only once the upload is
complete, so slow clients can never starve the computations.
"""
from __future__ import annotations

import time
from contextlib import contextmanager

import anyio

from .errors import ServiceError, send_error

__all__ = ["BodyLimitMiddleware", "BodyTooLarge", "UploadTooSlow", "JobSlots"]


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


class UploadTooSlow(ServiceError):
    def __init__(self, message: str, detail: dict):
        super().__init__(408, "upload_timeout", message, detail, headers={"Connection": "close"})


class BodyLimitMiddleware:
    """Pure ASGI middleware: refuse request bodies larger than ``max_bytes`` (413), and bodies that
    stall for ``idle_s`` or arrive slower than ``min_bytes_per_s`` after the first ``idle_s`` (408)."""

    def __init__(self, app, max_bytes: int, idle_s: float | None = None, min_bytes_per_s: int | None = None):
        self.app = app
        self.max_bytes = int(max_bytes)
        self.idle_s = idle_s
        self.min_rate = min_bytes_per_s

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
        body_done = False
        t0 = time.monotonic()
        idle, min_rate = self.idle_s, self.min_rate

        async def counting_receive():
            nonlocal received, body_done
            if body_done or idle is None:
                message = await receive()  # after the body: only the disconnect is left to wait for
            else:
                with anyio.move_on_after(idle) as scope:
                    message = await receive()
                if scope.cancelled_caught:
                    raise UploadTooSlow(f"no upload data for {idle:g} s after {received} bytes "
                                        "(FEM_STRAIN_UPLOAD_IDLE_S)", {"idle_s": idle, "received_bytes": received})
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
                body_done = not message.get("more_body", False)
                elapsed = time.monotonic() - t0
                if not body_done and min_rate and elapsed > idle and received < min_rate * elapsed:
                    raise UploadTooSlow(
                        f"upload too slow: {received} bytes in {elapsed:.0f} s, below the minimum of "
                        f"{min_rate / 1024:g} KiB/s (FEM_STRAIN_UPLOAD_MIN_KBS)",
                        {"received_bytes": received, "elapsed_s": round(elapsed, 3), "min_bytes_per_s": min_rate})
            return message

        async def tracking_send(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except (BodyTooLarge, UploadTooSlow) as e:  # raised while a route was still reading the body
            if started:
                raise
            await send_error(send, e.status, e.code, e.message, e.detail)  # (send_error closes too)


class JobSlots:
    """At most ``n`` holders at once (jobs, or uploads being received); used only from the event loop
    thread (no lock needed). ``what`` and ``setting`` name the pool in the 503 message."""

    def __init__(self, n: int, retry_after_s: int, what: str = "strain job(s)", setting: str = "max_jobs"):
        self.n = int(n)
        self.retry_after_s = int(retry_after_s)
        self.what = what
        self.setting = setting
        self.running = 0
        self.rejected = 0

    def acquire(self) -> None:
        """Take a slot, or raise 503 with ``Retry-After``; pair with :meth:`release`."""
        if self.running >= self.n:
            self.rejected += 1
            raise ServiceError(
                503, "busy",
                f"the server is running its maximum of {self.n} {self.what}; retry in {self.retry_after_s} s",
                {self.setting: self.n, "retry_after_s": self.retry_after_s},
                headers={"Retry-After": str(self.retry_after_s)},
            )
        self.running += 1

    def try_acquire(self) -> bool:
        """Take a slot if one is free (no 503: for work that is only worth doing when there is room)."""
        if self.running >= self.n:
            return False
        self.running += 1
        return True

    def release(self) -> None:
        self.running -= 1

    @contextmanager
    def slot(self):
        """Hold a slot for the duration of the block, or raise 503 with ``Retry-After``."""
        self.acquire()
        try:
            yield
        finally:
            self.release()
