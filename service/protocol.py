"""uvicorn's httptools HTTP/1.1 protocol, with a request body that is not copied twice on its way.

uvicorn's ``HttpToolsProtocol.on_body`` appends every chunk the parser hands over (a ``bytes``) to a
``bytearray``, and its ``receive()`` sends ``bytes(that bytearray)`` on: two copies of every byte of
the upload before the application sees it. Here a chunk that arrives while nothing is waiting is
kept as the ``bytes`` it is (``bytes(b)`` of a ``bytes`` is the object itself, no copy); only chunks
that arrive while an earlier one is still waiting are joined, as uvicorn does. Nothing else changes
(the same parser, flow control, limits and messages); ``tests/service/test_service_server.py`` runs
the whole service through it.

The socket is also read in larger pieces (``READ_SIZE``, 1 MiB instead of asyncio's 256 KiB): fewer
``data_received`` -> ``receive()`` round trips through the event loop and the middleware for a
multi-megabyte upload. (Reading stays paused while a chunk waits for the application, as in uvicorn.)
"""
from __future__ import annotations

from uvicorn.protocols.http import httptools_impl
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

__all__ = ["ServiceHttpProtocol", "READ_SIZE"]

#: bytes asked of the socket per read (asyncio's selector transport reads 256 KiB)
READ_SIZE = 1 << 20


class ServiceHttpProtocol(HttpToolsProtocol):
    """``HttpToolsProtocol`` (httptools parser) whose request body chunks reach the application
    without the two copies of uvicorn's own (see the module's docstring)."""

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        if READ_SIZE and hasattr(transport, "max_size"):  # asyncio's selector transport (not uvloop's)
            transport.max_size = READ_SIZE

    def on_body(self, body: bytes) -> None:
        cycle = self.cycle
        if (self.parser.should_upgrade() and self._should_upgrade()) or cycle.response_complete:
            return
        if cycle.body:
            cycle.body += body  # (a chunk still waits: joined, as uvicorn does)
        else:
            cycle.body = body  # kept as it is: uvicorn's receive() sends bytes(body), the same object
        if len(cycle.body) > httptools_impl.HIGH_WATER_LIMIT:
            self.flow.pause_reading()
        cycle.message_event.set()
