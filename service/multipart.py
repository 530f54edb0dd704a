"""An in-memory ``multipart/form-data`` parser for the strain uploads.

The body is bounded by ``FEM_STRAIN_MAX_UPLOAD_MB`` (checked as it arrives, by
:class:`service.limits.BodyLimitMiddleware`), so it is received whole into one
buffer, sized from ``Content-Length`` when the client sent one (one allocation,
no regrowth), and split with ``bytes.find`` (C speed): each file part is a
view of the body (no copy; :class:`UploadFile` reads it as a file), each text
field a short string. Starlette's streaming parser
(python-multipart) calls back into Python for every received chunk and writes
the files into spooled buffers that are copied again when read; at 1e5
particles (a 9 MB body) that was about half of the service's fixed cost.

Format (RFC 7578 / RFC 2046): an optional preamble, then for each part
``--BOUNDARY CRLF headers CRLF CRLF content`` and the closing
``CRLF --BOUNDARY--`` (a body that stops without it ends its last part, as
python-multipart reads it). Anything else is a :class:`MultipartError` (400).
"""
from __future__ import annotations

import io
from collections.abc import AsyncIterator
from dataclasses import dataclass

from python_multipart.multipart import parse_options_header

__all__ = ["FilePart", "FirstFilePart", "MultipartError", "UploadFile", "UploadStopped", "boundary_of",
           "parse_multipart", "receive_body"]

#: largest header block of one part (Content-Disposition with a long file name, Content-Type...)
MAX_PART_HEADERS = 16 * 1024


class MultipartError(ValueError):
    """A malformed body or one past the part limits; the message is meant for the client."""


@dataclass(frozen=True)
class FilePart:
    """One uploaded file: the client's file name ("" when sent without one), its Content-Type, and its
    bytes as a read-only view of the request body (not a copy; it keeps the body alive) starting at
    ``offset`` in the body (-1: not known)."""

    filename: str
    content_type: str | None
    data: memoryview
    offset: int = -1


class UploadStopped(BaseException):
    """Raised by an :class:`UploadFile`'s reads once its ``stop`` event is set (the read of an upload
    whose request has gone away or failed). A ``BaseException``, so that a reader's ``except
    Exception`` (which turns parser errors into a ReadError) lets it through."""


class UploadFile(io.BufferedIOBase):
    """A read-only, seekable binary file over a bytes-like object, without copying it.

    ``io.BytesIO(view)`` would copy a whole upload first; here only what the
    reader asks for is copied: ``read(n)`` returns a new ``bytes`` of the next
    ``n`` bytes, as ``BytesIO.read(n)`` does. ``name`` is what the library's
    error messages call the file. With ``stop`` (a ``threading.Event``), every read raises
    :class:`UploadStopped` once it is set: a reader running in another thread stops at its
    next read (the readers read in chunks of at most a few MiB)."""

    def __init__(self, data, name: str | None = None, stop=None):
        super().__init__()
        self._view = memoryview(data).cast("B")
        self._pos = 0
        self._stop = stop
        if name is not None:
            self.name = name

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def _end(self, size) -> int:
        self._checkClosed()
        if self._stop is not None and self._stop.is_set():
            raise UploadStopped(getattr(self, "name", "upload"))
        n = len(self._view)
        if size is None or size < 0:
            return n
        return min(self._pos + size, n)

    def read(self, size: int | None = -1) -> bytes:
        end = self._end(size)
        out = self._view[self._pos:end].tobytes() if end > self._pos else b""
        self._pos = max(self._pos, end)
        return out

    read1 = read

    def readinto(self, buffer) -> int:
        with memoryview(buffer) as target:
            target = target.cast("B")
            end = self._end(len(target))
            k = max(end - self._pos, 0)
            target[:k] = self._view[self._pos:self._pos + k]
        self._pos += k
        return k

    readinto1 = readinto

    def readline(self, size: int | None = -1) -> bytes:
        end = self._end(size)
        start = pos = self._pos
        window = 4096  # searched in growing windows: a line costs about twice its length, not the file's
        while pos < end:
            stop = min(pos + window, end)
            hit = self._view[pos:stop].tobytes().find(b"\n")
            if hit >= 0:
                return self.read(pos + hit + 1 - start)
            pos, window = stop, 2 * window
        return self.read(end - start)

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        self._checkClosed()
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: len(self._view)}.get(whence)
        if base is None:
            raise ValueError(f"invalid whence ({whence!r})")
        pos = base + int(offset)
        if pos < 0:
            raise ValueError(f"negative seek position {pos}")
        self._pos = pos
        return pos

    def tell(self) -> int:
        self._checkClosed()
        return self._pos


