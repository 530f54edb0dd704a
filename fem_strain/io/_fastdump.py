"""Byte-level parser of whitespace-separated numeric tables (the ATOMS block of a text dump).

A pure ``bytes -> (nrows, ncols) float64`` step: what the columns mean is the
reader's business (:mod:`fem_strain.io.lammps_dump`). ``np.loadtxt`` spends about
1 s on a 1e6-particle dump; this parser reads the same block several times faster
by scanning the bytes once in numba, in parallel over chunks of lines.

Correctly rounded: every decimal token is converted with the Eisel-Lemire algorithm
(the one in Go's ``strconv`` and in ``fast_float``: the decimal mantissa times a
128-bit approximation of the power of ten), which gives the nearest float64 or
reports that it cannot decide. Tokens it does not handle itself (``nan``, ``inf``,
more than 19 significant digits, the rare undecidable halfway case, anything else
unusual) are not guessed at: their lines are handed to the Python path
(:func:`fem_strain.io._text.parse_block`, ``np.loadtxt`` + line-accurate diagnosis),
as is the whole block when its line structure is wrong (a line with the wrong
number of columns, an ``ITEM:`` line, too few lines), so every error message is
exactly the Python path's.
"""
from __future__ import annotations

import numba
import numpy as np

from ..errors import ReadError
from ._scan import count_newlines_kernel
from ._text import parse_block

__all__ = ["parse_columns", "parse_table"]

_NB = dict(cache=True, nogil=True)
# helpers take scalars only and are inlined: a call with an array argument costs two
# atomic reference-count updates, measured at 250 ns here, more than parsing the token

# Decimal exponents covered by the power table (beyond them a float64 is 0 or inf).
_MIN_EXP10 = -348
_MAX_EXP10 = 347

# Row status codes of the kernel.
_OK = 0
_ODD = 1  # a token the kernel does not convert itself: parse this line in Python
_BAD = 2  # wrong line structure: let the Python path diagnose the whole block


def _power_table() -> np.ndarray:
    """(n, 2) uint64: [lo, hi] of the 128-bit mantissa of 10**e (rounded down), e = -348..347.

    Exact integer arithmetic, computed once at import (about a millisecond).
    """
    rows = []
    for e in range(_MIN_EXP10, _MAX_EXP10 + 1):
        if e >= 0:
            v = 10**e
            bl = v.bit_length()
            m = v >> (bl - 128) if bl > 128 else v << (128 - bl)
        else:
            d = 10 ** (-e)
            m = (1 << (d.bit_length() + 127)) // d
        rows.append((m & 0xFFFFFFFFFFFFFFFF, m >> 64))
    return np.array(rows, dtype=np.uint64)


_POW10 = _power_table()
_POW10.setflags(write=False)
# 1e0 .. 1e22: the powers of ten a float64 holds exactly
# followed by 2**(k - 1075), k = 0..2046, for assembling a float from mantissa and exponent
_EXACT10 = np.concatenate([[10.0**k for k in range(23)], np.ldexp(1.0, np.arange(-1075, 972))])
_EXACT10.setflags(write=False)


@numba.njit(inline="always", **_NB)
def _mul64(a, b):
    """Full 128-bit product of two uint64: (hi, lo)."""
    m32 = np.uint64(0xFFFFFFFF)
    s32 = np.uint64(32)
    a0 = a & m32
    a1 = a >> s32
    b0 = b & m32
    b1 = b >> s32
    w0 = a0 * b0
    t = a1 * b0 + (w0 >> s32)
    w1 = (t & m32) + a0 * b1
    hi = a1 * b1 + (t >> s32) + (w1 >> s32)
    lo = a * b
    return hi, lo


