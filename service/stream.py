"""A response body written by a worker thread while the event loop sends it.

The NPZ writer (``StrainResult.to_npz``, the library's) writes into a
:class:`BodyStream` from the job's worker thread; the event loop takes the
pieces and sends them as they come, so the encoding and the socket writes
overlap instead of following each other, and the body is never held whole
(at 1e5 particles an 18.8 MB NPZ was encoded into one buffer, then sent).
The stream is non-seekable, so ``zipfile`` writes each member's sizes and
CRC in a data descriptor after its data (a valid ZIP that ``numpy.load``
reads; the central directory is the same). The length is not known in
advance: the response has no ``Content-Length`` and goes out chunked.

Memory is bounded: the writer blocks while more than ``max_buffered`` bytes
wait to be sent, and gives up (:class:`~service.jobs.JobStopped`) when the
job is stopped meanwhile (client gone, wall-clock limit).
"""
from __future__ import annotations

import asyncio
import collections
import io
import threading

__all__ = ["BodyStream", "BodyPieces", "npz_size", "write_npz"]

#: writes smaller than this (ZIP and .npy headers) are gathered into one piece before they are queued
_COALESCE = 64 * 1024
#: how often a blocked writer looks at its job's control (seconds)
_POLL_S = 0.5


#: slice of an array's data handed to ``zipfile`` at a time by :func:`write_npz`
_SLICE = 1 << 20


def _plain(a) -> bool:
    """An array whose ``.npy`` bytes are its header and its C-order buffer (no pickle, no odd dtype)."""
    return not (a.dtype.hasobject or a.dtype.names is not None or not type(a.dtype)._legacy)


def _npy_header(a) -> bytes:
    """The ``.npy`` header numpy's ``write_array`` writes for a plain array (format 1.0, else 2.0)."""
    import numpy as np

    header = io.BytesIO()
    d = np.lib.format.header_data_from_array_1_0(a)
    try:
        np.lib.format.write_array_header_1_0(header, d)
    except ValueError:  # a header too long for format 1.0: numpy writes 2.0
        header = io.BytesIO()
        np.lib.format.write_array_header_2_0(header, d)
    return header.getvalue()


