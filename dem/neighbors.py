"""Cell-list built Verlet (half) neighbour list with a skin, O(N).

Build, at each rebuild (policy in ``simulation.py``):

1. ``cell_sort``: particles binned in square cells of side >= 2 r_max + skin
   and counting-sorted by cell (row-major); the simulation reorders all particle
   arrays by that order, so that neighbours are close in memory and the cell
   list is just ``cell_start``.  The row <-> id mapping is the state's ``ids``.
2. ``half_list_kernel``: for each particle i, neighbours j > i with
   ``|x_i - x_j| < r_i + r_j + skin`` from its own cell (j > i) and the four
   "forward" cells (E, NW, N, NE).  Because particles are sorted by cell and
   those cells have larger indices, every pair appears exactly once, as (i, j)
   with j > i.  Output into a fixed capacity (N, cap) array; counts beyond the
   capacity are still counted, so the caller sees an overflow and rebuilds with
   a larger capacity (nothing is silently dropped).
3. ``compact``: CSR ``start`` (N+1,), ``pj`` (P,) -- pair k = (i, pj[k]) for
   start[i] <= k < start[i+1];  ``reverse_index``: the pairs in which each
   particle is the j side (``rev_start``, ``rev_k``) for the force gather.
4. ``remap_kernel``: tangential (and rolling) history carried over from the
   old list by pair identity, so contacts survive rebuilds and reorderings.

The list is valid while no particle has moved more than skin / 2.

A rebuild happens every few tens of steps and costs about as much as two or
three force steps: serial kernels for small systems, the parallel variants of the
two costly ones (half list, history remap: one implementation each, a serial or a
parallel loop over the rows, ``parallel=True`` in ``build``) for large ones, so
that the rebuild is not the serial part that caps the speed-up.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from .config import INLINE, NUMBA_OPTS, NUMBA_PAR_OPTS, PARALLEL
from .state import take_rows


@njit(**NUMBA_OPTS)
def cell_sort(pos, xmin, ymin, inv_cell, ncx, ncy):
    """Stable counting sort of particles by cell.

    Returns order (N,) int64 (new row k = old row order[k]), cell_start
    (ncx*ncy + 1,) int64 offsets into the sorted order, and the cell of every
    sorted particle (N,) int64.
    """
    n = pos.shape[0]
    ncell = ncx * ncy
    cell = np.empty(n, np.int64)
    counts = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        cx = int((pos[i, 0] - xmin) * inv_cell)
        cy = int((pos[i, 1] - ymin) * inv_cell)
        cx = min(max(cx, 0), ncx - 1)
        cy = min(max(cy, 0), ncy - 1)
        c = cy * ncx + cx
        cell[i] = c
        counts[c + 1] += 1
    for c in range(ncell):
        counts[c + 1] += counts[c]
    fill = counts[:ncell].copy()
    order = np.empty(n, np.int64)
    sorted_cell = np.empty(n, np.int64)
    for i in range(n):
        c = cell[i]
        order[fill[c]] = i
        sorted_cell[fill[c]] = c
        fill[c] += 1
    return order, counts, sorted_cell


@njit(**INLINE)
def _half_row(i, pos, radius, cell, cell_start, ncx, ncy, skin, cap, nbr, count):
    """Neighbours j > i of particle i in its own and the 4 forward cells; writes row i."""
    c = cell[i]
    cx = c % ncx
    cy = c // ncx
    xi = pos[i, 0]
    yi = pos[i, 1]
    ri = radius[i] + skin
    cnt = 0
    for s in range(5):
        if s == 0:
            nx, ny = cx, cy
        elif s == 1:
            nx, ny = cx + 1, cy
        elif s == 2:
            nx, ny = cx - 1, cy + 1
        elif s == 3:
            nx, ny = cx, cy + 1
        else:
            nx, ny = cx + 1, cy + 1
        if nx < 0 or nx >= ncx or ny >= ncy:
            continue
        cc = ny * ncx + nx
        j0 = cell_start[cc]
        if s == 0:
            j0 = i + 1
        for j in range(j0, cell_start[cc + 1]):
            dx = pos[j, 0] - xi
            dy = pos[j, 1] - yi
            cut = ri + radius[j]
            if dx * dx + dy * dy < cut * cut:
                if cnt < cap:
                    nbr[i, cnt] = j
                cnt += 1
    count[i] = cnt


#: the neighbour kernels compiled in this process, by (kind, parallel) (``half_list_kernel``, ``remap_kernel``)
_KERNELS: dict = {}


def _variant(kind: str, parallel: bool, make):
    key = (kind, bool(parallel) and PARALLEL)
    fn = _KERNELS.get(key)
    if fn is None:
        fn = _KERNELS[key] = make(key[1])
    return fn


def half_list_kernel(parallel: bool):
    """The compiled half-list builder ``(pos, radius, cell, cell_start, ncx, ncy, skin, cap) -> (nbr,
    count)``: serial or parallel over the rows (each row writes its own slots, so both give the same
    list).  pos (N, 2), radius (N,), cell (N,) cell of each (sorted) particle, cell_start (ncell+1,);
    nbr (N, cap) int64 and count (N,) int64 (count may exceed cap: overflow).

    ONE implementation for both, made and cached like ``integrate.step_loop``: the closure's only
    cell is ``range`` or ``prange`` (a plain value, which also makes the two variants' numba cache
    keys differ), the row function a module global; a new process loads both from the disk cache."""
    return _variant("half_list", parallel, _make_half_list)


def _make_half_list(parallel):
    rows = prange if parallel else range

    def build_half_list(pos, radius, cell, cell_start, ncx, ncy, skin, cap):
        n = pos.shape[0]
        nbr = np.empty((n, cap), np.int64)
        count = np.zeros(n, np.int64)
        for i in rows(n):
            _half_row(i, pos, radius, cell, cell_start, ncx, ncy, skin, cap, nbr, count)
        return nbr, count

    return njit(**(NUMBA_PAR_OPTS if parallel else NUMBA_OPTS))(build_half_list)


@njit(**NUMBA_OPTS)
def compact(nbr, count, start):
    """CSR neighbour array pj (P,) from the padded (N, cap) list and start (N+1,)."""
    n = nbr.shape[0]
    pj = np.empty(start[n], np.int64)
    for i in range(n):
        s = start[i]
        for k in range(count[i]):
            pj[s + k] = nbr[i, k]
    return pj


@njit(**NUMBA_OPTS)
def reverse_index(pj, n):
    """For each particle j the pair indices k with pj[k] == j, ascending.

    Returns rev_start (n+1,) and rev_k (P,) int64.
    """
    rev_start = np.zeros(n + 1, np.int64)
    for k in range(pj.shape[0]):
        rev_start[pj[k] + 1] += 1
    for j in range(n):
        rev_start[j + 1] += rev_start[j]
    fill = rev_start[:n].copy()
    rev_k = np.empty(pj.shape[0], np.int64)
    for k in range(pj.shape[0]):
        j = pj[k]
        rev_k[fill[j]] = k
        fill[j] += 1
    return rev_start, rev_k


@njit(**INLINE)
def _remap_row(i, start, pj, old_of_new, old_start, old_pj, old_xi, old_theta, with_theta, xi, theta):
    """The history of the new pairs of row ``i`` (shared by the serial and the parallel twin)."""
    oi = old_of_new[i]
    for k in range(start[i], start[i + 1]):
        oj = old_of_new[pj[k]]
        a = min(oi, oj)
        b = max(oi, oj)
        for kk in range(old_start[a], old_start[a + 1]):
            if old_pj[kk] == b:
                xi[k] = old_xi[kk]
                if with_theta:
                    theta[k] = old_theta[kk] if oi < oj else -old_theta[kk]
                break


def remap_kernel(parallel: bool):
    """The compiled history remap ``(start, pj, old_of_new, old_start, old_pj, old_xi, old_theta,
    with_theta) -> (xi, theta)``, serial or parallel over the new rows (made and cached as
    ``half_list_kernel``): the history of the new pairs from the old list, matched by pair identity.

    old_of_new (N,): old row of each new row (identity without reordering).  old_start/old_pj: the
    previous list in old rows, whose pairs are (a, b), a < b.  The tangential displacement ``xi`` is
    invariant under swapping i and j (both the tangent and the relative velocity flip); the rolling
    rotation ``theta`` flips sign.  Pairs not found start from zero."""
    return _variant("remap", parallel, _make_remap)


def _make_remap(parallel):
    rows = prange if parallel else range

    def remap_history(start, pj, old_of_new, old_start, old_pj, old_xi, old_theta, with_theta):
        n = start.shape[0] - 1
        xi = np.zeros(pj.shape[0])
        theta = np.zeros(pj.shape[0] if with_theta else 0)
        for i in rows(n):
            _remap_row(i, start, pj, old_of_new, old_start, old_pj, old_xi, old_theta, with_theta, xi, theta)
        return xi, theta

    return njit(**(NUMBA_PAR_OPTS if parallel else NUMBA_OPTS))(remap_history)


@njit(**NUMBA_OPTS)
def near_walls(pos, radius, p0, p1, margin):
    """(N,) bool: particle centre within radius + margin of any wall segment."""
    n = pos.shape[0]
    nw = p0.shape[0]
    near = np.zeros(n, np.bool_)
    for i in range(n):
        for w in range(nw):
            ex = p1[w, 0] - p0[w, 0]
            ey = p1[w, 1] - p0[w, 1]
            t = ((pos[i, 0] - p0[w, 0]) * ex + (pos[i, 1] - p0[w, 1]) * ey) / (ex * ex + ey * ey)
            t = min(max(t, 0.0), 1.0)
            dx = p0[w, 0] + t * ex - pos[i, 0]
            dy = p0[w, 1] + t * ey - pos[i, 1]
            cut = radius[i] + margin
            if dx * dx + dy * dy < cut * cut:
                near[i] = True
    return near


def build(pos, radius, skin, cap, parallel=False):
    """Python driver: sort + half list + CSR, growing the capacity on overflow.

    Returns dict(order, start, pj, rev_start, rev_k, cap).  ``order`` must be
    applied to every particle array before using the list (pos, radius given
    here are the unsorted ones).
    """
    n = pos.shape[0]
    if n == 0:
        z = np.zeros(1, np.int64)
        e = np.zeros(0, np.int64)
        return dict(order=e, start=z, pj=e, rev_start=z.copy(), rev_k=e, cap=cap)
    cs = 2.0 * float(radius.max()) + skin
    # per column: numpy's pos.min(axis=0) of an (N, 2) array is ~30x slower (0.66 ms at 16,797 rows)
    xmin, xmax, ymin, ymax = pos[:, 0].min(), pos[:, 0].max(), pos[:, 1].min(), pos[:, 1].max()
    # a runaway cloud must not allocate an absurd grid: at most ~4 cells per particle
    while ((xmax - xmin) / cs + 1) * ((ymax - ymin) / cs + 1) > 4 * n + 64:
        cs *= 2.0
    ncx = int((xmax - xmin) / cs) + 1
    ncy = int((ymax - ymin) / cs) + 1
    order, cell_start, cell = cell_sort(pos, xmin, ymin, 1.0 / cs, ncx, ncy)
    spos = take_rows(pos, order)
    srad = take_rows(radius, order)
    while True:
        kernel = half_list_kernel(parallel)
        nbr, count = kernel(spos, srad, cell, cell_start, ncx, ncy, skin, cap)
        mx = int(count.max())
        if mx <= cap:
            break
        cap = max(2 * cap, mx)
    start = np.zeros(n + 1, np.int64)
    np.cumsum(count, out=start[1:])
    pj = compact(nbr, count, start)
    rev_start, rev_k = reverse_index(pj, n)
    return dict(order=order, start=start, pj=pj, rev_start=rev_start, rev_k=rev_k, cap=cap)
