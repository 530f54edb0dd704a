"""Spatial helpers shared by the strain methods (FD, LSQ) and the benchmarks: the bounding box, the mean
particle spacing, a counting sort of points into square cells, and a parallel row gather."""
from __future__ import annotations

import numba
import numpy as np

from .errors import InputError
from .numba_config import NUMBA_OPTS, PARALLEL_OPTS

__all__ = ["bounds", "bounds_pass", "mean_spacing", "cell_sort", "take_rows", "empty"]


def bounds(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(X.min(axis=0), X.max(axis=0))`` of an (N, 2) array, column by column: numpy's axis-0
    reduction of a two-column array is about 14x slower (2 ms against 0.14 ms at 1e5 rows).
    Any dtype, NaN propagates; :func:`bounds_pass` is the one-pass kernel for validated float64 clouds."""
    lo = np.array([X[:, 0].min(), X[:, 1].min()])
    hi = np.array([X[:, 0].max(), X[:, 1].max()])
    return lo, hi


def mean_spacing(X: np.ndarray, lo=None, hi=None) -> float:
    """Mean particle spacing ``sqrt(A / N)`` (m) of the cloud ``X`` (N, 2).

    ``A`` is the bounding-box area, with the smaller extent floored at
    ``Lmax / N`` so that a (nearly) collinear cloud gets its 1D spacing
    ``Lmax / N`` instead of zero. Shared by the FD and LSQ defaults.
    """
    n = X.shape[0]
    if lo is None or hi is None:
        lo, hi = bounds(X)
    ext = hi - lo
    lmax = float(ext.max())
    if not lmax > 0.0:
        raise InputError("all reference positions coincide; the particle spacing is zero")
    lmin = max(float(ext.min()), lmax / n)
    return float(np.sqrt(lmax * lmin / n))


#: glibc's largest mmap threshold: larger blocks are mapped fresh by every allocation and unmapped when freed
_HEAP_BLOCK_MAX = 32 << 20


def empty(shape, dtype=np.float64) -> np.ndarray:
    """An uninitialised array for a kernel's output or scratch, allocated the way that touches fastest on this
    VM (issue 14, session 13, where fresh memory costs about 3 us per 4 KiB page):

    * up to 32 MiB (glibc's largest mmap threshold) by numpy, which asks for transparent huge pages from 4 MB
      up. Such blocks come from the heap and are reused by the next call; in a kernel's own allocation the
      same arrays were faulted again call after call (a cold 1e6 call made 50k page faults and 0.13-0.14 s
      of system time; with the mesh's and the recovery's arrays allocated here 17k and 0.07-0.08 s);
    * above it inside numba (plain pages): such blocks are mapped fresh by every call either way, and huge
      pages there measured slower (a 4e6 call 1.04x, its system time no lower).
    """
    shape = (shape,) if isinstance(shape, (int, np.integer)) else tuple(shape)
    dtype = np.dtype(dtype)
    if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize <= _HEAP_BLOCK_MAX:
        return np.empty(shape, dtype)
    return _numba_empty(tuple(int(d) for d in shape), dtype.type)


@numba.njit(**NUMBA_OPTS)
def _numba_empty(shape, dtype):
    return np.empty(shape, dtype)


def take_rows(A, order):
    """A[order] for A (N, 2) float64, as a parallel gather (into :func:`empty`)."""
    out = empty((order.shape[0], 2))
    _take_rows(A, order, out)
    return out


@numba.njit(**PARALLEL_OPTS)
def _take_rows(A, order, out):
    for p in numba.prange(order.shape[0]):
        q = order[p]
        out[p, 0] = A[q, 0]
        out[p, 1] = A[q, 1]


@numba.njit(**NUMBA_OPTS)
def bounds_pass(A):
    """One pass over a finite A (N, 2) float64 (N >= 1): (xmin, xmax, ymin, ymax, max |coordinate|)."""
    x0 = x1 = A[0, 0]
    y0 = y1 = A[0, 1]
    for p in range(1, A.shape[0]):
        x = A[p, 0]
        y = A[p, 1]
        x0 = min(x0, x)
        x1 = max(x1, x)
        y0 = min(y0, y)
        y1 = max(y1, y)
    return x0, x1, y0, y1, max(max(-x0, x1), max(-y0, y1))


@numba.njit(**NUMBA_OPTS)
def cell_sort(P, cell, ncx, ncy):
    """Counting sort of points P (N, 2) (coordinates >= 0) into square cells of size ``cell``.

    Returns order (N,) (sorted -> original) and the cell starts (ncx * ncy + 1,)
    in the sorted order.
    """
    n = P.shape[0]
    cid = np.empty(n, dtype=np.int64)
    count = np.zeros(ncx * ncy + 1, dtype=np.int64)
    for p in range(n):
        cx = min(int(P[p, 0] / cell), ncx - 1)
        cy = min(int(P[p, 1] / cell), ncy - 1)
        c = cy * ncx + cx
        cid[p] = c
        count[c + 1] += 1
    for c in range(ncx * ncy):
        count[c + 1] += count[c]
    fill = count[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for p in range(n):
        c = cid[p]
        order[fill[c]] = p
        fill[c] += 1
    return order, count
