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
from ._text import parse_block

__all__ = ["parse_table"]

_NB = dict(cache=True, nogil=True)
# helpers are inlined at numba level: a call per token with array arguments costs
# two atomic reference-count updates, more than parsing the token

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
def _eisel_lemire(man, exp10, neg, pow10, pow2):
    """Nearest float64 of ``man * 10**exp10`` (man: uint64 > 0); (value, ok)."""
    if exp10 < _MIN_EXP10 or exp10 > _MAX_EXP10:
        return 0.0, False
    clz = 0  # leading zeros by binary search (no libm call)
    for k in (32, 16, 8, 4, 2, 1):
        if man >> np.uint64(64 - k) == np.uint64(0):
            man = man << np.uint64(k)
            clz += k
    ret_exp2 = ((217706 * exp10) >> 16) + 64 + 1023 - clz  # floor(exp10 log2 10) + ...
    row = exp10 - _MIN_EXP10
    x_hi, x_lo = _mul64(man, pow10[row, 1])
    low9 = np.uint64(0x1FF)
    if x_hi & low9 == low9 and x_lo + man < man:
        y_hi, y_lo = _mul64(man, pow10[row, 0])
        merged_hi = x_hi
        merged_lo = x_lo + y_hi
        if merged_lo < x_lo:
            merged_hi += np.uint64(1)
        if merged_hi & low9 == low9 and merged_lo + np.uint64(1) == np.uint64(0) and y_lo + man < man:
            return 0.0, False
        x_hi = merged_hi
        x_lo = merged_lo
    msb = x_hi >> np.uint64(63)
    ret_man = x_hi >> (msb + np.uint64(9))
    ret_exp2 -= 1 - int(msb)
    if x_lo == 0 and x_hi & low9 == 0 and ret_man & np.uint64(3) == np.uint64(1):
        return 0.0, False  # exactly halfway: undecidable from 128 bits
    ret_man += ret_man & np.uint64(1)
    ret_man = ret_man >> np.uint64(1)
    if ret_man >> np.uint64(53) > 0:
        ret_man = ret_man >> np.uint64(1)
        ret_exp2 += 1
    if ret_exp2 <= 0 or ret_exp2 >= 0x7FF:
        return 0.0, False  # subnormal or overflow: leave it to Python
    # ret_man < 2**53 converts exactly; times an exact power of two, a normal result is exact
    v = float(ret_man) * pow2[ret_exp2]
    return (-v if neg else v), True


@numba.njit(inline="always", **_NB)
def _is_space(c):
    return c == 32 or c == 9 or c == 13 or c == 11 or c == 12


@numba.njit(inline="always", **_NB)
def _load8(buf, i):
    """Bytes buf[i:i+8] as a little-endian uint64 (independent loads, no dependency chain)."""
    return (np.uint64(buf[i]) | (np.uint64(buf[i + 1]) << np.uint64(8))
            | (np.uint64(buf[i + 2]) << np.uint64(16)) | (np.uint64(buf[i + 3]) << np.uint64(24))
            | (np.uint64(buf[i + 4]) << np.uint64(32)) | (np.uint64(buf[i + 5]) << np.uint64(40))
            | (np.uint64(buf[i + 6]) << np.uint64(48)) | (np.uint64(buf[i + 7]) << np.uint64(56)))


@numba.njit(inline="always", **_NB)
def _all_digits8(v):
    hi = np.uint64(0xF0F0F0F0F0F0F0F0)
    return ((v & hi) | (((v + np.uint64(0x0606060606060606)) & hi) >> np.uint64(4))) == np.uint64(0x3333333333333333)


@numba.njit(inline="always", **_NB)
def _value8(v):
    """The number written by 8 ASCII digits packed in v (fast_float's SWAR step)."""
    v = v - np.uint64(0x3030303030303030)
    v = v * np.uint64(10) + (v >> np.uint64(8))
    mask = np.uint64(0x000000FF000000FF)
    v = ((v & mask) * np.uint64(0x000F424000000064)
         + ((v >> np.uint64(16)) & mask) * np.uint64(0x0000271000000001)) >> np.uint64(32)
    return v & np.uint64(0xFFFFFFFF)


@numba.njit(inline="always", **_NB)
def _digits(buf, i, end, man):
    """Append the run of decimal digits at buf[i:] to man; (man, next index)."""
    while i + 8 <= end:
        v = _load8(buf, i)
        if not _all_digits8(v):
            break
        man = man * np.uint64(100000000) + _value8(v)
        i += 8
    while i < end:
        d = np.uint64(buf[i]) - np.uint64(48)  # wraps for bytes below '0'
        if d > np.uint64(9):
            break
        man = man * np.uint64(10) + d
        i += 1
    return man, i