@numba.njit(inline="always", **_NB)
def _eisel_lemire(man, exp10, p_lo, p_hi):
    """``man * 10**exp10`` (man: uint64 > 0; p_lo, p_hi: the 128-bit power of ten) as the
    float's 53-bit mantissa and biased exponent: (mantissa, exponent, ok).

    Scalars only: on this kind of kernel a helper taking an array pays two atomic
    reference-count updates per call, far more than the arithmetic."""
    clz = 0  # leading zeros by binary search
    if man >> np.uint64(32) == np.uint64(0):
        man = man << np.uint64(32)
        clz += 32
    if man >> np.uint64(48) == np.uint64(0):
        man = man << np.uint64(16)
        clz += 16
    if man >> np.uint64(56) == np.uint64(0):
        man = man << np.uint64(8)
        clz += 8
    if man >> np.uint64(60) == np.uint64(0):
        man = man << np.uint64(4)
        clz += 4
    if man >> np.uint64(62) == np.uint64(0):
        man = man << np.uint64(2)
        clz += 2
    if man >> np.uint64(63) == np.uint64(0):
        man = man << np.uint64(1)
        clz += 1
    ret_exp2 = ((217706 * exp10) >> 16) + 64 + 1023 - clz  # floor(exp10 log2 10) + ...
    x_hi, x_lo = _mul64(man, p_hi)
    low9 = np.uint64(0x1FF)
    if x_hi & low9 == low9 and x_lo + man < man:
        y_hi, y_lo = _mul64(man, p_lo)
        merged_hi = x_hi
        merged_lo = x_lo + y_hi
        if merged_lo < x_lo:
            merged_hi += np.uint64(1)
        if merged_hi & low9 == low9 and merged_lo + np.uint64(1) == np.uint64(0) and y_lo + man < man:
            return np.uint64(0), 0, False
        x_hi = merged_hi
        x_lo = merged_lo
    msb = x_hi >> np.uint64(63)
    ret_man = x_hi >> (msb + np.uint64(9))
    ret_exp2 -= 1 - int(msb)
    if x_lo == np.uint64(0) and x_hi & low9 == np.uint64(0) and ret_man & np.uint64(3) == np.uint64(1):
        return np.uint64(0), 0, False  # exactly halfway: undecidable from 128 bits
    ret_man += ret_man & np.uint64(1)
    ret_man = ret_man >> np.uint64(1)
    if ret_man >> np.uint64(53) > np.uint64(0):
        ret_man = ret_man >> np.uint64(1)
        ret_exp2 += 1
    if ret_exp2 <= 0 or ret_exp2 >= 0x7FF:
        return np.uint64(0), 0, False  # subnormal or overflow: leave it to Python
    return ret_man, ret_exp2, True


@numba.njit(inline="always", **_NB)
def _is_space(c):
    return c == 32 or c == 9 or c == 13 or c == 11 or c == 12


@numba.njit(inline="always", **_NB)
def _all_digits8(v):
    hi = np.uint64(0xF0F0F0F0F0F0F0F0)
    return ((v & hi) | (((v + np.uint64(0x0606060606060606)) & hi) >> np.uint64(4))) == np.uint64(0x3333333333333333)


@numba.njit(inline="always", **_NB)
def _value8(v):
    """The number written by 8 ASCII digits packed little-endian in v (fast_float's SWAR step)."""
    v = v - np.uint64(0x3030303030303030)
    v = v * np.uint64(10) + (v >> np.uint64(8))
    mask = np.uint64(0x000000FF000000FF)
    v = ((v & mask) * np.uint64(0x000F424000000064)
         + ((v >> np.uint64(16)) & mask) * np.uint64(0x0000271000000001)) >> np.uint64(32)
    return v & np.uint64(0xFFFFFFFF)


