"""``service.protocol.ServiceHttpProtocol`` (uvicorn's httptools protocol with a request body that is not
copied twice): the application receives exactly the bytes the client sent, in order, whatever the
pieces they arrive in, as with uvicorn's own protocol (a real loopback socket, in-process server)."""
from __future__ import annotations

import asyncio
import hashlib
import os
import socket
import threading
import time

import pytest

pytest.importorskip("httptools")

from uvicorn.config import Config
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
from uvicorn.server import ServerState

from service.protocol import READ_SIZE, ServiceHttpProtocol


async def _echo(scope, receive, send):
    """Answers the sha256 of the body received, its length, the number of messages and their types."""
    if scope["type"] != "http":
        return
    digest, n, messages, types = hashlib.sha256(), 0, 0, set()
    while True:
        message = await receive()
        body = message.get("body", b"")
        types.add(type(body).__name__)
        digest.update(body)
        n += len(body)
        messages += 1
        if not message.get("more_body"):
            break
    reply = f"{digest.hexdigest()} {n} {messages} {','.join(sorted(types))}".encode()
    await send({"type": "http.response.start", "status": 200,
                "headers": [(b"content-length", str(len(reply)).encode())]})
    await send({"type": "http.response.body", "body": reply})


class _Server:
    """An asyncio server on a free loopback port speaking ``protocol_cls`` in a thread of its own."""

    def __init__(self, protocol_cls, app=_echo):
        self.protocol_cls = protocol_cls
        self.app = app
        self.transports = []
        self._ready = threading.Event()
        self._thread = threading.Thread(target=asyncio.run, args=(self._main(),), daemon=True)

    async def _main(self):
        loop = asyncio.get_running_loop()
        config = Config(app=self.app, lifespan="off", log_level="warning")
        state = ServerState()
        self._stop = asyncio.Event()

        def factory():
            protocol = self.protocol_cls(config=config, server_state=state, app_state={}, _loop=loop)
            made = protocol.connection_made

            def connection_made(transport):
                self.transports.append(transport)
                made(transport)

            protocol.connection_made = connection_made
            return protocol

        server = await loop.create_server(factory, "127.0.0.1", 0)
        self.port = server.sockets[0].getsockname()[1]
        self._loop = loop
        self._ready.set()
        await self._stop.wait()
        server.close()

    def __enter__(self):
        self._thread.start()
        assert self._ready.wait(10)
        return self

    def __exit__(self, *exc):
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)


def _request(port: int, head: bytes, pieces, pause: float = 0.0) -> bytes:
    """Send ``head`` then each of ``pieces`` (``pause`` seconds apart), return the response's body."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        s.sendall(head)
        for piece in pieces:
            s.sendall(piece)
            if pause:
                time.sleep(pause)
        data = b""
        while b"\r\n\r\n" not in data:
            data += s.recv(65536)
        headers, _, body = data.partition(b"\r\n\r\n")
        length = int([h.split(b":")[1] for h in headers.split(b"\r\n") if h.lower().startswith(b"content-length")][0])
        while len(body) < length:
            body += s.recv(65536)
        return body


def _post(port, body: bytes, pieces, pause=0.0, chunked=False) -> list[str]:
    if chunked:
        head = b"POST / HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
        framed = [b"%x\r\n" % len(p) + p + b"\r\n" for p in pieces] + [b"0\r\n\r\n"]
        return _request(port, head, framed, pause).decode().split()
    head = b"POST / HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n" % len(body)
    return _request(port, head, pieces, pause).decode().split()


@pytest.mark.parametrize("chunked", [False, True])
def test_the_body_arrives_whole_and_in_order_as_with_uvicorns_protocol(chunked):
    body = os.urandom(3 * READ_SIZE + 12345)  # several socket reads, pieces of every size
    cuts = [0, 1, 700, 65536, 65537 + 3, READ_SIZE, READ_SIZE + 17, 2 * READ_SIZE + 5, len(body)]
    pieces = [body[a:b] for a, b in zip(cuts, cuts[1:])]
    expected = hashlib.sha256(body).hexdigest()
    for cls in (ServiceHttpProtocol, HttpToolsProtocol):
        with _Server(cls) as srv:
            for pause in (0.0, 0.02):  # the pieces together (chunks wait and are joined) or one by one
                digest, n, messages, types = _post(srv.port, body, pieces, pause, chunked)
                assert (digest, int(n)) == (expected, len(body)), (cls.__name__, pause)
                assert types == "bytes"
            # an empty body, then a second request on the same connection
            assert _post(srv.port, b"", [])[:2] == [hashlib.sha256(b"").hexdigest(), "0"]


def test_reads_are_one_mib_and_a_lone_chunk_is_handed_over_without_a_copy():
    with _Server(ServiceHttpProtocol) as srv:
        digest, n, messages, _ = _post(srv.port, b"abc" * 100, [b"abc" * 100])
        assert srv.transports[0].max_size == READ_SIZE == 1 << 20
    # the chunk the parser hands over reaches the application as the same object (uvicorn copies it twice)
    seen = []

    class Recording(ServiceHttpProtocol):
        def on_body(self, body):
            seen.append(body)
            super().on_body(body)

    async def app(scope, receive, send):
        if scope["type"] != "http":
            return
        message = await receive()
        seen.append(message["body"])
        while message.get("more_body"):
            message = await receive()
        await send({"type": "http.response.start", "status": 200, "headers": [(b"content-length", b"0")]})
        await send({"type": "http.response.body", "body": b""})

    with _Server(Recording, app) as srv:
        _request(srv.port, b"POST / HTTP/1.1\r\nHost: x\r\nContent-Length: 5000\r\n\r\n", [b"x" * 5000], 0.05)
    assert seen[0] == b"x" * 5000 and seen[-1] is seen[0]