def boundary_of(content_type: str) -> bytes:
    """The boundary of a ``multipart/form-data; boundary=...`` Content-Type."""
    _, params = parse_options_header(content_type)
    boundary = params.get(b"boundary")
    if not boundary:
        raise MultipartError("the Content-Type multipart/form-data has no boundary parameter")
    if len(boundary) > 200:  # RFC 2046: at most 70 characters
        raise MultipartError("the multipart boundary is longer than 200 characters")
    return boundary


async def receive_body(chunks: AsyncIterator[bytes], content_length: int | None,
                       on_chunk=None) -> bytearray | memoryview:
    """The whole body from ``chunks``; with a declared length, one buffer of that size filled in place.

    ``on_chunk(body, n)`` (declared length only) is called after each chunk is in place, with the
    buffer and the number of bytes received so far: it may look at (and hand out read-only views of)
    ``body[:n]``, which is never written again; the buffer is never resized."""
    if content_length is None:
        body = bytearray()
        async for chunk in chunks:
            body += chunk
        return body
    body = bytearray(content_length)
    view = memoryview(body)
    n = 0
    extra = None  # past a lying Content-Length: kept receiving, so that the size limit (413) applies
    async for chunk in chunks:
        end = n + len(chunk)
        if extra is not None or end > content_length:
            extra = bytearray() if extra is None else extra
            extra += chunk
        else:
            view[n:end] = chunk
            if on_chunk is not None and chunk:
                on_chunk(body, end)
        n = end
    if n != content_length:
        raise MultipartError(f"the body has {n} bytes, not its declared Content-Length of {content_length}")
    return body


class FirstFilePart:
    """Spots the first file part of a multipart body while the body is still arriving.

    ``feed(body, n)`` after each chunk (``body[:n]`` received; always the same buffer) returns, once, the parts up to and
    including the first file part as soon as that part is complete (its closing delimiter has
    arrived), else None. Only the new bytes are searched (for a CR, then for the whole
    delimiter there: a one-byte ``memchr`` is several times faster than finding the delimiter
    itself in numeric text), and the parts are split by :func:`parse_multipart` itself on the
    prefix that ends at that delimiter, so they are exactly what the whole body's parse gives
    (``service.routes.strain`` also checks that the file part's offset and length agree).
    Anything unusual (a preamble, a malformed prefix) ends the watch: the whole body's parse
    then decides as without it."""

    #: CRs in one chunk that are not delimiters before the search switches to the whole delimiter
    #: (text with CRLF line ends: one CR per line)
    _CR_CANDIDATES = 16

    def __init__(self, boundary: bytes, **limits):
        self._delimiter = b"\r\n--" + boundary
        self._limits = limits
        self._from = 0  # no delimiter starts before this offset
        self.done = False

    def feed(self, body, n: int):
        if self.done:
            return None
        d = self._delimiter
        while True:
            pos, tries = self._from, 0
            while True:
                hit = body.find(b"\r", pos, n) if tries < self._CR_CANDIDATES else body.find(d, pos, n)
                if hit < 0 or hit + len(d) > n:  # none yet, or a CR too close to the end to tell
                    self._from = n if hit < 0 else hit
                    return None
                if body.startswith(d, hit):
                    break
                pos, tries = hit + 1, tries + 1
            self._from = hit + 1
            try:
                parts = parse_multipart(body, d[4:], end=hit, **self._limits)
            except MultipartError:
                self.done = True
                return None
            if parts and isinstance(parts[-1][1], FilePart):
                self.done = True
                return parts
            # the part that ended here was a text field: look for the end of the next one


