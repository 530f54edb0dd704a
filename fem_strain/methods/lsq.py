"""LSQ path: local least-squares deformation gradient per particle (Falk & Langer 1998).

For particle ``i`` with reference neighbours ``j`` (at distance <= ``cutoff``
from ``X_i`` in the reference configuration, as OVITO counts them, or its
``k`` nearest), with reference and
current relative vectors ``D_ij = X_j - X_i`` and ``d_ij = x_j - x_i``::

    V = sum_j D_ij D_ij^T,   W = sum_j d_ij D_ij^T,   F = W V^-1

the best affine map of the neighbourhood in the least-squares sense (Shimizu,
Ogata & Li 2007; OVITO's AtomicStrainModifier, which uses the same sums with
unit weights). We accumulate ``W - V = sum (u_j - u_i) D_ij^T`` and return
``H = (W - V) V^-1`` directly, so small strains and rigid rotations keep all
their digits. The non-affine residual (``fields`` containing ``"d2min"``) is

    D2min_i = sum_j |d_ij - F D_ij|^2     (m^2)

summed over the neighbours and **not** divided by their number, as Falk &
Langer define it and as OVITO outputs it ("Nonaffine Squared Displacement";
checked against OVITO 3.17 in ``tests/fem_strain/test_lsq.py``).

Flags (NaN fields): ``too_few_neighbours`` (fewer than ``min_neighbours``,
default 3), ``collinear`` (the neighbourhood is (nearly) one-dimensional:
the eigenvalues of ``V`` satisfy ``lambda_min < rcond * lambda_max``, a
scale-free test; default ``rcond = 1e-6``, i.e. a neighbour cloud thinner
than 1/1000 of its length).

The neighbour search is a fused numba cell-list kernel (cells of size
``cutoff`` in a counting-sorted, hence spatially coherent, order; DEM output
in id order is spatially random and a random gather is several times slower)
or, with ``k``, ``scipy.spatial.cKDTree.query`` then a kernel over the (N, k)
index array.
"""
from __future__ import annotations

import time

import numba
import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from . import MethodOutput, Option, at_least, no_stage, positive
from ..numba_config import INLINE_OPTS, PARALLEL_OPTS
from ..spatial import cell_sort, mean_spacing

NAME = "lsq"
DESCRIPTION = "local least-squares fit of F to the neighbours' relative motion (Falk & Langer / OVITO atomic strain), with D2min"

#: reported to ``on_stage`` as each ends (see fem_strain.methods)
STAGES = ("neighbours", "fit")

OPTIONS = (
    Option("cutoff", None, float, "neighbour cutoff radius in metres, in the reference configuration (overrides cutoff_factor)", check=positive, allow_none=True),
    Option("cutoff_factor", 2.0, float, "neighbour cutoff as a multiple of the mean particle spacing sqrt(area / N)", check=positive),
    Option("k", None, int, "use the k nearest neighbours instead of a cutoff", check=at_least(3), allow_none=True),
    Option("min_neighbours", 3, int, "flag particles with fewer neighbours than this", check=at_least(2)),
    Option("rcond", 1e-6, float, "flag a neighbourhood as collinear when lambda_min(V) < rcond * lambda_max(V)", check=lambda v: None if 0 < v < 1 else "must be in (0, 1)"),
)


@numba.njit(**PARALLEL_OPTS)
def _gather_relative(X, x, lo, order):
    n = order.shape[0]
    P = np.empty((n, 2))
    U = np.empty((n, 2))
    for p in numba.prange(n):
        q = order[p]
        P[p, 0] = X[q, 0] - lo[0]
        P[p, 1] = X[q, 1] - lo[1]
        U[p, 0] = x[q, 0] - X[q, 0]
        U[p, 1] = x[q, 1] - X[q, 1]
    return P, U


def sorted_relative(X, x, lo, cell, ncx, ncy):
    """Cell-sort the reference points: (order, cell starts, P = X - lo, U = x - X), P and U in sorted order."""
    order, start = cell_sort(X - lo, cell, ncx, ncy)
    P, U = _gather_relative(X, x, np.asarray(lo, dtype=np.float64), order)
    return order, start, P, U


@numba.njit(**INLINE_OPTS)
def _solve(v00, v01, v11, w00, w01, w10, w11, cnt, min_nb, rcond):
    """H = W V^-1 for symmetric V; status 0 ok, 1 too few, 2 collinear."""
    if cnt < min_nb:
        return np.nan, np.nan, np.nan, np.nan, 1
    tr = v00 + v11
    det = v00 * v11 - v01 * v01
    # eigenvalues of V: lambda_max >= tr/2; lambda_min = det / lambda_max
    disc = np.sqrt(max(0.25 * (v00 - v11) ** 2 + v01 * v01, 0.0))
    lmax = 0.5 * tr + disc
    lmin = det / lmax if lmax > 0.0 else 0.0
    if not lmin > rcond * lmax:
        return np.nan, np.nan, np.nan, np.nan, 2
    inv = 1.0 / det
    i00 = v11 * inv
    i01 = -v01 * inv
    i11 = v00 * inv
    return (w00 * i00 + w01 * i01, w00 * i01 + w01 * i11,
            w10 * i00 + w11 * i01, w10 * i01 + w11 * i11, 0)


