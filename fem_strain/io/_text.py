"""Shared helpers of the text readers/writers: buffered line reading, block parsing
with line-accurate errors, column-name sanitising, dtype rules, number formatting."""
from __future__ import annotations

import gzip
import io
import logging
import os
import re
import stat
import warnings

import numba
import numpy as np

from ..errors import ReadError
from ._scan import count_newlines, nth_newline, nth_newline_parallel
from .limits import ReadLimitError

# Columns that LAMMPS (and our writers) hold as integers. A column with one of these
# names whose values are all integral is read as int64; every other column is float64.
# (LAMMPS writes integral floats such as a zero velocity as "0", so the text alone
# cannot tell an integer column from a float one.)
INT_COLUMNS = frozenset({"id", "type", "mol", "proc", "procp1", "ix", "iy", "iz", "layer"})

# Names a per-particle attribute may not take because they mean something else.
RESERVED = frozenset({"id", "ids", "x", "y", "radius", "positions", "step", "time", "box"})

log = logging.getLogger(__name__)

MAX_HEADER_LINE = 1 << 20  # default longest line (ReadLimits.max_line_bytes): longer is not a text table


def sanitise(name: str) -> str:
    """Column name -> identifier: ``c_foo[1]`` -> ``c_foo_1``, ``2x`` -> ``_2x``."""
    s = re.sub(r"[^0-9A-Za-z_]+", "_", name).strip("_")
    if not s:
        s = "col"
    if s[0].isdigit():
        s = "_" + s
    return s


class AttrNames:
    """Allocates attribute names: sanitised, and suffixed ``_2``, ``_3``... when reserved
    or already used. Linear time even for hostile headers with many clashing names."""

    def __init__(self):
        self._taken = set()
        self._next = {}

    def __call__(self, raw: str) -> str:
        base = sanitise(raw)
        name = base
        k = self._next.get(base, 1)
        while name in self._taken or name in RESERVED:
            k += 1
            name = f"{base}_{k}"
        self._next[base] = k
        self._taken.add(name)
        return name


def column_values(name: str, values: np.ndarray) -> np.ndarray:
    """Apply the dtype rule: int64 for known integer columns with integral values."""
    if name in INT_COLUMNS:
        ints = integral(values)
        if ints is not None:
            return ints
    return values


def integral(values: np.ndarray):
    """``values`` as int64 if every value is an integer of magnitude < 2**53, else None.

    One pass in numba for float64 columns (a cast, a comparison and the range check of
    numpy were four passes: 30 ms for three columns of a 1e6-particle dump)."""
    values = np.asarray(values)
    if values.dtype == np.float64 and values.ndim == 1:
        ints = np.empty(values.shape[0], dtype=np.int64)
        return ints if _integral_kernel(values, ints) else None
    with np.errstate(invalid="ignore"):
        ints = values.astype(np.int64)
    if not np.array_equal(ints, values):  # NaN and Inf never compare equal to their cast
        return None
    if ints.size and max(-int(ints.min()), int(ints.max())) >= 2**53:
        return None
    return ints


@numba.njit(cache=True, nogil=True)
def _integral_kernel(values, out):
    """``out[:] = values`` as int64 if every value is an integer with ``|v| < 2**53``; else False."""
    lim = 9007199254740992.0
    for i in range(values.shape[0]):
        v = values[i]
        if not (-lim < v < lim):  # NaN fails here too
            return False
        k = np.int64(v)
        if k != v:
            return False
        out[i] = k
    return True


def check_ids(ids, reader: LineReader, lineno: int):
    """Ids are parsed as float64 with the other columns: refuse those beyond 2**53,
    which would not come back exactly."""
    if ids is None or not ids.size:
        return ids
    ints = integral(ids)
    if ints is not None:
        return ints  # the usual case, converted in one pass (the Snapshot then takes them as they are)
    if np.isfinite(ids).all() and np.abs(ids).max() >= 2.0**53:
        raise reader.error("ids of 2**53 or more cannot be read exactly from text; renumber the particles", lineno)
    return ids  # non-integral: the Snapshot says which


def show(line: bytes, n: int = 60) -> str:
    """Printable excerpt of a raw line for an error message."""
    text = line.decode("utf-8", "replace").rstrip("\r\n")
    return repr(text if len(text) <= n else text[:n] + "...")