def _decode(raw: bytes) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def _part_headers(block: bytes) -> dict[str, str]:
    headers = {}
    for line in block.split(b"\r\n"):
        name, sep, value = line.partition(b":")
        if not sep or not name.strip():
            raise MultipartError(f"malformed part header line {_decode(line[:80])!r}")
        headers[_decode(name).strip().lower()] = _decode(value).strip()
    return headers


def _find_delimiter(body, delimiter: bytes, start: int, end: int) -> int:
    """``body.find(delimiter, start, end)``, fast when the content has no CR (most particle files).

    A one-byte find is a ``memchr`` (several GB/s); a long needle whose bytes (hex digits,
    dashes) are common in numeric text makes ``find`` step about one byte at a time."""
    cr = body.find(b"\r", start, end)
    if cr < 0 or body.startswith(delimiter, cr, end):
        return cr
    return body.find(delimiter, cr, end)


def parse_multipart(body: bytes | bytearray, boundary: bytes, *, max_files: int, max_fields: int,
                    max_field_size: int, end: int | None = None) -> list[tuple[str, str | FilePart]]:
    """The parts of ``body`` in order, as (name, text) or (name, FilePart); with ``end``, of the body
    ``body[:end]`` (nothing at or after ``end`` is looked at)."""
    size = len(body) if end is None else end
    delimiter = b"--" + boundary
    if body.startswith(delimiter, 0, size):
        pos = 0
    else:  # a preamble before the first delimiter
        pos = body.find(b"\r\n" + delimiter, 0, size)
        if pos < 0:
            raise MultipartError("no multipart boundary found in the body")
        pos += 2
    next_delimiter = b"\r\n" + delimiter
    view = memoryview(body)  # slices of a view are not copies: file parts are views of the body
    parts: list[tuple[str, str | FilePart]] = []
    n_files = n_fields = 0
    while True:
        pos += len(delimiter)
        if body[pos:min(pos + 2, size)] == b"--":  # the closing delimiter; an epilogue after it is ignored
            return parts
        while body[pos:min(pos + 1, size)] in (b" ", b"\t"):  # transport padding
            pos += 1
        if body[pos:min(pos + 2, size)] != b"\r\n":
            raise MultipartError("malformed multipart body: expected CRLF after the boundary")
        pos += 2
        head_end = body.find(b"\r\n\r\n", pos, min(pos + MAX_PART_HEADERS + 4, size))
        if head_end < 0:
            if body.find(b"\r\n\r\n", pos, size) < 0:
                raise MultipartError("the multipart body ends inside a part's headers")
            raise MultipartError(f"a part's headers are longer than {MAX_PART_HEADERS} bytes")
        headers = _part_headers(bytes(view[pos:head_end])) if head_end > pos else {}
        start = head_end + 4
        stop = _find_delimiter(body, next_delimiter, start, size)
        last = stop < 0
        if last:  # no closing boundary: the part runs to the end of the body (as python-multipart reads it)
            stop = size
        disposition = headers.get("content-disposition")
        if disposition is None:
            raise MultipartError("a part has no Content-Disposition header")
        kind, options = parse_options_header(disposition)
        name = options.get(b"name")
        if kind != b"form-data" or name is None:
            raise MultipartError("a part's Content-Disposition is not form-data with a name")
        name = _decode(name)
        if b"filename" in options:
            n_files += 1
            if n_files > max_files:
                raise MultipartError(f"too many files: at most {max_files} per request")
            parts.append((name, FilePart(_decode(options[b"filename"]), headers.get("content-type"),
                                         view[start:stop].toreadonly(), start)))
        else:
            n_fields += 1
            if n_fields > max_fields:
                raise MultipartError(f"too many fields: at most {max_fields} per request")
            if stop - start > max_field_size:
                raise MultipartError(f"form field {name!r} is longer than {max_field_size // 1024} KiB")
            parts.append((name, _decode(bytes(view[start:stop]))))
        if last:
            return parts
        pos = stop + 2