def write_npz(fh, arrays: dict) -> None:
    """``numpy.savez(fh, **arrays)`` with the same bytes, written without copying the arrays.

    numpy hands ``zipfile`` each array as one ``tobytes()`` copy, whose CRC is computed whole
    before a byte of it is written; here a C-contiguous array goes in as read-only views of
    1 MiB slices of its own buffer, so the CRC of one slice is computed while the event loop
    sends the one before (``zlib.crc32`` releases the GIL), and no copy of the body is made
    (a :class:`_PieceWriter` keeps read-only views as they are). Anything else (non-contiguous,
    object or structured arrays) is written by numpy's own ``write_array``, as ``savez`` does.
    ``tests/service/test_streaming.py`` compares the bytes with ``numpy.savez``'s."""
    import zipfile

    import numpy as np

    with zipfile.ZipFile(fh, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, value in arrays.items():
            a = np.asanyarray(value)
            with zf.open(key + ".npy", "w", force_zip64=True) as member:  # as numpy.savez (gh-10776)
                if not (_plain(a) and a.flags.c_contiguous):
                    np.lib.format.write_array(member, a, allow_pickle=True)
                    continue
                member.write(_npy_header(a))
                data = memoryview(a.reshape(-1)).cast("B").toreadonly() if a.size else b""
                for start in range(0, len(data), _SLICE):
                    member.write(data[start:start + _SLICE])


def npz_size(arrays: dict) -> int | None:
    """The exact length of ``numpy.savez(stream, **arrays)`` on a non-seekable ``stream``, or None
    when it cannot be known without writing (object or structured arrays: pickled or unusual headers).

    Lets a streamed NPZ go out with a ``Content-Length`` (no chunked framing: uvicorn copies every
    chunk it frames, and clients join the chunks). The layout is what ``numpy.savez`` and ``zipfile``
    write: per member a local header (30 bytes, the name, a 20-byte ZIP64 extra: numpy forces ZIP64),
    the ``.npy`` header (from numpy's own header writer) and data, a 24-byte ZIP64 data descriptor
    (the stream is not seekable); then the central directory (46 bytes, the name, a ZIP64 extra when
    a size or offset passes 2 GiB) and the end record (22 bytes, ZIP64 records before it past 65535
    members or 2 GiB). ``tests/service/test_streaming.py`` checks it against ``numpy.savez``, and
    :meth:`BodyStream.finish` checks every streamed body against it."""
    import numpy as np

    limit = (1 << 31) - 1  # zipfile.ZIP64_LIMIT
    offset = central = 0
    for key, value in arrays.items():
        a = np.asanyarray(value)
        if not _plain(a):
            return None
        name = len((key + ".npy").encode("ascii" if (key + ".npy").isascii() else "utf-8"))
        data = len(_npy_header(a)) + a.nbytes
        zip64_fields = 2 * (data > limit) + (offset > limit)
        central += 46 + name + (4 + 8 * zip64_fields if zip64_fields else 0)
        offset += 30 + name + 20 + data + 24
    end = 22
    if len(arrays) > 0xFFFF or offset > limit or central > limit:
        end += 56 + 20
    return offset + central + end


class _PieceWriter:
    """A write-only, non-seekable binary file that hands what is written on as pieces (no growing
    buffer): large writes as they are, small ones (ZIP and .npy headers) gathered first. Subclasses
    say where a piece goes (:meth:`_put`)."""

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readable(self) -> bool:
        return False

    def read(self, size: int = -1):
        # present because numpy's savez takes an object with ``read`` for a file (else it wants a path)
        raise io.UnsupportedOperation("a response body is write-only")

    written = 0  # bytes written so far

    def write(self, data) -> int:
        n = len(data)
        self.written += n
        if n < _COALESCE:
            self._small += data
            if len(self._small) >= _COALESCE:
                self._flush_small()
            return n
        self._flush_small()
        # kept as they are: ``bytes`` (numpy's ``tobytes``), and read-only views (:func:`write_npz`'s slices
        # of the result's arrays, which nothing writes to while they are sent); anything else is copied,
        # because its buffer may be reused by the writer before the piece is sent
        keep = type(data) is bytes or (type(data) is memoryview and data.readonly)
        self._put(data if keep else bytes(data))
        return n

    def flush(self) -> None:
        pass  # pieces are handed on by write(); small ones go with the next large one or at the end

    def _flush_small(self) -> None:
        if self._small:
            piece, self._small = bytes(self._small), bytearray()
            self._put(piece)

    def _put(self, piece: bytes) -> None:
        raise NotImplementedError


class BodyPieces(_PieceWriter):
    """The whole body as a list of pieces (``pieces``, ``size`` in bytes) once :meth:`finish` is called:
    sent with a ``Content-Length``, without first copying it into one buffer."""

    def __init__(self):
        self._small = bytearray()
        self.pieces: list[bytes] = []
        self.size = 0

    def _put(self, piece: bytes) -> None:
        self.pieces.append(piece)
        self.size += len(piece)

    def finish(self) -> None:
        self._flush_small()


class BodyStream(_PieceWriter):
    """Worker side: a write-only, non-seekable binary file (``write``, ``flush``; no ``tell``/``seek``);
    :meth:`begin` once the response's headers are known, :meth:`finish` or :meth:`fail` at the end.
    Event-loop side: ``await started.wait()``, then ``async for piece in stream.pieces()``.

    ``check`` (called with no argument before each piece is queued, and every 0.5 s while the
    writer waits for room) raises to stop the writer, e.g. :meth:`service.jobs.JobControl.step_done`
    bound to a stage name."""

    def __init__(self, loop: asyncio.AbstractEventLoop, *, max_buffered: int = 8 << 20, check=None):
        self._loop = loop
        self._max = int(max_buffered)
        self._check = check
        self._cond = threading.Condition()
        self._queue: collections.deque = collections.deque()
        self._queued = 0  # bytes in the queue
        self._small = bytearray()
        self._done = False
        self._error: BaseException | None = None
        self._ready = asyncio.Event()  # set (from any thread, via the loop) when there is something to take
        self.started = asyncio.Event()  # set once begin() has been called
        self.head = None  # what begin() was given (media type, file name, particles, ...)

    # -- worker thread ------------------------------------------------------------------------------
    def begin(self, head) -> None:
        """The body starts: the event loop may send the headers (``head`` is handed to it as is)."""
        self.head = head
        self._loop.call_soon_threadsafe(self.started.set)

    def finish(self, expected_size: int | None = None) -> None:
        """The body is complete; with ``expected_size`` (the Content-Length sent), a body of another
        length raises RuntimeError instead (the caller fails the stream: the connection is cut)."""
        if expected_size is not None and self.written != expected_size:
            raise RuntimeError(f"the streamed body has {self.written} bytes, not the {expected_size} announced")
        self._flush_small()
        with self._cond:
            self._done = True
        self._loop.call_soon_threadsafe(self._ready.set)

    def fail(self, error: BaseException) -> None:
        """The writer failed after :meth:`begin`: the event loop stops sending (the body is cut short)."""
        with self._cond:
            self._error = error
            self._done = True
        self._loop.call_soon_threadsafe(self._ready.set)
        if not self.started.is_set():
            self._loop.call_soon_threadsafe(self.started.set)

    def _put(self, piece: bytes) -> None:
        if self._check is not None:
            self._check()  # a stopped job writes no further piece
        with self._cond:
            while self._queued and self._queued + len(piece) > self._max:
                if not self._cond.wait(_POLL_S) and self._check is not None:
                    self._check()  # raises when the job must stop (nobody may be taking pieces any more)
            self._queue.append(piece)
            self._queued += len(piece)
        self._loop.call_soon_threadsafe(self._ready.set)

    # -- event loop -----------------------------------------------------------------------------------
    async def pieces(self):
        """The body's pieces in order; raises the writer's error (see :meth:`fail`) where it happened."""
        while True:
            with self._cond:
                taken = list(self._queue)
                self._queue.clear()
                self._queued = 0
                done, error = self._done, self._error
                if not taken and not done:
                    self._ready.clear()  # under the lock: a put after this sets it again
                self._cond.notify_all()
            for piece in taken:
                yield piece
            if done and not taken:
                if error is not None:
                    raise error
                return
            if not taken:
                await self._ready.wait()