@numba.njit(**_NB)
def _parse_rows(buf, start, end, row0, out0, out1, group, slot, status, pow10, exact10):
    """Parse the lines in ``buf[start:end]`` into rows ``row0...`` of the two tables; returns the rows seen.

    Column ``j`` of the text goes to ``out0[slot[j]]`` if ``group[j] == 0``, else to
    ``out1[slot[j]]`` (the columns a Snapshot keeps, and those it converts and drops).

    One function on purpose: the token parser is written out inline (no helper that
    takes ``buf``), see :func:`_eisel_lemire`. A token the kernel does not convert
    itself marks its line ``_ODD``; a wrong line structure marks it ``_BAD``.

    ``buf`` is indexed with unsigned integers: a signed index gets numba's negative-index
    wrap-around (a compare and a select per byte), which also keeps LLVM from merging the
    eight byte loads of a digit group into one; unsigned, the kernel ran 1.5x faster
    (1e6-particle block: 0.34 -> 0.22 s on one thread, 0.19 -> 0.13 s on two). Every ``i``
    here is an offset into ``buf`` and never negative.
    """
    ncols = group.shape[0]
    nrows = status.shape[0]
    u48 = np.uint64(48)
    u9 = np.uint64(9)
    u10 = np.uint64(10)
    u8e8 = np.uint64(100000000)
    two53 = np.uint64(9007199254740992)
    row = row0
    i = start
    while i < end:
        if row >= nrows:
            return row - row0 + 1
        col = 0
        st = _OK
        while True:
            while i < end and _is_space(buf[np.uint64(i)]):
                i += 1
            if i >= end or buf[np.uint64(i)] == 10:
                break
            if col >= ncols:
                st = _BAD
                break
            # ---- one token: [sign] digits [. digits] [e [sign] digits]
            neg = False
            c = buf[np.uint64(i)]
            if c == 45 or c == 43:  # - +
                neg = c == 45
                i += 1
            man = np.uint64(0)
            t0 = i
            while True:  # integer digits, 8 at a time while they last
                if i + 8 <= end:
                    v8 = (np.uint64(buf[np.uint64(i)]) | (np.uint64(buf[np.uint64(i + 1)]) << np.uint64(8))
                          | (np.uint64(buf[np.uint64(i + 2)]) << np.uint64(16)) | (np.uint64(buf[np.uint64(i + 3)]) << np.uint64(24))
                          | (np.uint64(buf[np.uint64(i + 4)]) << np.uint64(32)) | (np.uint64(buf[np.uint64(i + 5)]) << np.uint64(40))
                          | (np.uint64(buf[np.uint64(i + 6)]) << np.uint64(48)) | (np.uint64(buf[np.uint64(i + 7)]) << np.uint64(56)))
                    if _all_digits8(v8):
                        man = man * u8e8 + _value8(v8)
                        i += 8
                        continue
                break
            while i < end:
                d = np.uint64(buf[np.uint64(i)]) - u48  # wraps for bytes below '0'
                if d > u9:
                    break
                man = man * u10 + d
                i += 1
            nint = i - t0
            exp10 = 0
            nfrac = 0
            lead = 0
            if i < end and buf[np.uint64(i)] == 46:  # .
                i += 1
                if man == np.uint64(0):
                    while i < end and buf[np.uint64(i)] == 48:  # leading zeros of 0.000123: not significant
                        i += 1
                        lead += 1
                t1 = i
                while True:
                    if i + 8 <= end:
                        v8 = (np.uint64(buf[np.uint64(i)]) | (np.uint64(buf[np.uint64(i + 1)]) << np.uint64(8))
                              | (np.uint64(buf[np.uint64(i + 2)]) << np.uint64(16)) | (np.uint64(buf[np.uint64(i + 3)]) << np.uint64(24))
                              | (np.uint64(buf[np.uint64(i + 4)]) << np.uint64(32)) | (np.uint64(buf[np.uint64(i + 5)]) << np.uint64(40))
                              | (np.uint64(buf[np.uint64(i + 6)]) << np.uint64(48)) | (np.uint64(buf[np.uint64(i + 7)]) << np.uint64(56)))
                        if _all_digits8(v8):
                            man = man * u8e8 + _value8(v8)
                            i += 8
                            continue
                    break
                while i < end:
                    d = np.uint64(buf[np.uint64(i)]) - u48
                    if d > u9:
                        break
                    man = man * u10 + d
                    i += 1
                nfrac = i - t1
                exp10 = -(nfrac + lead)
            ok = nint + nfrac + lead > 0 and nint + nfrac <= 19  # a digit at all; fits a uint64
            if ok and i < end and (buf[np.uint64(i)] == 101 or buf[np.uint64(i)] == 69):  # e E
                i += 1
                eneg = False
                if i < end and (buf[np.uint64(i)] == 45 or buf[np.uint64(i)] == 43):
                    eneg = buf[np.uint64(i)] == 45
                    i += 1
                if i >= end or not (48 <= buf[np.uint64(i)] <= 57):
                    ok = False
                e = 0
                while i < end and 48 <= buf[np.uint64(i)] <= 57:
                    if e < 100000:
                        e = e * 10 + (buf[np.uint64(i)] - 48)
                    i += 1
                exp10 += -e if eneg else e
            if ok and i < end and not (_is_space(buf[np.uint64(i)]) or buf[np.uint64(i)] == 10):
                ok = False  # trailing garbage ("1.5x", "1e5.2", ...)
            value = 0.0
            if ok and man != np.uint64(0):
                if man > two53:
                    while exp10 < 0 and man % u10 == np.uint64(0):
                        man = man // u10  # "1303157231604361.0": exact integers take the fast path
                        exp10 += 1
                if man <= two53 and -22 <= exp10 <= 22:
                    # Clinger's fast path: both operands exact, one correctly rounded operation
                    value = float(man)
                    value = value * exact10[exp10] if exp10 >= 0 else value / exact10[-exp10]
                elif _MIN_EXP10 <= exp10 <= _MAX_EXP10:
                    m53, e2, ok = _eisel_lemire(man, exp10, pow10[exp10 - _MIN_EXP10, 0],
                                                pow10[exp10 - _MIN_EXP10, 1])
                    # a 53-bit mantissa converts exactly; times an exact power of two, so is a normal result
                    value = float(m53) * exact10[23 + e2]
                else:
                    ok = False
            if not ok:
                st = _ODD
                break
            if neg:
                value = -value
            if group[col] == 0:
                out0[slot[col], row] = value
            else:
                out1[slot[col], row] = value
            col += 1
        if st == _OK and col != ncols:
            st = _BAD  # too few numbers (an empty line too: np.loadtxt would skip it)
        status[row] = st
        while i < end and buf[np.uint64(i)] != 10:  # skip to the start of the next line
            i += 1
        i += 1
        row += 1
    return row - row0