@numba.njit(**INLINE_OPTS)
def _add_pair(acc, dx, dy, du, dv):
    """The sums of V = sum D D^T and W = sum d D^T plus one neighbour (D = dx, dy; d = du, dv)."""
    v00, v01, v11, w00, w01, w10, w11 = acc
    return (v00 + dx * dx, v01 + dx * dy, v11 + dy * dy,
            w00 + du * dx, w01 + du * dy, w10 + dv * dx, w11 + dv * dy)


@numba.njit(**INLINE_OPTS)
def _solve_store(acc, cnt, min_nb, rcond, o, H, count, status):
    """Solve row ``o`` from its sums and store H, the count and the status; returns (h00, h01, h10, h11, status)."""
    h00, h01, h10, h11, st = _solve(acc[0], acc[1], acc[2], acc[3], acc[4], acc[5], acc[6], cnt, min_nb, rcond)
    H[o, 0, 0] = h00
    H[o, 0, 1] = h01
    H[o, 1, 0] = h10
    H[o, 1, 1] = h11
    count[o] = cnt
    status[o] = st
    return h00, h01, h10, h11, st


@numba.njit(**INLINE_OPTS)
def _residual2(dx, dy, du, dv, h00, h01, h10, h11):
    """|d - H D|^2 of one neighbour (the D2min term)."""
    ex = du - (h00 * dx + h01 * dy)
    ey = dv - (h10 * dx + h11 * dy)
    return ex * ex + ey * ey


@numba.njit(**PARALLEL_OPTS)
def lsq_cells(P, U, order, start, ncx, ncy, cell, reach, cutoff, min_nb, rcond, want_d2):
    """Least-squares H per point over neighbours within ``cutoff``, via a cell list.

    P: (N, 2) reference positions (>= 0, cell-sorted); U: (N, 2) displacements
    in the same order; order: (N,) sorted -> original index (outputs are
    written in the original order); start: (ncx * ncy + 1,) cell starts;
    reach: cells to search on each side. Returns H (N, 2, 2), count (N,),
    status (N,) int8 (0 ok, 1 too few neighbours, 2 collinear), d2min (N,)
    (zeros unless want_d2, NaN where status != 0), all in the original order.
    """
    n = P.shape[0]
    H = np.empty((n, 2, 2))
    count = np.zeros(n, dtype=np.int64)
    status = np.zeros(n, dtype=np.int8)
    d2 = np.zeros(n)
    rc2 = cutoff * cutoff
    for p in numba.prange(n):
        px = P[p, 0]
        py = P[p, 1]
        ux = U[p, 0]
        uy = U[p, 1]
        cx = min(int(px / cell), ncx - 1)
        cy = min(int(py / cell), ncy - 1)
        acc = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        cnt = 0
        for yy in range(max(cy - reach, 0), min(cy + reach, ncy - 1) + 1):
            for xx in range(max(cx - reach, 0), min(cx + reach, ncx - 1) + 1):
                c = yy * ncx + xx
                for q in range(start[c], start[c + 1]):
                    dx = P[q, 0] - px
                    dy = P[q, 1] - py
                    r2 = dx * dx + dy * dy
                    if r2 > rc2 or q == p:  # distance <= cutoff counts, as in OVITO
                        continue
                    acc = _add_pair(acc, dx, dy, U[q, 0] - ux, U[q, 1] - uy)
                    cnt += 1
        o = order[p]
        h00, h01, h10, h11, st = _solve_store(acc, cnt, min_nb, rcond, o, H, count, status)
        if want_d2 and st == 0:
            # residual d - F D = (du - H D) with du the relative displacement
            s = 0.0
            for yy in range(max(cy - reach, 0), min(cy + reach, ncy - 1) + 1):
                for xx in range(max(cx - reach, 0), min(cx + reach, ncx - 1) + 1):
                    c = yy * ncx + xx
                    for q in range(start[c], start[c + 1]):
                        dx = P[q, 0] - px
                        dy = P[q, 1] - py
                        if dx * dx + dy * dy > rc2 or q == p:
                            continue
                        s += _residual2(dx, dy, U[q, 0] - ux, U[q, 1] - uy, h00, h01, h10, h11)
            d2[o] = s
        elif st != 0:
            d2[o] = np.nan
    return H, count, status, d2


