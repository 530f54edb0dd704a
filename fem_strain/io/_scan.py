"""Newline scanning of raw text buffers in numba (line counting, the k-th line end).

``bytes.count(b"\\n")`` runs at about 1.5 GB/s here; these kernels count blocks of
255 bytes into a uint8 accumulator, a loop the compiler vectorises (about 5 GB/s),
and find the k-th newline in the same single pass (the end of a frame's atom block).
The kernels take the slice to scan as a whole array and index it from 0: with a
start offset the compiler cannot prove indices non-negative and does not vectorise.
"""
from __future__ import annotations

import numba
import numpy as np

__all__ = ["count_newlines", "nth_newline", "nth_newline_parallel"]

_NB = dict(cache=True, nogil=True)


@numba.njit(**_NB)
def count_newlines_kernel(buf):
    """Number of newline bytes in the uint8 array ``buf``."""
    n = 0
    i = 0
    end = buf.shape[0]
    while i + 256 <= end:
        c = np.uint8(0)  # at most 255 matches: counted in 8 bits, 32 lanes at a time
        for j in range(i, i + 255):
            c += buf[j] == np.uint8(10)
        n += c + (buf[i + 255] == 10)
        i += 256
    for j in range(i, end):
        n += buf[j] == 10
    return n


@numba.njit(**_NB)
def _nth_kernel(buf, k):
    """(index of the k-th newline in ``buf``, k) or (-1, newlines in ``buf``)."""
    n = 0
    i = 0
    end = buf.shape[0]
    while i + 256 <= end:
        c = np.uint8(0)
        for j in range(i, i + 255):
            c += buf[j] == np.uint8(10)
        m = n + c + (buf[i + 255] == 10)
        if m >= k:
            break
        n = m
        i += 256
    for j in range(i, end):
        if buf[j] == 10:
            n += 1
            if n == k:
                return j, k
    return -1, n


@numba.njit(parallel=True, **_NB)
def _nth_parallel_kernel(buf, k, npieces):
    """:func:`_nth_kernel` with the counting spread over ``npieces`` pieces on the threads."""
    size = buf.shape[0]
    counts = np.zeros(npieces, dtype=np.int64)
    for p in numba.prange(npieces):
        counts[p] = count_newlines_kernel(buf[(size * p) // npieces:(size * (p + 1)) // npieces])
    n = 0
    for p in range(npieces):
        if n + counts[p] >= k:
            lo = (size * p) // npieces
            i, _ = _nth_kernel(buf[lo:(size * (p + 1)) // npieces], k - n)
            return lo + i, k
        n += counts[p]
    return -1, n


def _as_u8(buf) -> np.ndarray:
    return buf if isinstance(buf, np.ndarray) else np.frombuffer(buf, dtype=np.uint8)


def count_newlines(buf, start: int = 0, end: int | None = None) -> int:
    """Number of ``\\n`` bytes in ``buf[start:end]`` (bytes, bytearray or uint8 array)."""
    return int(count_newlines_kernel(_as_u8(buf)[start:end]))


def nth_newline(buf, start: int, k: int, end: int | None = None) -> tuple[int, int]:
    """(index of the k-th (1-based) newline at or after ``start``, k), or (-1, newlines found)."""
    if k <= 0:
        return start - 1, 0
    i, c = _nth_kernel(_as_u8(buf)[start:end], k)
    return (int(i) + start if i >= 0 else -1), int(c)


def nth_newline_parallel(buf, start: int, k: int, end: int | None = None) -> tuple[int, int]:
    """:func:`nth_newline` counting on all numba threads: for long ranges that are known to
    hold about ``k`` lines (a window sized from the line length), where one thread scans
    at about 5 GB/s and the parse that follows waits for it."""
    if k <= 0:
        return start - 1, 0
    arr = _as_u8(buf)[start:end]
    pieces = int(numba.get_num_threads()) if arr.shape[0] >= 1 << 22 else 1
    i, c = _nth_parallel_kernel(arr, k, max(1, pieces))
    return (int(i) + start if i >= 0 else -1), int(c)