class LineReader:
    """Line-numbered reading of a binary stream in large chunks.

    ``readline`` is for header lines; ``read_lines(n)`` returns the raw bytes of
    the next ``n`` lines in one piece (fast: newline counting in C), which the
    caller parses with numpy.
    """

    CHUNK = 1 << 23
    # the first read is small: a header is all most callers need before a block is mapped
    # (map_lines) or read in one piece, and 8 MB read ahead would be copied for nothing
    FIRST_CHUNK = 1 << 16

    def __init__(self, stream, source: str, max_line_bytes: int | None = MAX_HEADER_LINE):
        self._stream = stream
        self.source = source
        self._buf = b""
        self._pos = 0
        self._eof = False
        self.lineno = 0  # number of lines consumed so far (= number of the last line read)
        self._pushed = None
        self._base = 0  # stream offset of self._buf[0], relative to where reading started
        self.max_line = max_line_bytes
        self._run = 0  # bytes of the current (unfinished) line at the end of the data read so far
        self._inflight = 0  # lines a read_lines call has taken but not yet added to lineno
        self._lease_fd = None  # own read-only descriptor holding the read lease of a mapped block

    def _read_chunk(self) -> bytes:
        if self._eof:
            return b""
        try:
            data = self._stream.read(self.CHUNK if self._base or self._buf else min(self.CHUNK, self.FIRST_CHUNK))
        except ReadError:
            raise
        except (OSError, EOFError) as e:
            raise ReadError(f"{self.source}, line {self.lineno + 1}: cannot read ({e})") from e
        if not data:
            self._eof = True
        elif self.max_line is not None:
            self._check_line_lengths(data)
        return data

    def _check_line_lengths(self, data, lo: int = 0, hi: int | None = None) -> None:
        """Refuse a line longer than ``max_line`` as soon as its bytes ``data[lo:hi]`` arrive
        (before any splitting).

        Cheap whatever the line lengths: only one ``find`` per window of
        ``max_line / 2`` bytes (a line longer than ``max_line`` covers a whole
        window without a newline), and the exact length is measured only there."""
        limit = self.max_line
        hi = len(data) if hi is None else hi
        first = data.find(b"\n", lo, hi)
        if self._run + ((hi - lo) if first < 0 else first - lo) > limit:
            self._line_too_long(data, lo, lo)
        if first >= 0:
            window = max(limit // 2, 1)
            for start in range(first + 1, hi, window):
                if data.find(b"\n", start, start + window) < 0 and start + window <= hi:
                    line_start = data.rfind(b"\n", lo, start) + 1
                    line_end = data.find(b"\n", start, hi)
                    if (hi if line_end < 0 else line_end) - line_start > limit:
                        self._line_too_long(data, lo, line_start)
            self._run = hi - data.rfind(b"\n", lo, hi) - 1
        else:
            self._run += hi - lo

    def _line_too_long(self, data, lo: int, offset: int):
        # lines before the new bytes, counted only here (not on every chunk): those handed out
        # plus those still in the buffer
        before = self.lineno + self._inflight + (self._pushed is not None)
        if self._pos < len(self._buf):
            before += self._buf.count(b"\n", self._pos)
        lineno = before + count_newlines(data, lo, offset) + 1
        raise ReadLimitError(
            f"{self.source}, line {lineno}: line longer than {self.max_line} bytes (ReadLimits.max_line_bytes); "
            "not a text particle table (binary data, or a file without line breaks?)",
            "max_line_bytes", self.max_line)

    def error(self, message: str, lineno: int | None = None) -> ReadError:
        return ReadError(f"{self.source}, line {self.lineno if lineno is None else lineno}: {message}")

    def readline(self) -> bytes | None:
        """Next line without its newline, or None at end of file."""
        if self._pushed is not None:
            line, self._pushed = self._pushed, None
            self.lineno += 1
            return line
        while True:
            i = self._buf.find(b"\n", self._pos)
            if i >= 0:
                line = self._buf[self._pos:i]
                self._pos = i + 1
                break
            data = self._read_chunk()
            if not data:
                line = self._buf[self._pos:]
                self._buf, self._pos = b"", 0
                if not line:
                    return None
                break
            self._base += self._pos
            self._buf = self._buf[self._pos:] + data
            self._pos = 0
        self.lineno += 1
        return line.rstrip(b"\r")

    def tell(self) -> int:
        """Bytes consumed since reading started (the offset of the next line)."""
        pushed = 0 if self._pushed is None else len(self._pushed) + 1
        return self._base + self._pos - pushed

    def pushback(self, line: bytes) -> None:
        """Give back the line just read (one line of look-ahead)."""
        self._pushed = line
        self.lineno -= 1

    def read_lines(self, n: int) -> tuple[bytes, int]:
        """Raw bytes of the next ``n`` lines and how many lines there were (< n at EOF)."""
        pieces = []
        need = n
        if self._pushed is not None and need > 0:
            pieces.append(self._pushed + b"\n")
            self._pushed = None
            need -= 1
        while need > 0:
            if self._pos >= len(self._buf):
                self._inflight = n - need
                if need > self.BULK_LINES and pieces:
                    bulk = self._read_bulk(pieces, n - need, need)
                    if bulk is not None:
                        return bulk
                data = self._read_chunk()
                if not data:
                    break
                self._base += len(self._buf)
                self._buf, self._pos = data, 0
            buf, pos = self._buf, self._pos
            i, c = _nth_newline(buf, pos, need)
            if i >= 0:
                end = i + 1
                pieces.append(buf[pos:end])
                self._pos = end
                need = 0
            else:
                pieces.append(buf[pos:] if pos else buf)
                need -= c
                self._pos = len(buf)
        self._inflight = 0
        block = b"".join(pieces)
        if need > 0 and block and not block.endswith(b"\n"):
            need -= 1  # a last line without a newline
        got = n - need
        self.lineno += got
        return block, got

    BULK_LINES = 1 << 14  # blocks longer than this many lines (beyond the current chunk) are read in one piece
    MAP_BYTES = 1 << 22  # map_lines maps the file for blocks reaching this far beyond the buffered data

    def map_lines(self, n: int):
        """The next ``n`` lines as a read-only uint8 array over a memory map of the file,
        and how many lines there were; the reader then continues after them.

        Copying a block out of the page cache into fresh memory costs more than parsing
        a sixth of it (page faults of the new buffer: 0.04 s of a 0.2 s read of a 140 MB
        block on a quiet machine, 0.1-0.3 s loaded); a map costs about a millisecond. Only
        for a block of a regular, uncompressed file that reaches :attr:`MAP_BYTES` beyond
        the data already buffered, with every one of its ``n`` lines present; otherwise
        (streams, gzip, short or truncated blocks) :meth:`read_lines` as usual, so its
        results and errors are unchanged.

        A mapped file that another process truncates (LAMMPS reopening its dump with
        ``w`` in a restarted run) would kill this process with SIGBUS at the next touch of
        a vanished page. So a block is mapped only under a read **lease** on the file
        (Linux ``F_SETLEASE``, taken before the file's size is checked): until
        :meth:`release_map` (or the end of the read) every open for writing and every
        ``truncate`` by another process waits (non-blocking opens fail with EAGAIN); the
        block parsed is then the file as it was, the writer goes on afterwards. Where no
        lease can be had — the file is open for writing (a running simulation appending
        to it), belongs to another user, lives on NFS or another file system without
        leases, or the system is not Linux — the block is read into memory instead, so a
        truncation shows as a short or changed block (ReadError), never a crash.
        Blocks too large to parse well within the kernel's lease-break time are read too
        (see :func:`_map_allowed`).
        """
        mapped = self._map_block(n)
        return mapped if mapped is not None else self.read_lines(n)

    def release_map(self) -> None:
        """End the lease of a block from :meth:`map_lines` (a writer waiting for it goes on).
        Call it once nothing touches the mapped array any more; closing the reader's
        file ends it too. Harmless when nothing is mapped."""
        fd, self._lease_fd = self._lease_fd, None
        if fd is not None:
            if _lease_broken(fd):
                log.debug("%s: another process opened it for writing while it was read; the block read is "
                          "the file as it was before (the writer waited for the read)", self.source)
            os.close(fd)  # ends the lease

    def _map_block(self, n: int):
        import mmap

        stream = self._stream
        if (n <= self.BULK_LINES or self._pushed is not None or self._eof or self._lease_fd is not None
                or not isinstance(stream, io.BufferedReader) or not isinstance(stream.raw, io.FileIO)):
            return None
        try:
            fd = stream.fileno()
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                return None
            buffered_end = stream.tell()  # file offset just after the data in self._buf
        except (OSError, ValueError, io.UnsupportedOperation):
            return None
        start = buffered_end - (len(self._buf) - self._pos)
        lease = _read_lease(fd)
        if lease is None:
            return None
        mm = whole = head = None
        try:
            st = os.fstat(lease)  # under the lease: the file cannot shrink from here on
            if start < 0 or st.st_size - buffered_end < self.MAP_BYTES:
                return None
            try:
                mm = mmap.mmap(lease, 0, access=mmap.ACCESS_READ)
            except (OSError, ValueError):
                return None
            whole = np.frombuffer(mm, dtype=np.uint8)
            head = np.frombuffer(self._buf, dtype=np.uint8, offset=self._pos)
            if len(mm) != st.st_size or not np.array_equal(whole[start:buffered_end], head):
                return None  # the file changed under us: read it the ordinary way
            # the block's end: counted on all threads within a window sized from the line length so
            # far (a multi-frame file is not scanned to its end), then on from there if it was short
            lines = count_newlines(head)
            window = start + int(len(head) / max(lines, 1) * n * 1.05) + (1 << 16)
            i, c = nth_newline_parallel(whole, start, n, min(window, st.st_size))
            if i < 0 and window < st.st_size:
                i, _ = nth_newline(whole, window, n - c)
            if i < 0:
                return None  # fewer lines than announced: read_lines reports it exactly
            end = i + 1
            if not _map_allowed(end - start):
                return None  # too long to parse surely within the lease: read it into memory
            if self.max_line is not None and end > buffered_end:
                self._check_line_lengths(mm, buffered_end, end)  # (its error counts the buffered lines itself)
            try:
                stream.seek(end)
            except (OSError, ValueError) as e:
                raise ReadError(f"{self.source}, line {self.lineno + 1}: cannot read ({e})") from e
            self._lease_fd, lease = lease, None  # held until release_map
        finally:
            if lease is not None:
                whole = head = None
                if mm is not None:
                    try:
                        mm.close()
                    except BufferError:  # (an array still exported: it goes with the garbage)
                        pass
                os.close(lease)
        self._base += self._pos + (end - start)
        self._buf, self._pos, self._run, self._inflight = b"", 0, 0, 0
        self.lineno += n
        return whole[start:end], n

    def _read_bulk(self, pieces: list, got: int, need: int) -> tuple[bytearray, int] | None:
        """The rest of a long block (``need`` more lines after the ``got`` in ``pieces``) read
        straight into one buffer, sized from the line length so far and the bytes left in the
        file: no chunk list to join, one copy fewer. Regular files only (None otherwise: the
        caller reads in chunks); the line-length limit is checked on the new bytes as usual."""
        stream = self._stream
        if self._eof or got <= 0 or not hasattr(stream, "readinto"):
            return None
        try:
            left = os.fstat(stream.fileno()).st_size - stream.tell()
        except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
            return None
        head = sum(map(len, pieces))
        want = min(max(left, 0) + 1, int(head / got * need * 1.02) + (1 << 16))
        buf = bytearray(head + want)
        at = 0
        for p in pieces:
            buf[at:at + len(p)] = p
            at += len(p)
        size, found, end = head, 0, -1
        while end < 0:
            if size == len(buf):  # the estimate was short: grow and read on
                buf.extend(bytes(max(len(buf) // 4, 1 << 16)))
            with memoryview(buf) as view:
                try:
                    r = stream.readinto(view[size:])
                except (OSError, EOFError) as e:
                    raise ReadError(f"{self.source}, line {self.lineno + got + found + 1}: cannot read ({e})") from e
            if not r:
                self._eof = True
                break
            if self.max_line is not None:
                self._inflight = got + found
                self._check_line_lengths(buf, size, size + r)
            i, c = nth_newline(buf, size, need - found, size + r)
            size += r
            if i >= 0:
                end, found = i + 1, need
            else:
                found += c
        if end < 0:  # end of file first
            end = size
            if size and buf[size - 1] != 10:
                found += 1  # a last line without a newline
        rest = bytes(buf[end:size])
        del buf[end:]
        self._base += len(self._buf) + end - head
        self._buf, self._pos, self._inflight = rest, 0, 0
        self.lineno += got + found
        return buf, got + found


# Mapping a block needs a read lease (LineReader.map_lines); a writer waits for it at most the
# kernel's lease-break time (/proc/sys/fs/lease-break-time, 45 s by default), after which the
# lease is broken by force and the file may shrink under the map. A block is mapped only if it
# parses well within that time even at this very low rate (the parser does 0.7 GB/s on a quiet
# machine here, ten times less on a heavily loaded one); larger blocks are read into memory.
_MAP_PARSE_RATE = 20e6  # bytes per second of lease-break time


def _map_allowed(nbytes: int) -> bool:
    try:
        with open("/proc/sys/fs/lease-break-time", "rb") as fh:
            seconds = float(fh.read())
    except (OSError, ValueError):
        seconds = 45.0  # the kernel's default
    return nbytes <= seconds * _MAP_PARSE_RATE


def _read_lease(fd: int) -> int | None:
    """A new read-only descriptor of the open file ``fd`` holding a read lease, or None.

    Under a read lease another process's open for writing or truncate blocks until the
    lease is released (closing the descriptor), so the file cannot shrink under a map.
    The kernel signals the holder when a writer arrives; the signal is set to SIGURG
    (ignored by default) before the lease is taken and its recipient is then cleared, so
    that a writer can never kill this process with the default SIGIO. A descriptor of our
    own: the caller's file object (its offset, owner and signal settings) is not touched."""
    try:
        import fcntl

        setlease, getlease, setsig, setown = fcntl.F_SETLEASE, fcntl.F_GETLEASE, fcntl.F_SETSIG, fcntl.F_SETOWN
        rdlck = fcntl.F_RDLCK
    except (ImportError, AttributeError):
        return None  # not Linux
    try:
        own = os.open(f"/proc/self/fd/{fd}", os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        a, b = os.fstat(fd), os.fstat(own)
        if (a.st_dev, a.st_ino) != (b.st_dev, b.st_ino):
            raise OSError("not the same file")
        import signal

        fcntl.fcntl(own, setsig, int(signal.SIGURG))
        fcntl.fcntl(own, setlease, rdlck)  # EAGAIN: open for writing somewhere; EACCES, EINVAL: no lease here
        fcntl.fcntl(own, setown, 0)  # nobody receives the lease-break signal
        if fcntl.fcntl(own, getlease) != rdlck:
            raise OSError("lease broken at once")
    except OSError:
        os.close(own)
        return None
    return own


def _lease_broken(fd: int) -> bool:
    """True when a writer has been waiting on the read lease held by ``fd``."""
    import fcntl

    try:
        return fcntl.fcntl(fd, fcntl.F_GETLEASE) != fcntl.F_RDLCK
    except OSError:
        return True


def _nth_newline(buf, pos: int, k: int) -> tuple[int, int]:
    """(index of the k-th (1-based) newline at or after ``pos``, k) or (-1, newlines after ``pos``).

    Scans only as far as needed (one vectorised pass in numba for long blocks):
    reading many small frames or pieces from one large chunk stays linear in the
    bytes consumed instead of rescanning the chunk's remainder."""
    if k <= 32:
        i = pos - 1
        for found in range(k):
            i = buf.find(b"\n", i + 1)
            if i < 0:
                return -1, found
        return i, k
    return nth_newline(buf, pos, k)


def _read_rows(lr: LineReader, max_rows: int | None, comments: tuple) -> bytes:
    """The rest of the file, read only while it has at most ``max_rows`` data rows."""
    if max_rows is None:
        return lr.read_lines(1 << 62)[0]
    first = lr.lineno + 1
    not_a_row = re.compile(rb"^[ \t\r]*(?:" + b"|".join(re.escape(c) for c in comments) + rb"|$)", re.MULTILINE)
    pieces, rows = [], 0
    while True:
        want = max(max_rows + 1 - rows, 1 << 16)
        piece, got = lr.read_lines(want)
        pieces.append(piece)
        if got < want:  # end of file
            return b"".join(pieces)
        # blank and comment lines are not particles: a quick upper bound of the rows first, the exact
        # count (indented comments, whitespace-only lines) only when it would refuse
        rows += got - piece.count(b"\n\n") - piece.startswith((b"\n",) + tuple(comments))
        rows -= sum(piece.count(b"\n" + c) for c in comments)
        if rows > max_rows:
            rows = sum(len(p.splitlines()) - len(not_a_row.findall(p, 0, len(p) - p.endswith(b"\n")))
                       for p in pieces)
            if rows > max_rows:
                raise ReadLimitError(
                    f"{lr.source}, lines {first}-{lr.lineno}: more than the limit of {max_rows} particles "
                    "(ReadLimits.max_particles); reading stopped there", "max_particles", max_rows, rows)


def parse_block(block: bytes, nrows: int, ncols: int, reader: LineReader, first_line: int,
                delimiter: str | None, what: str, line_numbers=None) -> np.ndarray:
    """Parse ``nrows`` lines of ``ncols`` numbers each into ``(nrows, ncols)`` float64.

    Fast path: ``np.loadtxt`` on the whole block (C parser). On any failure the
    block is re-scanned line by line to report the first bad line by its number
    in the file (``first_line`` is the number of the block's first line, or
    ``line_numbers[k]`` gives the file line of the block's k-th line).
    """
    if nrows == 0:
        return np.empty((0, ncols))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arr = np.loadtxt(io.BytesIO(block), dtype=np.float64, delimiter=delimiter,
                             comments=None, ndmin=2, quotechar=None)
        if arr.shape == (nrows, ncols):
            return arr
    except (ValueError, IndexError, TypeError, UnicodeDecodeError):
        pass
    raise diagnose(block, ncols, reader, first_line, delimiter, what, line_numbers)


def diagnose(block: bytes, ncols: int, reader: LineReader, first_line: int,
             delimiter: str | None, what: str, line_numbers=None) -> ReadError:
    """The ReadError for the first malformed line of ``block`` (slow path, errors only)."""
    sep = None if delimiter is None else delimiter.encode()
    lines = block.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    for k, raw in enumerate(lines):
        lineno = first_line + k if line_numbers is None else line_numbers[k]
        line = raw.rstrip(b"\r")
        if line.startswith(b"ITEM:"):
            return reader.error(
                f"found {show(line)} inside the atom block: NUMBER OF ATOMS is larger than the "
                f"{k} atom line(s) present", lineno)
        tokens = line.split(sep)
        if len(tokens) != ncols:
            return reader.error(f"expected {ncols} columns ({what}), got {len(tokens)}", lineno)
        for j, tok in enumerate(tokens):
            try:
                float(tok)
            except ValueError:
                return reader.error(
                    f"column {j + 1}: expected a number, got {show(tok, 30)}", lineno)
    return reader.error(f"could not parse the {len(lines)} data line(s) as numbers ({what})", first_line)


def open_write(path):
    """Binary handle for a text writer: gzip when the path ends in ``.gz``."""
    if str(path).lower().endswith(".gz"):
        return gzip.open(path, "wb", compresslevel=1)  # 3x faster than 5, same size within 6%
    return open(path, "wb")


def format_column(values: np.ndarray) -> list[str]:
    """Strings of one column: integers as integers, floats as the shortest repr that
    round-trips exactly (bit-exact, like ``%.17g`` but shorter)."""
    if values.dtype.kind in "biu":
        return list(map(str, values.astype(np.int64).tolist()))
    return list(map(repr, values.astype(np.float64).tolist()))


def _format_block(columns: list[np.ndarray], integer: bool) -> bytes:
    """Neighbouring columns of one kind as rows joined by ``\\n``, values by ``,``.

    orjson writes a 2D array from its buffer as ``[[a,b],[c,d]]``, integers as integers and
    float64 as the shortest text that reads back to the same bits (what ``repr`` gives, with
    a shorter exponent: ``1e-7`` for ``1e-07``), 4-5x faster than ``repr`` per value or
    ``numpy.savetxt``; its ``null`` for NaN is written ``nan``, as ``repr`` does. A block
    with an infinity (orjson writes ``null`` for it too) goes through ``repr``."""
    import orjson

    block = np.column_stack([c.astype(np.int64 if integer else np.float64) for c in columns])
    if not integer and np.isinf(block).any():
        return "\n".join(map(",".join, zip(*(format_column(c) for c in columns)))).encode("ascii")
    text = orjson.dumps(block, option=orjson.OPT_SERIALIZE_NUMPY)[2:-2].replace(b"],[", b"\n")
    return text if integer else text.replace(b"null", b"nan")


#: rows formatted per orjson call (see :func:`format_row_pieces`)
ROWS_PER_PIECE = 4096


def format_rows(columns: list[np.ndarray], sep: str) -> bytes:
    """Rows of text, one per particle, columns joined by ``sep``, each line ending in a newline:
    integers (and booleans) as integers, floats as the shortest text that round-trips exactly
    (``nan``, ``inf``, ``-inf`` as ``repr`` writes them). The pieces of
    :func:`format_row_pieces` joined."""
    return b"".join(format_row_pieces(columns, sep))


def format_row_pieces(columns: list[np.ndarray], sep: str, rows: int = ROWS_PER_PIECE) -> list[bytes]:
    """The text of :func:`format_rows` as pieces of ``rows`` rows each (write them in order).

    Formatted a few thousand rows at a time: each piece's temporaries (orjson's text,
    its replaced and split copies, about 1 MB) are freed before the next piece reuses
    their memory. Formatting 1e5 rows of 14 columns in one go touched about 120 MB of
    fresh pages per call (25,000 page faults at about 4 us each on this machine's VM);
    in pieces of 4096 rows the same text took 1,000 faults and 40 % less time (a 1e5-particle
    result's CSV: 245 -> 149 ms, one process, alternating; 16384-row pieces: 196 ms)."""
    n = len(columns[0]) if columns else 0
    if n == 0:
        return []
    return [_format_piece([c[start:start + rows] for c in columns], sep) for start in range(0, n, rows)]


def _format_piece(columns: list[np.ndarray], sep: str) -> bytes:
    runs = []  # (integer?, columns) of neighbouring columns of one kind: one orjson call each
    for c in columns:
        integer = c.dtype.kind in "biu"
        if runs and runs[-1][0] == integer:
            runs[-1][1].append(c)
        else:
            runs.append((integer, [c]))
    blocks = [_format_block(cols, integer) for integer, cols in runs]
    if len(blocks) == 1:
        text = blocks[0]
    else:  # one row at a time only where kinds alternate
        text = b"\n".join(map(b",".join, zip(*(b.split(b"\n") for b in blocks))))
    if sep != ",":
        text = text.replace(b",", sep.encode("ascii"))
    return text + b"\n"


def read_table_body(lr: LineReader, ncols: int, delimiter: str | None, what: str,
                    comments: tuple = (b"#",), on_comment=None, max_rows: int | None = None) -> np.ndarray:
    """Parse the rest of a table (after its header) into ``(nrows, ncols)`` float64.

    Blank lines and lines starting with one of ``comments`` are skipped (each comment
    line is passed to ``on_comment(line)``); errors name the real line numbers.
    ``max_rows``: reading stops (ReadLimitError) as soon as more data rows than this
    have arrived, instead of after the whole file.
    """
    first = lr.lineno + 1
    block = _read_rows(lr, max_rows, comments)
    if not any(c in block for c in comments):
        nrows = block.count(b"\n") + (0 if block.endswith(b"\n") or not block else 1)
        try:
            return parse_block(block, nrows, ncols, lr, first, delimiter, what)
        except ReadError:
            pass  # maybe blank lines: retry below, which also names the bad line
    keep, line_numbers = [], []
    for k, raw in enumerate(block.split(b"\n")):
        s = raw.strip()
        if not s:
            continue
        if s.startswith(comments):
            if on_comment is not None:
                on_comment(raw.rstrip(b"\r"))
            continue
        keep.append(raw)
        line_numbers.append(first + k)
    block = b"\n".join(keep) + (b"\n" if keep else b"")
    return parse_block(block, len(keep), ncols, lr, first, delimiter, what, line_numbers)