@numba.njit(**_NB)
def _count_lines(buf, start, end):
    n = count_newlines_kernel(buf[start:end])
    if end > start and buf[end - 1] != 10:
        n += 1
    return n


@numba.njit(parallel=True, **_NB)
def parse_table_kernel(buf, nrows, group, nchunks, pow10, exact10):
    """Parse ``nrows`` lines of ``len(group)`` numbers: (table 0, table 1, row status, line count).

    Table g is (columns j with ``group[j] == g``, nrows), in the order of the text: each
    column contiguous. Two tables so that a reader can keep the columns it hands over as
    they are, and free the others (converted or combined) as one block."""
    ncols = group.shape[0]
    slot = np.zeros(ncols, dtype=np.int64)
    sizes = np.zeros(2, dtype=np.int64)
    for j in range(ncols):
        g = 1 if group[j] != 0 else 0
        slot[j] = sizes[g]
        sizes[g] += 1
    size = buf.shape[0]
    bounds = np.empty(nchunks + 1, dtype=np.int64)
    bounds[0] = 0
    for k in range(1, nchunks):
        j = max(bounds[k - 1], (size * k) // nchunks)
        while 0 < j < size and buf[j - 1] != 10:
            j += 1  # chunks start at the beginning of a line
        bounds[k] = j
    bounds[nchunks] = size
    counts = np.zeros(nchunks, dtype=np.int64)
    for k in numba.prange(nchunks):
        counts[k] = _count_lines(buf, bounds[k], bounds[k + 1])
    first = np.zeros(nchunks + 1, dtype=np.int64)
    for k in range(nchunks):
        first[k + 1] = first[k] + counts[k]
    out0 = np.empty((sizes[0], nrows), dtype=np.float64)  # column-major: each column contiguous
    out1 = np.empty((sizes[1], nrows), dtype=np.float64)
    status = np.zeros(nrows, dtype=np.uint8)
    if first[nchunks] != nrows:
        return out0, out1, status, first[nchunks]
    for k in numba.prange(nchunks):
        _parse_rows(buf, bounds[k], bounds[k + 1], first[k], out0, out1, group, slot, status, pow10, exact10)
    return out0, out1, status, first[nchunks]


def _nchunks(size: int) -> int:
    if size < 1 << 16:
        return 1
    # one chunk per thread: measured on 2 cores (1e6-particle block), 2 chunks parse in 0.185 s,
    # 8 in 0.26 s and 32 in 0.34 s, the one-thread time (the prange iterations are not spread evenly)
    return int(min(64, max(2, numba.get_num_threads())))


def parse_table(block: bytes, nrows: int, ncols: int, reader, first_line: int, what: str) -> np.ndarray:
    """``nrows`` lines of ``ncols`` whitespace-separated numbers -> ``(nrows, ncols)`` float64.

    Same contract and errors as :func:`fem_strain.io._text.parse_block` with
    ``delimiter=None`` (which it falls back to for odd lines and malformed blocks);
    bit-identical values. ``block``: bytes-like, or a uint8 array (a mapped block).
    """
    table, kept, _ = _parse(block, nrows, np.ones(ncols, dtype=bool), reader, first_line, what)
    return table if table is not None else kept.T  # (nrows, ncols) view whose columns are contiguous


def parse_columns(block, nrows: int, keep, reader, first_line: int, what: str) -> list[np.ndarray]:
    """The ``len(keep)`` columns of a numeric block as (nrows,) float64 arrays (errors as
    :func:`parse_table`). The columns with ``keep[j]`` True are rows of one table, the others
    of another, so that dropping the latter (columns a reader converts: ids, integer
    types, positions it stacks) frees their memory instead of a view keeping it alive."""
    keep = np.asarray(keep, dtype=bool)
    table, kept, other = _parse(block, nrows, keep, reader, first_line, what)
    if table is not None:
        return [table[:, j] for j in range(keep.size)]
    slot = np.cumsum(keep) - 1
    slot[~keep] = np.cumsum(~keep)[~keep] - 1
    return [kept[slot[j]] if keep[j] else other[slot[j]] for j in range(keep.size)]


def _parse(block, nrows, keep, reader, first_line, what):
    """(table, None, None) from the Python path, or (None, kept columns, other columns)."""
    ncols = keep.size
    if isinstance(block, np.ndarray):  # a mapped block (LineReader.map_lines): bytes only for the Python path
        buf, block = block, _LazyBytes(block)
    else:
        buf = np.frombuffer(block, dtype=np.uint8)
    if nrows == 0 or ncols == 0:
        return parse_block(_raw(block), nrows, ncols, reader, first_line, None, what), None, None
    group = (~keep).astype(np.int64)
    kept, other, status, nlines = parse_table_kernel(buf, nrows, group, _nchunks(buf.shape[0]), _POW10, _EXACT10)
    if nlines != nrows or (status == _BAD).any():
        return parse_block(_raw(block), nrows, ncols, reader, first_line, None, what), None, None
    odd = np.flatnonzero(status == _ODD)
    if odd.size:
        # the Python path for the lines the kernel left alone (nan, inf, >19 digits...)
        lines = _raw(block).split(b"\n")
        sub = b"\n".join(lines[k] for k in odd.tolist()) + b"\n"
        try:
            fixed = parse_block(sub, odd.size, ncols, reader, first_line, None, what,
                                line_numbers=(first_line + odd).tolist())
        except ReadError:
            # diagnose on the whole block: the message is then exactly the Python path's
            return parse_block(_raw(block), nrows, ncols, reader, first_line, None, what), None, None
        ik = io = 0
        for j in range(ncols):
            if keep[j]:
                kept[ik, odd] = fixed[:, j]
                ik += 1
            else:
                other[io, odd] = fixed[:, j]
                io += 1
    return None, kept, other


def _raw(block):
    """The block as bytes-like for the Python path (a mapped block is copied then, once)."""
    return bytes(block) if isinstance(block, _LazyBytes) else block


class _LazyBytes:
    """``bytes(x)`` of a uint8 array, made once and only if asked for (the Python paths)."""

    __slots__ = ("_array", "_bytes")

    def __init__(self, array):
        self._array = array
        self._bytes = None

    def __bytes__(self):
        if self._bytes is None:
            self._bytes = self._array.tobytes()
        return self._bytes