@numba.njit(**PARALLEL_OPTS)
def lsq_knn(P, U, nbr, min_nb, rcond, want_d2):
    """Least-squares H per point over the neighbours nbr (N, k) (entries >= N or == p are skipped).

    Same outputs as :func:`lsq_cells`.
    """
    n = P.shape[0]
    kk = nbr.shape[1]
    H = np.empty((n, 2, 2))
    count = np.zeros(n, dtype=np.int64)
    status = np.zeros(n, dtype=np.int8)
    d2 = np.zeros(n)
    for p in numba.prange(n):
        acc = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        cnt = 0
        for b in range(kk):
            q = nbr[p, b]
            if q >= n or q == p:
                continue
            acc = _add_pair(acc, P[q, 0] - P[p, 0], P[q, 1] - P[p, 1], U[q, 0] - U[p, 0], U[q, 1] - U[p, 1])
            cnt += 1
        h00, h01, h10, h11, st = _solve_store(acc, cnt, min_nb, rcond, p, H, count, status)
        if want_d2 and st == 0:
            s = 0.0
            for b in range(kk):
                q = nbr[p, b]
                if q >= n or q == p:
                    continue
                s += _residual2(P[q, 0] - P[p, 0], P[q, 1] - P[p, 1], U[q, 0] - U[p, 0], U[q, 1] - U[p, 1],
                                h00, h01, h10, h11)
            d2[p] = s
        elif st != 0:
            d2[p] = np.nan
    return H, count, status, d2


def compute(X, x, *, radius=None, fields=(), cutoff=None, cutoff_factor=2.0, k=None,
            min_neighbours=3, rcond=1e-6, on_stage=no_stage) -> MethodOutput:
    """X, x: (N, 2) paired reference/current positions (m). Returns H per particle (N, 2, 2)."""
    timings = {}
    t0 = time.perf_counter()
    n = X.shape[0]
    want_d2 = "d2min" in fields
    lo = X.min(axis=0)
    hi = X.max(axis=0)
    s = mean_spacing(X, lo, hi)
    info = {"mean_spacing": s}
    if k is None:
        rc = cutoff if cutoff is not None else cutoff_factor * s
        ext = hi - lo
        # cells of size rc, but never (many) more cells than particles
        cell = max(rc, float(np.sqrt(max(ext[0], rc) * max(ext[1], rc) / max(n, 1))))
        ncx = int(ext[0] / cell) + 1
        ncy = int(ext[1] / cell) + 1
        reach = int(np.ceil(rc / cell))
        # P >= 0 relative to the box corner (relative coordinates keep their digits for large offsets)
        order, start, Ps, Us = sorted_relative(X, x, lo, cell, ncx, ncy)
        timings["sort"] = time.perf_counter() - t0
        on_stage("neighbours")
        t0 = time.perf_counter()
        H, count, status, d2min = lsq_cells(Ps, Us, order, start, ncx, ncy, cell, reach, rc, min_neighbours,
                                            rcond, want_d2)
        timings["fit"] = time.perf_counter() - t0
        info["cutoff"] = rc
    else:
        if k >= n:
            raise InputError(f"option 'k' of method 'lsq' must be smaller than the number of particles ({n}); got {k}")
        P = X - lo
        U = x - X
        tree = cKDTree(P, balanced_tree=False, compact_nodes=False)
        _, nbr = tree.query(P, k=k + 1, workers=-1)
        timings["neighbours"] = time.perf_counter() - t0
        on_stage("neighbours")
        t0 = time.perf_counter()
        H, count, status, d2min = lsq_knn(P, U, nbr.astype(np.int64, copy=False), min_neighbours, rcond, want_d2)
        timings["fit"] = time.perf_counter() - t0
        info["k"] = k
    on_stage("fit")
    too_few = status == 1
    collinear = status == 2
    warnings = []
    if too_few.any():
        warnings.append(
            f"{int(too_few.sum())} particle(s) have fewer than {min_neighbours} neighbours within the cutoff; "
            "their fields are NaN, see flags['too_few_neighbours']"
        )
    if collinear.any():
        warnings.append(
            f"{int(collinear.sum())} particle(s) have (nearly) collinear neighbours; their fields are NaN, "
            "see flags['collinear']"
        )
    info["mean_neighbours"] = float(count.mean()) if n else 0.0
    return MethodOutput(
        H=H,
        flags={"too_few_neighbours": too_few, "collinear": collinear},
        invalid_flags=("too_few_neighbours", "collinear"),
        extra={"d2min": d2min} if want_d2 else {},
        timings=timings,
        warnings=warnings,
        info=info,
    )