@numba.njit(inline="always", **_NB)
def _parse_token(buf, i, end, pow10, exact10):
    """Parse a decimal number starting at ``buf[i]`` (not a space); returns (value, next index, ok).

    ``next`` is the first byte after the token; ok is False for anything the kernel
    leaves to Python (the caller then re-parses the whole line there).
    """
    neg = False
    c = buf[i]
    if c == 45 or c == 43:  # - +
        neg = c == 45
        i += 1
    start = i
    man, i = _digits(buf, i, end, np.uint64(0))
    nint = i - start
    exp10 = 0
    nfrac = 0
    lead = 0
    if i < end and buf[i] == 46:  # .
        i += 1
        if man == 0:
            while i < end and buf[i] == 48:  # leading zeros of 0.000123: not significant
                i += 1
                lead += 1
        fstart = i
        man, i = _digits(buf, i, end, man)
        nfrac = i - fstart
        exp10 = -(nfrac + lead)
    if nint + nfrac + lead == 0:
        return 0.0, i, False  # no digit at all
    if nint + nfrac > 19:
        return 0.0, i, False  # more digits than a uint64 holds exactly
    if i < end and (buf[i] == 101 or buf[i] == 69):  # e E
        i += 1
        eneg = False
        if i < end and (buf[i] == 45 or buf[i] == 43):
            eneg = buf[i] == 45
            i += 1
        if i >= end or not (48 <= buf[i] <= 57):
            return 0.0, i, False
        e = 0
        while i < end and 48 <= buf[i] <= 57:
            if e < 100000:
                e = e * 10 + (buf[i] - 48)
            i += 1
        exp10 += -e if eneg else e
    if i < end and not (_is_space(buf[i]) or buf[i] == 10):
        return 0.0, i, False  # trailing garbage ("1.5x", "1e5.2", ...)
    if man == 0:
        return (-0.0 if neg else 0.0), i, True
    if man > np.uint64(9007199254740992):
        while exp10 < 0 and man % np.uint64(10) == np.uint64(0):
            man = man // np.uint64(10)  # "1303157231604361.0": exact integers take the fast path
            exp10 += 1
    if man <= np.uint64(9007199254740992) and -22 <= exp10 <= 22:
        # Clinger's fast path: both operands exact, one correctly rounded operation
        v = float(man)
        v = v * exact10[exp10] if exp10 >= 0 else v / exact10[-exp10]
        return (-v if neg else v), i, True
    v, ok = _eisel_lemire(man, exp10, neg, pow10, exact10[23:])
    return v, i, ok


@numba.njit(**_NB)
def _parse_rows(buf, start, end, row0, out, status, pow10, exact10):
    """Parse the lines in ``buf[start:end]`` into ``out[row0:]``; returns the rows seen."""
    ncols = out.shape[0]
    nrows = out.shape[1]
    row = row0
    i = start
    while i < end:
        if row >= nrows:
            return row - row0 + 1  # more lines than expected: the caller sees the count
        col = 0
        st = _OK
        while True:
            while i < end and _is_space(buf[i]):
                i += 1
            if i >= end or buf[i] == 10:
                break
            if col >= ncols:
                st = _BAD
                break
            v, i, ok = _parse_token(buf, i, end, pow10, exact10)
            if not ok:
                st = _ODD
                break
            out[col, row] = v
            col += 1
        if st == _OK and col != ncols:
            st = _BAD  # too few numbers (an empty line too: np.loadtxt would skip it)
        status[row] = st
        # skip to the start of the next line
        while i < end and buf[i] != 10:
            i += 1
        i += 1
        row += 1
    return row - row0


@numba.njit(**_NB)
def _count_lines(buf, start, end):
    n = 0
    for i in range(start, end):
        if buf[i] == 10:
            n += 1
    if end > start and buf[end - 1] != 10:
        n += 1
    return n


@numba.njit(parallel=True, **_NB)
def parse_table_kernel(buf, nrows, ncols, nchunks, pow10, exact10):
    """Parse ``nrows`` lines of ``ncols`` numbers; (table (ncols, nrows), row status, line count)."""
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
    out = np.empty((ncols, nrows), dtype=np.float64)  # column-major: each column contiguous
    status = np.zeros(nrows, dtype=np.uint8)
    if first[nchunks] != nrows:
        return out, status, first[nchunks]
    for k in numba.prange(nchunks):
        _parse_rows(buf, bounds[k], bounds[k + 1], first[k], out, status, pow10, exact10)
    return out, status, first[nchunks]


def _nchunks(size: int) -> int:
    if size < 1 << 16:
        return 1
    return int(min(64, max(2, 4 * numba.get_num_threads())))


def parse_table(block: bytes, nrows: int, ncols: int, reader, first_line: int, what: str) -> np.ndarray:
    """``nrows`` lines of ``ncols`` whitespace-separated numbers -> ``(nrows, ncols)`` float64.

    Same contract and errors as :func:`fem_strain.io._text.parse_block` with
    ``delimiter=None`` (which it falls back to for odd lines and malformed blocks);
    bit-identical values.
    """
    if nrows == 0 or ncols == 0:
        return parse_block(block, nrows, ncols, reader, first_line, None, what)
    buf = np.frombuffer(block, dtype=np.uint8)
    columns, status, nlines = parse_table_kernel(buf, nrows, ncols, _nchunks(len(block)), _POW10, _EXACT10)
    table = columns.T  # (nrows, ncols) view whose columns are contiguous (cheap to take apart)
    if nlines != nrows or (status == _BAD).any():
        return parse_block(block, nrows, ncols, reader, first_line, None, what)
    odd = np.flatnonzero(status == _ODD)
    if odd.size:
        # the Python path for the lines the kernel left alone (nan, inf, >19 digits...)
        lines = block.split(b"\n")
        sub = b"\n".join(lines[k] for k in odd.tolist()) + b"\n"
        try:
            table[odd] = parse_block(sub, odd.size, ncols, reader, first_line, None, what,
                                     line_numbers=(first_line + odd).tolist())
        except ReadError:
            # diagnose on the whole block: the message is then exactly the Python path's
            return parse_block(block, nrows, ncols, reader, first_line, None, what)
    return table
