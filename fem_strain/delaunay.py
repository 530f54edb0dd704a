"""2D Delaunay triangulation: a numba port of mapbox *delaunator* with exact predicates.

Public entry point: :func:`delaunay` ``(N, 2) float64 -> (M, 3) int64`` counter-clockwise
vertex indices into the input.

Algorithm (sweep-hull, Sinclair 2010, as implemented by delaunator): a seed triangle is
grown from the point nearest the bounding-box centre; the other points are inserted in
order of distance from the seed circumcentre, so every new point lies outside the
region triangulated so far. Each point is joined to the front (found through a hash
keyed by pseudo-angle around the seed circumcentre) and the new triangles are made
Delaunay by edge flips (``_legalize``, an explicit edge stack instead of recursion).
Delaunator keeps the front convex (the point is joined to every hull edge it sees); once
the region holds the circumcentre this port keeps it only star-shaped, joining a point to
the front edge in its angular sector and filling in acute front angles (a circle sweep,
Biniaz & Dastghaibyfard 2012), which makes a fraction of the flips; see ``_sweep``. The mesh
is kept as half-edge arrays: ``tri[e]`` is the start vertex of half-edge ``e``, ``half[e]``
the opposite half-edge or -1 on the hull.

Credit and licence of the algorithm's reference implementation (this is a port of its
structure to numba, not a copy of its code):

    delaunator, https://github.com/mapbox/delaunator -- ISC License, Copyright (c) Mapbox

    Permission to use, copy, modify, and/or distribute this software for any purpose
    with or without fee is hereby granted, provided that the above copyright notice
    and this permission notice appear in all copies.

    THE SOFTWARE IS PROVIDED "AS IS" AND THE AUTHOR DISCLAIMS ALL WARRANTIES WITH
    REGARD TO THIS SOFTWARE INCLUDING ALL IMPLIED WARRANTIES OF MERCHANTABILITY AND
    FITNESS. IN NO EVENT SHALL THE AUTHOR BE LIABLE FOR ANY SPECIAL, DIRECT,
    INDIRECT, OR CONSEQUENTIAL DAMAGES OR ANY DAMAGES WHATSOEVER RESULTING FROM LOSS
    OF USE, DATA OR PROFITS, WHETHER IN AN ACTION OF CONTRACT, NEGLIGENCE OR OTHER
    TORTIOUS ACTION, ARISING OUT OF OR IN CONNECTION WITH THE USE OR PERFORMANCE OF
    THIS SOFTWARE.

Other differences from delaunator, all for robustness:

* coordinates are scaled by a power of two so that the bounding-box extent is in
  [0.5, 1). That is exact, so every predicate has exactly the sign it has on the input
  and the result does not depend on the unit (for non-power-of-two unit changes, up
  to the rounding of the input itself). The centre is not subtracted: that would round,
  and a triangle could then be counter-clockwise internally but flat or clockwise in
  the caller's coordinates; with exact predicates, conditioning is not needed;
* both predicates (``orient2d`` and ``incircle``) are exact: Shewchuk's floating-point
  error-bound filter ("Adaptive precision floating-point arithmetic and fast robust
  geometric predicates", 1997, public domain), and when the filter cannot decide, an
  exact evaluation with floating-point expansions. Delaunator v5 makes only orient2d
  robust; an inexact incircle on cocircular lattices can give non-Delaunay edges;
* exact duplicates are made adjacent in the insertion order (ties of the sort key are
  broken by x, then y) so they are always skipped; the edge stack cannot overflow.

Points that are skipped (duplicates, see :func:`delaunay`) appear in no triangle.
"""

from __future__ import annotations

import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
from numba import njit, prange

from .errors import InputError
from .numba_config import INLINE_OPTS, NUMBA_OPTS, PARALLEL_OPTS
from .spatial import empty

log = logging.getLogger(__name__)

__all__ = ["delaunay", "delaunay_by_first_vertex"]

# --------------------------------------------------------------------------------------
# Exact arithmetic (Shewchuk). All kernels need IEEE round-to-nearest and no fastmath /
# FMA contraction, which is numba's default.
# --------------------------------------------------------------------------------------

_EPS = 2.0**-53  # Shewchuk's "epsilon": half an ulp of 1.0
_SPLITTER = 134217729.0  # 2**27 + 1, splits a double into two 26-bit halves
_CCW_ERRBOUND_A = (3.0 + 16.0 * _EPS) * _EPS
_ICC_ERRBOUND_A = (10.0 + 96.0 * _EPS) * _EPS
_WORK_SIZE = 4864  # scratch doubles for the exact incircle (largest expansion: 1536)

# Near-duplicate tolerance on normalised coordinates (extent <= 1), as delaunator's
# EPSILON = 2**-52 but relative to the bounding box instead of absolute.
_DUP_EPS = 2.0**-52

# Kernel status codes.
_OK = 0
_TOO_FEW = 1  # fewer than 3 distinct points
_COLLINEAR = 2  # all distinct points collinear, or flat (see _FLAT_TOL)
_NEAR_COLLINEAR = 3  # not exactly collinear, but no triangle of finite float circumradius

# A cloud whose convex hull area is below _FLAT_TOL * extent**2 (points within about
# 1e-12 extent of a line) counts as collinear: its triangles would only be float-noise
# slivers (e.g. y = 2 x + 1 evaluated in floating point). qhull rejects these too.
_FLAT_TOL = 1e-12


@njit(**NUMBA_OPTS)
def _two_sum(a, b):
    x = a + b
    bv = x - a
    av = x - bv
    return x, (a - av) + (b - bv)


@njit(**NUMBA_OPTS)
def _two_diff(a, b):
    x = a - b
    bv = a - x
    av = x + bv
    return x, (a - av) + (bv - b)


@njit(**NUMBA_OPTS)
def _two_product(a, b):
    x = a * b
    c = _SPLITTER * a
    ahi = c - (c - a)
    alo = a - ahi
    c = _SPLITTER * b
    bhi = c - (c - b)
    blo = b - bhi
    err = x - ahi * bhi
    err = err - alo * bhi
    err = err - ahi * blo
    return x, alo * blo - err


# Expansions live in one scratch array w and are passed as (offset, length): slicing
# would create array views whose reference counting dominated the exact path's cost.
# Offsets are built from a typed base ``o = np.int64(0)``, never passed as bare integer
# constants: numba compiles a separate specialisation of a callee for every literal
# integer argument (measured: 78 compilations of these helpers instead of 6, most of
# the package's first-run compile time).


@njit(**NUMBA_OPTS)
def _diff_expansion(a, b, w, h):
    """Exact a - b as a zero-eliminated expansion at w[h:]; returns its length (1, 2)."""
    x, y = _two_diff(a, b)
    if y != 0.0:
        w[h] = y
        w[h + 1] = x
        return 2
    w[h] = x
    return 1


@njit(**NUMBA_OPTS)
def _sum_expansion(w, e, elen, f, flen, h):
    """Shewchuk's fast_expansion_sum_zeroelim: w[h:] = w[e:e+elen] + w[f:f+flen]."""
    enow = w[e]
    fnow = w[f]
    ei = 0
    fi = 0
    if (fnow > enow) == (fnow > -enow):
        q = enow
        ei += 1
        enow = w[e + ei] if ei < elen else 0.0
    else:
        q = fnow
        fi += 1
        fnow = w[f + fi] if fi < flen else 0.0
    hi = 0
    if ei < elen and fi < flen:
        if (fnow > enow) == (fnow > -enow):
            qn = enow + q
            hh = q - (qn - enow)
            ei += 1
            enow = w[e + ei] if ei < elen else 0.0
        else:
            qn = fnow + q
            hh = q - (qn - fnow)
            fi += 1
            fnow = w[f + fi] if fi < flen else 0.0
        q = qn
        if hh != 0.0:
            w[h + hi] = hh
            hi += 1
        while ei < elen and fi < flen:
            if (fnow > enow) == (fnow > -enow):
                q, hh = _two_sum(q, enow)
                ei += 1
                enow = w[e + ei] if ei < elen else 0.0
            else:
                q, hh = _two_sum(q, fnow)
                fi += 1
                fnow = w[f + fi] if fi < flen else 0.0
            if hh != 0.0:
                w[h + hi] = hh
                hi += 1
    while ei < elen:
        q, hh = _two_sum(q, enow)
        ei += 1
        enow = w[e + ei] if ei < elen else 0.0
        if hh != 0.0:
            w[h + hi] = hh
            hi += 1
    while fi < flen:
        q, hh = _two_sum(q, fnow)
        fi += 1
        fnow = w[f + fi] if fi < flen else 0.0
        if hh != 0.0:
            w[h + hi] = hh
            hi += 1
    if q != 0.0 or hi == 0:
        w[h + hi] = q
        hi += 1
    return hi


@njit(**NUMBA_OPTS)
def _scale_expansion(w, e, elen, b, h):
    """Shewchuk's scale_expansion_zeroelim: w[h:] = w[e:e+elen] * b."""
    q, hh = _two_product(w[e], b)
    hi = 0
    if hh != 0.0:
        w[h + hi] = hh
        hi += 1
    for ei in range(1, elen):
        p1, p0 = _two_product(w[e + ei], b)
        s, hh = _two_sum(q, p0)
        if hh != 0.0:
            w[h + hi] = hh
            hi += 1
        q = p1 + s
        hh = s - (q - p1)
        if hh != 0.0:
            w[h + hi] = hh
            hi += 1
    if q != 0.0 or hi == 0:
        w[h + hi] = q
        hi += 1
    return hi


@njit(**NUMBA_OPTS)
def _mul_expansion(w, e, elen, f, flen, h, t1, t2):
    """w[h:] = e * f (length <= 2 elen flen); t1, t2: scratch offsets of that size."""
    hlen = _scale_expansion(w, e, elen, w[f], h)
    for j in range(1, flen):
        tlen = _scale_expansion(w, e, elen, w[f + j], t1)
        nlen = _sum_expansion(w, h, hlen, t1, tlen, t2)
        for i in range(nlen):
            w[h + i] = w[t2 + i]
        hlen = nlen
    return hlen


@njit(**NUMBA_OPTS)
def _cross_expansion(w, ax_, axlen, ay_, aylen, bx_, bxlen, by_, bylen, h, t):
    """w[h:] = a_x * b_y - a_y * b_x for expansions of length <= 2 (result <= 16);
    t: scratch offset of 48 doubles."""
    l1 = _mul_expansion(w, ax_, axlen, by_, bylen, t, t + 16, t + 24)
    l2 = _mul_expansion(w, ay_, aylen, bx_, bxlen, t + 8, t + 16, t + 24)
    for i in range(l2):
        w[t + 8 + i] = -w[t + 8 + i]
    return _sum_expansion(w, t, l1, t + 8, l2, h)


@njit(**NUMBA_OPTS)
def _orient2d_exact(ax, ay, bx, by, cx, cy, w):
    """Exact sign-carrying value of orient2d (see _orient2d) via expansions."""
    o = np.int64(0)  # typed base offset (see the note above _diff_expansion)
    la = _diff_expansion(ax, cx, w, o)
    lb = _diff_expansion(by, cy, w, o + 2)
    lc = _diff_expansion(ay, cy, w, o + 4)
    ld = _diff_expansion(bx, cx, w, o + 6)
    n = _cross_expansion(w, o, la, o + 4, lc, o + 6, ld, o + 2, lb, o + 16, o + 40)
    return w[16 + n - 1]


@njit(**NUMBA_OPTS)
def _orient2d_exact_alloc(ax, ay, bx, by, cx, cy):
    return _orient2d_exact(ax, ay, bx, by, cx, cy, np.empty(96, np.float64))


@njit(**NUMBA_OPTS)
def _orient2d(ax, ay, bx, by, cx, cy):
    """Positive if a, b, c are counter-clockwise, negative if clockwise, 0 if collinear.

    Exact sign (Shewchuk's orient2d: error-bound filter, exact fallback).
    """
    detleft = (ax - cx) * (by - cy)
    detright = (ay - cy) * (bx - cx)
    det = detleft - detright
    # One comparison instead of Shewchuk's branches on the signs of detleft and detright,
    # which are random in the sweep and mispredicted: the same value in every case (where
    # their signs differ or detleft is 0, |det| is exactly |detleft| + |detright|, so the
    # bound always passes, as Shewchuk returns det there unfiltered). Measured with the same
    # change in _incircle: the sweep of a 5e5-point half 0.87x, its check 0.88-0.89x, the
    # triangles bit-identical (session 11, docs/measurements/fem_speed.md).
    if abs(det) >= _CCW_ERRBOUND_A * (abs(detleft) + abs(detright)):
        return det
    # The exact path allocates its own scratch: with no array argument in the call, the
    # hot callers stay lean (measured: passing a scratch array made the sweep ~25 % slower)
    return _orient2d_exact_alloc(ax, ay, bx, by, cx, cy)


@njit(**NUMBA_OPTS)
def _incircle_exact(ax, ay, bx, by, cx, cy, dx, dy, w):
    """Exact sign-carrying value of incircle (see _incircle) via expansions."""
    o = np.int64(0)  # typed base offset (see the note above _diff_expansion)
    # differences at 0..11 (2 slots each)
    l_adx = _diff_expansion(ax, dx, w, o)
    l_ady = _diff_expansion(ay, dy, w, o + 2)
    l_bdx = _diff_expansion(bx, dx, w, o + 4)
    l_bdy = _diff_expansion(by, dy, w, o + 6)
    l_cdx = _diff_expansion(cx, dx, w, o + 8)
    l_cdy = _diff_expansion(cy, dy, w, o + 10)
    T1 = o + 16  # 8
    T2 = o + 24  # 8
    S1 = o + 144  # 32
    S2 = o + 176  # 512
    # lifts |p - d|^2 at 48, 64, 80 (<= 16 terms each)
    n1 = _mul_expansion(w, o, l_adx, o, l_adx, T1, S1, S2)
    n2 = _mul_expansion(w, o + 2, l_ady, o + 2, l_ady, T2, S1, S2)
    l_al = _sum_expansion(w, T1, n1, T2, n2, o + 48)
    n1 = _mul_expansion(w, o + 4, l_bdx, o + 4, l_bdx, T1, S1, S2)
    n2 = _mul_expansion(w, o + 6, l_bdy, o + 6, l_bdy, T2, S1, S2)
    l_bl = _sum_expansion(w, T1, n1, T2, n2, o + 64)
    n1 = _mul_expansion(w, o + 8, l_cdx, o + 8, l_cdx, T1, S1, S2)
    n2 = _mul_expansion(w, o + 10, l_cdy, o + 10, l_cdy, T2, S1, S2)
    l_cl = _sum_expansion(w, T1, n1, T2, n2, o + 80)
    # 2x2 minors at 96, 112, 128 (<= 16 terms each); scratch 2224.. (48)
    l_bc = _cross_expansion(w, o + 4, l_bdx, o + 6, l_bdy, o + 8, l_cdx, o + 10, l_cdy, o + 96, o + 2224)
    l_ca = _cross_expansion(w, o + 8, l_cdx, o + 10, l_cdy, o, l_adx, o + 2, l_ady, o + 112, o + 2224)
    l_ab = _cross_expansion(w, o, l_adx, o + 2, l_ady, o + 4, l_bdx, o + 6, l_bdy, o + 128, o + 2224)
    # det = alift*bc + blift*ca + clift*ab: <= 512 terms each (688, 1200, 1712), 1536 in all
    la = _mul_expansion(w, o + 48, l_al, o + 96, l_bc, o + 688, S1, S2)
    lb = _mul_expansion(w, o + 64, l_bl, o + 112, l_ca, o + 1200, S1, S2)
    lc = _mul_expansion(w, o + 80, l_cl, o + 128, l_ab, o + 1712, S1, S2)
    ls = _sum_expansion(w, o + 688, la, o + 1200, lb, o + 2272)  # <= 1024
    ld = _sum_expansion(w, o + 2272, ls, o + 1712, lc, o + 3296)  # <= 1536, ends at 4832
    return w[3296 + ld - 1]


@njit(**NUMBA_OPTS)
def _incircle_exact_alloc(ax, ay, bx, by, cx, cy, dx, dy):
    return _incircle_exact(ax, ay, bx, by, cx, cy, dx, dy, np.empty(_WORK_SIZE, np.float64))


@njit(**NUMBA_OPTS)
def _incircle(ax, ay, bx, by, cx, cy, dx, dy):
    """Positive if d is inside the circle through a, b, c when a, b, c are
    counter-clockwise (negative if they are clockwise), 0 if cocircular.

    Exact sign (Shewchuk's incircle: error-bound filter, exact fallback).
    """
    adx = ax - dx
    bdx = bx - dx
    cdx = cx - dx
    ady = ay - dy
    bdy = by - dy
    cdy = cy - dy
    bdxcdy = bdx * cdy
    cdxbdy = cdx * bdy
    alift = adx * adx + ady * ady
    cdxady = cdx * ady
    adxcdy = adx * cdy
    blift = bdx * bdx + bdy * bdy
    adxbdy = adx * bdy
    bdxady = bdx * ady
    clift = cdx * cdx + cdy * cdy
    det = alift * (bdxcdy - cdxbdy) + blift * (cdxady - adxcdy) + clift * (adxbdy - bdxady)
    permanent = (
        (abs(bdxcdy) + abs(cdxbdy)) * alift
        + (abs(cdxady) + abs(adxcdy)) * blift
        + (abs(adxbdy) + abs(bdxady)) * clift
    )
    # |det| > bound, not "det > bound or -det > bound": the short-circuit "or" is a branch on
    # the sign of det, random in the flips and the checks (see _orient2d)
    if abs(det) > _ICC_ERRBOUND_A * permanent:
        return det
    return _incircle_exact_alloc(ax, ay, bx, by, cx, cy, dx, dy)


# --------------------------------------------------------------------------------------
# Sweep-hull kernels (delaunator)
# --------------------------------------------------------------------------------------


@njit(**NUMBA_OPTS)
def _normalise(pts):
    """Scale (N, 2) points by a power of two so that the bounding-box extent lies in
    [0.5, 1). No translation: a power-of-two scale is exact, so every predicate on the
    scaled points has exactly the sign it has on the input, and the result is the same
    whatever the unit. Returns (x, y, cx, cy, tol): scaled coordinates, the scaled bbox
    centre, and the near-duplicate tolerance (0.0 if all points coincide)."""
    n = pts.shape[0]
    return _normalise_into(pts, np.empty(n, np.float64), np.empty(n, np.float64))


@njit(**NUMBA_OPTS)
def _normalise_into(pts, x, y):
    """:func:`_normalise` into the (N,) arrays x, y (the two-core path's, from :func:`fem_strain.spatial.empty`)."""
    n = pts.shape[0]
    minx = np.inf
    miny = np.inf
    maxx = -np.inf
    maxy = -np.inf
    for i in range(n):
        px = pts[i, 0]
        py = pts[i, 1]
        if px < minx:
            minx = px
        if px > maxx:
            maxx = px
        if py < miny:
            miny = py
        if py > maxy:
            maxy = py
    if n == 0:
        return x, y, 0.0, 0.0, 0.0
    # halves first: neither the centre nor the extent can overflow
    ext_half = max(0.5 * maxx - 0.5 * minx, 0.5 * maxy - 0.5 * miny)
    if ext_half == 0.0:
        for i in range(n):
            x[i] = pts[i, 0]
            y[i] = pts[i, 1]
        return x, y, x[0], y[0], 0.0
    m, e = math.frexp(ext_half)  # ext = 2 ext_half = m * 2**(e + 1), 0.5 <= m < 1
    e += 1
    maxabs = max(max(abs(minx), abs(maxx)), max(abs(miny), abs(maxy)))
    m, e_abs = math.frexp(maxabs)
    # keep far-offset clouds finite: |scaled coordinate| <= 2**1000
    e = max(e, e_abs - 1000)
    scale = math.ldexp(1.0, -e)
    for i in range(n):
        x[i] = pts[i, 0] * scale
        y[i] = pts[i, 1] * scale
    cx = (0.5 * minx + 0.5 * maxx) * scale
    cy = (0.5 * miny + 0.5 * maxy) * scale
    tol = _DUP_EPS * (2.0 * ext_half * scale)
    return x, y, cx, cy, tol


@njit(**NUMBA_OPTS)
def _circumradius2(ax, ay, bx, by, cx, cy):
    dx = bx - ax
    dy = by - ay
    ex = cx - ax
    ey = cy - ay
    bl = dx * dx + dy * dy
    cl = ex * ex + ey * ey
    d = dx * ey - dy * ex
    if bl == 0.0 or cl == 0.0 or d == 0.0:
        return np.inf
    x = (ey * bl - dy * cl) * 0.5 / d
    y = (dx * cl - ex * bl) * 0.5 / d
    r = x * x + y * y
    if not math.isfinite(r):
        return np.inf
    return r


@njit(**NUMBA_OPTS)
def _circumcenter(ax, ay, bx, by, cx, cy):
    dx = bx - ax
    dy = by - ay
    ex = cx - ax
    ey = cy - ay
    bl = dx * dx + dy * dy
    cl = ex * ex + ey * ey
    d = dx * ey - dy * ex
    x = ax + (ey * bl - dy * cl) * 0.5 / d
    y = ay + (dx * cl - ex * bl) * 0.5 / d
    return x, y


@njit(**NUMBA_OPTS)
def _pseudo_angle(dx, dy):
    """Monotone in the angle of (dx, dy), in [0, 1]; no trigonometry."""
    s = abs(dx) + abs(dy)
    if s == 0.0:
        return 0.0
    p = dx / s
    if dy > 0.0:
        return (3.0 - p) * 0.25
    return (1.0 + p) * 0.25


@njit(**NUMBA_OPTS)
def _hash_key(x, y, cx, cy, hash_size):
    k = int(_pseudo_angle(x - cx, y - cy) * hash_size)
    if k >= hash_size:
        k -= hash_size
    return k


@njit(**NUMBA_OPTS)
def _seed(x, y, cx, cy):
    """Seed triangle (i0, i1, i2) as delaunator picks it: i0 nearest the bbox centre
    (cx, cy), i1 nearest i0, i2 the point of smallest
    circumcircle with them whose exact orientation is non-zero. Returns (i0, i1, i2, code)."""
    n = x.shape[0]
    i0 = -1
    best = np.inf
    for i in range(n):
        d = (x[i] - cx) * (x[i] - cx) + (y[i] - cy) * (y[i] - cy)
        if d < best:
            best = d
            i0 = i
    i1 = -1
    best = np.inf
    for i in range(n):
        dx = x[i] - x[i0]
        dy = y[i] - y[i0]
        d = dx * dx + dy * dy
        if d < best and d > 0.0:
            best = d
            i1 = i
    if i1 < 0:
        return i0, i1, -1, _TOO_FEW
    i2 = -1
    best = np.inf
    for i in range(n):
        r = _circumradius2(x[i0], y[i0], x[i1], y[i1], x[i], y[i])
        if r < best:
            if _orient2d(x[i0], y[i0], x[i1], y[i1], x[i], y[i]) != 0.0:
                best = r
                i2 = i
    if i2 < 0:
        # Either exactly collinear, or so nearly that every float circumradius overflows.
        for i in range(n):
            if _orient2d(x[i0], y[i0], x[i1], y[i1], x[i], y[i]) != 0.0:
                return i0, i1, -1, _NEAR_COLLINEAR
        return i0, i1, -1, _COLLINEAR
    return i0, i1, i2, _OK


@njit(**NUMBA_OPTS)
def _argsort_nonneg(keys):
    """Stable argsort (int32) of non-negative float64 keys: LSD radix sort on the bit
    patterns (monotone for non-negative doubles), 11-bit digits, constant digits
    skipped. About 2.5x faster than np.argsort at 1e6 keys. Returns (order, the keys'
    bit patterns (uint64) in that order)."""
    n = keys.shape[0]
    k = keys.view(np.uint64).copy()
    tk = np.empty_like(k)
    idx = np.arange(n).astype(np.int32)
    ti = np.empty_like(idx)
    count = np.empty(2049, np.int64)
    for p in range(6):
        shift = 11 * p
        count[:] = 0
        for i in range(n):
            count[((k[i] >> shift) & 2047) + 1] += 1
        trivial = False
        for d in range(1, 2049):
            if count[d] == n:
                trivial = True
                break
        if trivial:
            continue
        for d in range(1, 2049):
            count[d] += count[d - 1]
        for i in range(n):
            d = (k[i] >> shift) & 2047
            pos = count[d]
            count[d] = pos + 1
            tk[pos] = k[i]
            ti[pos] = idx[i]
        k, tk = tk, k
        idx, ti = ti, idx
    return idx, k


@njit(**NUMBA_OPTS)
def _sort_order(x, y, cx, cy):
    """Insertion order: by squared distance from (cx, cy), ties by x then y, so exact
    duplicates are adjacent. Returns int32 permutation."""
    n = x.shape[0]
    dist = np.empty(n, np.float64)
    for i in range(n):
        dx = x[i] - cx
        dy = y[i] - cy
        dist[i] = dx * dx + dy * dy
    ids, sorted_bits = _argsort_nonneg(dist)
    # break ties (rare except on lattices): sort each run of equal keys by (x, y); the runs are
    # found on the sorted bit patterns (equal bits <=> equal distances, all >= +0.0), read in
    # sequence, not through ids at random
    k = 0
    while k < n:
        j = k + 1
        dk = sorted_bits[k]
        while j < n and sorted_bits[j] == dk:
            j += 1
        m = j - k
        if m > 1:
            run = ids[k:j].copy()  # in input order (stable sort): copies keep it
            ry = np.empty(m, np.float64)
            for i in range(m):
                ry[i] = y[run[i]]
            o1 = np.argsort(ry, kind="mergesort")
            rx = np.empty(m, np.float64)
            for i in range(m):
                rx[i] = x[run[o1[i]]]
            o2 = np.argsort(rx, kind="mergesort")
            for i in range(m):
                ids[k + i] = run[o1[o2[i]]]
        k = j
    return ids


# inlined into the sweep: called with every mix of int32 / int64 / literal -1 arguments,
# as separate functions they were compiled in 12 specialisations
@njit(**INLINE_OPTS)
def _link(half, a, b):
    half[a] = b
    if b != -1:
        half[b] = a


@njit(**INLINE_OPTS)
def _add_triangle(tri, half, t, i0, i1, i2, a, b, c):
    tri[t] = i0
    tri[t + 1] = i1
    tri[t + 2] = i2
    _link(half, t, a)
    _link(half, t + 1, b)
    _link(half, t + 2, c)


@njit(**NUMBA_OPTS)
def _legalize(a, tri, half, x, y, hull_tri, hull_prev, hull_start, stack):
    """Flip half-edge a (and, through the stack, the edges it exposes) until the
    triangles around it are Delaunay. Returns the half-edge on the hull side of the last
    triangle examined (delaunator's ``ar``)."""
    i = 0
    ar = 0
    while True:
        b = half[a]
        a0 = a - a % 3
        ar = a0 + (a + 2) % 3
        if b == -1:  # convex hull edge
            if i == 0:
                break
            i -= 1
            a = stack[i]
            continue
        b0 = b - b % 3
        al = a0 + (a + 1) % 3
        bl = b0 + (b + 2) % 3
        p0 = tri[ar]
        pr = tri[a]
        pl = tri[al]
        p1 = tri[bl]
        # triangles are clockwise here: p1 strictly inside circle(p0, pr, pl) <=> < 0
        if _incircle(x[p0], y[p0], x[pr], y[pr], x[pl], y[pl], x[p1], y[p1]) < 0.0:
            tri[a] = p1
            tri[b] = p0
            hbl = half[bl]
            if hbl == -1:
                # edge swapped on the other side of the hull (rare): fix hull_tri. The
                # hull half-edge bl starts at its hull vertex tri[bl] (invariant
                # tri[hull_tri[v]] == v), so look there first; delaunator walks the
                # whole hull, which is quadratic on all-hull inputs (points on a circle)
                e = tri[bl]
                if hull_tri[e] == bl:
                    hull_tri[e] = a
                    e = -1
                else:
                    e = hull_start
                while e != -1:
                    if hull_tri[e] == bl:
                        hull_tri[e] = a
                        break
                    e = hull_prev[e]
                    if e == hull_start:
                        break
            _link(half, a, hbl)
            _link(half, b, half[ar])
            _link(half, ar, bl)
            br = b0 + (b + 1) % 3
            # every flip adds an edge at the new point, so depth <= n < len(stack)
            if i < stack.shape[0]:
                stack[i] = br
                i += 1
        else:
            if i == 0:
                break
            i -= 1
            a = stack[i]
    return ar


@njit(**NUMBA_OPTS)
def _push(stack, top, e):
    if top == stack.shape[0]:
        grown = np.empty(2 * stack.shape[0], np.int32)
        grown[:top] = stack[:top]
        stack = grown
    stack[top] = e
    return stack, top + 1


@njit(**NUMBA_OPTS)
def _link_recorded(half, a, b, touched, n_touched):
    """_link(half, a, b), first recording the triangles of a, b and of their partners before
    the link (the stitch initialises a new triangle's half-edges to -1 before linking): so a
    half-edge whose partner changed, or that still points at a half-edge that was relinked,
    always lies in a recorded triangle."""
    touched, n_touched = _push(touched, n_touched, a // 3)
    old = half[a]
    if old >= 0:
        touched, n_touched = _push(touched, n_touched, old // 3)
    if b >= 0:
        touched, n_touched = _push(touched, n_touched, b // 3)
        old = half[b]
        if old >= 0:
            touched, n_touched = _push(touched, n_touched, old // 3)
    _link(half, a, b)
    return touched, n_touched


@njit(**NUMBA_OPTS)
def _lawson(stack, top, tri, half, x, y, hull_tri, max_flips, touched, n_touched):
    """Lawson flips from the half-edges stack[:top], any edges: each is flipped if the far
    vertex of its partner lies strictly inside its triangle's circumcircle (exact incircle),
    and the four outer edges of every flipped quadrilateral are pushed, so when the stack is
    empty every edge that was pushed, or changed, is locally Delaunay. The one flip loop of
    both the sweep (its filled-in triangles) and the two-core stitch:

    * hull_tri: if not empty (the sweep's), kept right (tri[hull_tri[v]] == v for every
      hull vertex v): a flip moves a hull edge from bl to a or from ar to b; the stitch
      passes an empty array (it builds the union's hull from the parts' rings);
    * max_flips: at most this many flips (negative: no budget); past it the loop stops
      and the flip count is returned as -1 (the stitch then falls back to the serial sweep);
    * touched: if not empty, every link a flip writes goes through :func:`_link_recorded`,
      which records the triangles it changes in touched[:n_touched] (grown as needed): what
      the seam check reads. The sweep passes an empty array and links directly.

    Returns (stack, touched, n_touched, flips): the stack and touched grown if they had to be."""
    keep_hull = hull_tri.shape[0] > 0
    record = touched.shape[0] > 0
    flips = 0
    while top > 0:
        top -= 1
        a = stack[top]
        b = half[a]
        if b == -1:
            continue
        a0 = a - a % 3
        b0 = b - b % 3
        al = a0 + (a + 1) % 3
        ar = a0 + (a + 2) % 3
        bl = b0 + (b + 2) % 3
        br = b0 + (b + 1) % 3
        p0 = tri[ar]
        pr = tri[a]
        pl = tri[al]
        p1 = tri[bl]
        # triangles are clockwise: p1 strictly inside circle(p0, pr, pl) <=> < 0
        if _incircle(x[p0], y[p0], x[pr], y[pr], x[pl], y[pl], x[p1], y[p1]) < 0.0:
            flips += 1
            if max_flips >= 0 and flips > max_flips:
                return stack, touched, n_touched, -1
            tri[a] = p1
            tri[b] = p0
            hbl = half[bl]
            har = half[ar]
            if keep_hull:
                if hbl == -1:
                    hull_tri[p1] = a
                if har == -1:
                    hull_tri[p0] = b
            if record:
                touched, n_touched = _link_recorded(half, a, hbl, touched, n_touched)
                touched, n_touched = _link_recorded(half, b, har, touched, n_touched)
                touched, n_touched = _link_recorded(half, ar, bl, touched, n_touched)
            else:
                _link(half, a, hbl)
                _link(half, b, har)
                _link(half, ar, bl)
            stack, top = _push(stack, top, a)
            stack, top = _push(stack, top, al)
            stack, top = _push(stack, top, b)
            stack, top = _push(stack, top, br)
    return stack, touched, n_touched, flips


@njit(**NUMBA_OPTS)
def _centre_inside(hull_next, start, x, y, cx, cy):
    """True if (cx, cy) lies strictly inside the clockwise hull ring from start (exact)."""
    e = start
    while True:
        q = hull_next[e]
        if not (_orient2d(x[e], y[e], x[q], y[q], cx, cy) < 0.0):
            return False
        e = q
        if e == start:
            return True


@njit(**NUMBA_OPTS)
def _sweep(x, y, s0, s1, s2, ccx, ccy, dup_tol, tri, half):
    """Sweep triangulation of x, y (already in insertion order; s0, s1, s2 the seed,
    clockwise) into tri, half (int32, room for 3 max(2 N - 5, 1) half-edges: the caller
    provides them, so the two-core path sweeps straight into its joined arrays). Returns
    (tri, half, hull, status): views of tri/half of length 3 T (clockwise triangles), hull
    int32 vertex ring (convex), status int8 per point (0 inserted, 1 skipped as a
    near-duplicate of the previous point, 2 skipped because it lies inside or on the
    triangulated region already: only near-duplicates do).

    Two phases. Until the triangulated region contains the insertion centre (ccx, ccy), the
    front is the convex hull, as in delaunator: each point is joined to every hull edge it
    sees. From then on (usually after 16-64 points) the front is a star-shaped polygon
    around the centre, not the convex hull (the circle sweep of Biniaz & Dastghaibyfard,
    "A faster circle-sweep Delaunay triangulation algorithm", Adv. Eng. Softw. 43 (2012)):
    each point, no closer to the centre than any earlier one, is joined to the front edge
    whose sector (between the rays from the centre through its ends) holds it, and a
    neighbouring front vertex is filled in only while the angle there is below pi/2.
    Joining a point to every visible hull edge makes long sliver triangles (the hull of a
    disk of points has edges of ~(12 r)^(1/3) spacings at radius r) that later points flip
    away: on 5e5-point halves of the benchmark clouds 5.5 flips and 13 incircle tests per
    point, against 0.14-0.31 flips and 3.3-3.7 tests here (the sweep 0.54-0.83x the time). Edges of the first
    triangle of a point are made Delaunay by delaunator's flips from the point; the two
    inner edges of a filled-in triangle by general Lawson flips (:func:`_lawson`); at the
    end the front is closed to the convex hull the same way. The result is the Delaunay
    triangulation (every edge locally Delaunay, exact incircle) as before: the same
    triangles in general position."""
    n = x.shape[0]
    hull_prev = np.empty(n, np.int32)
    hull_next = np.empty(n, np.int32)
    hull_tri = np.full(n, -1, np.int32)
    hash_size = max(int(math.ceil(math.sqrt(n))), 1)
    hull_hash = np.full(hash_size, -1, np.int32)
    stack = np.empty(n + 16, np.int32)
    gstack = np.empty(64, np.int32)
    no_record = np.empty(0, np.int32)  # _lawson: the sweep records no touched triangles
    status = np.zeros(n, np.int8)

    hull_start = s0
    hull_size = 3
    hull_next[s0] = s1
    hull_prev[s2] = s1
    hull_next[s1] = s2
    hull_prev[s0] = s2
    hull_next[s2] = s0
    hull_prev[s1] = s0
    hull_tri[s0] = 0
    hull_tri[s1] = 1
    hull_tri[s2] = 2
    hull_hash[_hash_key(x[s0], y[s0], ccx, ccy, hash_size)] = s0
    hull_hash[_hash_key(x[s1], y[s1], ccx, ccy, hash_size)] = s1
    hull_hash[_hash_key(x[s2], y[s2], ccx, ccy, hash_size)] = s2

    _add_triangle(tri, half, 0, s0, s1, s2, -1, -1, -1)
    nt = 3
    radial = False  # the second phase (see above)
    n_inserted = 0

    xp = x[s0]
    yp = y[s0]
    for k in range(n):
        px = x[k]
        py = y[k]
        if k == s0 or k == s1 or k == s2:
            xp = px
            yp = py
            continue
        # (near-)duplicate of the last inserted point: exact duplicates are adjacent in
        # the insertion order, and the seed points come first among their copies
        if abs(px - xp) <= dup_tol and abs(py - yp) <= dup_tol:
            status[k] = 1
            continue
        # the radial phase needs the centre strictly inside the region: an O(hull) test, at
        # 16, 32, 64, ... points (usually passed at 16-64). Not every 16 points: where the centre
        # never gets inside (all points on an arc through the seed's circle) that would be
        # quadratic; doubling keeps it O(hull log N)
        if not radial and n_inserted >= 16 and (n_inserted & (n_inserted - 1)) == 0:
            radial = _centre_inside(hull_next, hull_start, x, y, ccx, ccy)
        n_inserted += 1

        # a front vertex near the point's angle, from its hash bucket
        key = _hash_key(px, py, ccx, ccy, hash_size)
        start = 0
        for j in range(hash_size):
            kk = key + j
            if kk >= hash_size:
                kk -= hash_size
            start = hull_hash[kk]
            if start != -1 and start != hull_next[start]:
                break
        if radial:
            # the front edge e -> q (clockwise) whose sector holds the point: not clockwise of
            # the ray through e, strictly counter-clockwise of the ray through q
            e = start
            steps = 0
            while True:
                q = hull_next[e]
                if not (_orient2d(ccx, ccy, x[q], y[q], px, py) > 0.0):
                    e = q
                elif _orient2d(ccx, ccy, x[e], y[e], px, py) > 0.0:
                    e = hull_prev[e]
                else:
                    break
                steps += 1
                if steps > hull_size + 2:
                    e = -1
                    break
            # no closer to the centre than e and q, the point lies beyond the edge unless it
            # (nearly) coincides with one of them
            if e != -1:
                q = hull_next[e]
                if not (_orient2d(px, py, x[e], y[e], x[q], y[q]) > 0.0):
                    e = -1
            start = e
        else:
            # a visible hull edge
            start = hull_prev[start]
            e = start
            while True:
                q = hull_next[e]
                # visible <=> the point is left of e -> q (the hull is clockwise)
                if _orient2d(px, py, x[e], y[e], x[q], y[q]) > 0.0:
                    break
                e = q
                if e == start:
                    e = -1
                    break
        if e == -1:
            status[k] = 2
            continue

        # first triangle from the point, then flip to Delaunay
        t = nt
        _add_triangle(tri, half, t, e, k, hull_next[e], -1, -1, hull_tri[e])
        nt += 3
        hull_tri[k] = _legalize(t + 2, tri, half, x, y, hull_tri, hull_prev, hull_start, stack)
        hull_tri[e] = t
        hull_size += 1

        # walk forward through the front: fill in each vertex the point sees (the convex
        # phase), or while the angle there is acute (the radial phase)
        nn = hull_next[e]
        while True:
            q = hull_next[nn]
            if not (_orient2d(px, py, x[nn], y[nn], x[q], y[q]) > 0.0):
                break
            t = nt
            if radial:
                if (px - x[nn]) * (x[q] - x[nn]) + (py - y[nn]) * (y[q] - y[nn]) <= 0.0:
                    break
                # the new edge k -> q must stay clockwise around the centre (star shape)
                if not (_orient2d(ccx, ccy, px, py, x[q], y[q]) < 0.0):
                    break
                _add_triangle(tri, half, t, nn, k, q, hull_tri[k], -1, hull_tri[nn])
                # on a front that is not convex, the edge k - nn is not Delaunay by
                # construction: both inner edges go to general flips
                hull_tri[k] = t + 1
                gstack[0] = t + 2
                gstack[1] = t
                gstack, _, _, _ = _lawson(gstack, 2, tri, half, x, y, hull_tri, -1, no_record, 0)
            else:
                _add_triangle(tri, half, t, nn, k, q, hull_tri[k], -1, hull_tri[nn])
                hull_tri[k] = _legalize(t + 2, tri, half, x, y, hull_tri, hull_prev, hull_start, stack)
            nt += 3
            hull_next[nn] = nn  # mark as removed
            hull_size -= 1
            nn = q

        # walk backward from the other side (the convex phase: only if the visible edge was
        # the first one tried)
        if radial or e == start:
            while True:
                q = hull_prev[e]
                if not (_orient2d(px, py, x[q], y[q], x[e], y[e]) > 0.0):
                    break
                t = nt
                if radial:
                    if (px - x[e]) * (x[q] - x[e]) + (py - y[e]) * (y[q] - y[e]) <= 0.0:
                        break
                    if not (_orient2d(ccx, ccy, x[q], y[q], px, py) < 0.0):
                        break
                    _add_triangle(tri, half, t, q, k, e, -1, hull_tri[e], hull_tri[q])
                    hull_tri[q] = t
                    gstack[0] = t + 2
                    gstack[1] = t + 1
                    gstack, _, _, _ = _lawson(gstack, 2, tri, half, x, y, hull_tri, -1, no_record, 0)
                else:
                    _add_triangle(tri, half, t, q, k, e, -1, hull_tri[e], hull_tri[q])
                    _legalize(t + 2, tri, half, x, y, hull_tri, hull_prev, hull_start, stack)
                    hull_tri[q] = t
                nt += 3
                hull_next[e] = e
                hull_size -= 1
                e = q

        xp = px
        yp = py
        hull_start = e
        hull_prev[k] = e
        hull_next[e] = k
        hull_prev[nn] = k
        hull_next[k] = nn
        hull_hash[_hash_key(px, py, ccx, ccy, hash_size)] = k
        hull_hash[_hash_key(x[e], y[e], ccx, ccy, hash_size)] = e

    if radial:
        # close the front to the convex hull: fill in every reflex vertex v (u -> v -> w with
        # u seeing v -> w), stepping back after each fill, until a whole turn fills nothing
        u = hull_start
        run = 0
        while run <= hull_size and hull_size > 3:
            v = hull_next[u]
            w = hull_next[v]
            if (_orient2d(x[u], y[u], x[v], y[v], x[w], y[w]) > 0.0
                    and _orient2d(ccx, ccy, x[u], y[u], x[w], y[w]) < 0.0):
                t = nt
                _add_triangle(tri, half, t, v, u, w, hull_tri[u], -1, hull_tri[v])
                nt += 3
                hull_tri[u] = t + 1
                gstack[0] = t + 2
                gstack[1] = t
                gstack, _, _, _ = _lawson(gstack, 2, tri, half, x, y, hull_tri, -1, no_record, 0)
                hull_next[u] = w
                hull_prev[w] = u
                hull_next[v] = v
                hull_size -= 1
                if v == hull_start:
                    hull_start = u
                u = hull_prev[u]  # u's own turn changed
                run = 0
            else:
                u = v
                run += 1

    hull = np.empty(hull_size, np.int32)
    e = hull_start
    for i in range(hull_size):
        hull[i] = e
        e = hull_next[e]
    return tri[:nt], half[:nt], hull, status


@njit(**NUMBA_OPTS)
def _sweep_cloud(x0, y0, bcx, bcy, tol, x, y, tri, half):
    """Seed, insertion order and sweep of normalised points x0, y0 (bbox centre bcx, bcy,
    near-duplicate tolerance tol > 0). x, y (N,) receive the coordinates in insertion
    order, tri, half the half-edges (see _sweep). Returns (code, ids, tri, half, hull,
    status_k, x, y): ids the insertion order (int32 indices into x0), tri/half/hull/status_k
    the sweep's arrays in insertion-order indices (see _sweep). On a code other than _OK
    the arrays are empty."""
    e32 = np.empty(0, np.int32)
    e64 = np.empty(0, np.float64)
    i0, i1, i2, code = _seed(x0, y0, bcx, bcy)
    if code != _OK:
        return code, e32, e32, e32, e32, np.empty(0, np.int8), e64, e64
    # clockwise seed, as delaunator
    if _orient2d(x0[i0], y0[i0], x0[i1], y0[i1], x0[i2], y0[i2]) > 0.0:
        i1, i2 = i2, i1
    ccx, ccy = _circumcenter(x0[i0], y0[i0], x0[i1], y0[i1], x0[i2], y0[i2])
    ids = _sort_order(x0, y0, ccx, ccy)
    n = x0.shape[0]
    # reorder coordinates into insertion order: the sweep then reads memory mostly in
    # sequence instead of at random
    # typed, not the literal -1: a literal here made numba compile the whole sweep twice
    s0 = np.int64(-1)
    s1 = np.int64(-1)
    s2 = np.int64(-1)
    for k in range(n):
        j = ids[k]
        x[k] = x0[j]
        y[k] = y0[j]
        if j == i0:
            s0 = k
        elif j == i1:
            s1 = k
        elif j == i2:
            s2 = k
    tri, half, hull, status_k = _sweep(x, y, s0, s1, s2, ccx, ccy, tol, tri, half)
    return _OK, ids, tri, half, hull, status_k, x, y


@njit(**NUMBA_OPTS)
def _is_flat(hull, x, y, tol):
    """True if the clockwise hull ring encloses less than _FLAT_TOL * extent**2 (extent
    recovered from the near-duplicate tolerance): a cloud collinear up to round-off."""
    nh = hull.shape[0]
    ox = x[hull[0]]
    oy = y[hull[0]]
    area2 = 0.0
    for i in range(nh):
        a = hull[i]
        b = hull[(i + 1) % nh]
        area2 += (x[b] - ox) * (y[a] - oy) - (x[a] - ox) * (y[b] - oy)
    ext = tol / _DUP_EPS
    return area2 <= 2.0 * _FLAT_TOL * ext * ext


@njit(**NUMBA_OPTS)
def _triangulate(pts):
    """Whole serial numba path. pts: (N, 2) float64, finite.

    Returns (ids, code, tri, half, hull, status, x, y): ids the insertion order (int32
    indices into pts; the output kernels map tri's vertices through it); code (see _OK...);
    tri, half, hull, x, y the sweep's internal (insertion order) arrays for the sanity
    check and the output, status indexed by input point. On a code other than _OK the
    arrays are empty.
    """
    n = pts.shape[0]
    x0, y0, bcx, bcy, tol = _normalise(pts)
    e32 = np.empty(0, np.int32)
    st = np.zeros(n, np.int8)
    if n < 3 or not tol > 0.0:
        return e32, _TOO_FEW, e32, e32, e32, st, x0, y0
    m = 3 * max(2 * n - 5, 1)
    code, ids, tri, half, hull, status_k, x, y = _sweep_cloud(
        x0, y0, bcx, bcy, tol, np.empty(n, np.float64), np.empty(n, np.float64), np.empty(m, np.int32),
        np.empty(m, np.int32),
    )
    if code != _OK:
        return e32, code, e32, e32, e32, st, x0, y0
    if _is_flat(hull, x, y, tol):
        return e32, _COLLINEAR, e32, e32, e32, st, x0, y0
    for k in range(n):
        st[ids[k]] = status_k[k]
    return ids, _OK, tri, half, hull, st, x, y


@njit(**INLINE_OPTS)
def _not_locally_delaunay(tri, x, y, e, h):
    """1 if the edge of half-edges e, h (paired) is not locally Delaunay, else 0: the far vertex
    of h strictly inside the circumcircle of e's clockwise triangle (exact incircle), the test
    the flips make (:func:`_lawson`); cocircular (0) passes. The checks' one edge test."""
    p0 = tri[e - e % 3 + (e + 2) % 3]
    pr = tri[e]
    pl = tri[e - e % 3 + (e + 1) % 3]
    p1 = tri[h - h % 3 + (h + 2) % 3]
    return 1 if _incircle(x[p0], y[p0], x[pr], y[pr], x[pl], y[pl], x[p1], y[p1]) < 0.0 else 0


def _check_body(tri, half, hull, x, y, n_inserted):
    """Sanity check of a sweep result (internal arrays). Returns 0 if valid, else a code
    naming the first failed test (in the order below). Valid means: every triangle clockwise with an exact
    non-zero orientation; half-edges paired consistently; the unpaired half-edges are the
    hull ring, which is convex; every inserted point is a vertex; Euler's count
    T = 2 V - 2 - h holds; the triangle areas add up to the hull area (so far: a
    triangulation of the inserted points); and every interior edge is locally Delaunay
    (code 10: the far vertex of one of its triangles strictly inside the other's
    circumcircle, exact incircle, tested once per edge in the pairing pass). A
    triangulation whose every edge is locally Delaunay is the Delaunay triangulation
    (Delaunay's lemma), so a sweep that left a bad flip behind fails here and the caller
    falls back (the serial sweep, then qhull) instead of returning it."""
    m = tri.shape[0]
    nt = m // 3
    if nt == 0:
        return 1
    npts = x.shape[0]
    used = np.zeros(npts, np.bool_)
    area = 0.0
    n_not_cw = 0
    for t in prange(nt):
        a = tri[3 * t]
        b = tri[3 * t + 1]
        c = tri[3 * t + 2]
        if _orient2d(x[a], y[a], x[b], y[b], x[c], y[c]) >= 0.0:
            n_not_cw += 1
        area += (x[b] - x[a]) * (y[c] - y[a]) - (y[b] - y[a]) * (x[c] - x[a])
        used[a] = True  # concurrent stores of the same value
        used[b] = True
        used[c] = True
    if n_not_cw > 0:
        return 2
    n_boundary = 0
    n_unpaired = 0
    n_mismatched = 0
    n_not_delaunay = 0
    for e in prange(m):
        h = half[e]
        if h == -1:
            n_boundary += 1
        elif h < 0 or h >= m or half[h] != e:
            n_unpaired += 1
        else:
            en = e - e % 3 + (e + 1) % 3
            hn = h - h % 3 + (h + 1) % 3
            if tri[e] != tri[hn] or tri[en] != tri[h]:
                n_mismatched += 1
            elif e < h:
                n_not_delaunay += _not_locally_delaunay(tri, x, y, e, h)
    if n_unpaired > 0:
        return 3
    if n_mismatched > 0:
        return 4
    nh = hull.shape[0]
    if n_boundary != nh:
        return 5
    hull_area = 0.0
    ox = x[hull[0]]
    oy = y[hull[0]]
    for i in range(nh):
        a = hull[i]
        b = hull[(i + 1) % nh]
        c = hull[(i + 2) % nh]
        if _orient2d(x[a], y[a], x[b], y[b], x[c], y[c]) > 0.0:
            return 6
        hull_area += (x[a] - ox) * (y[b] - oy) - (x[b] - ox) * (y[a] - oy)
    nv = 0
    for i in prange(npts):
        if used[i]:
            nv += 1
    if nv != n_inserted:
        return 7
    if nt != 2 * nv - 2 - nh:
        return 8
    if abs(area - hull_area) > 1e-9 * abs(hull_area):
        return 9
    if n_not_delaunay > 0:
        return 10
    return 0


_check = njit(**NUMBA_OPTS)(_check_body)


# --------------------------------------------------------------------------------------
# Two-core path: split at the median x, one sweep per part (two threads), stitch the gap
# between the two hulls, Lawson flips from the stitched edges
# --------------------------------------------------------------------------------------

# Kernel status codes of the two-part path (beyond _OK): the serial sweep is used instead.
_SPLIT_FAILED = 10  # no useful split (a part too small, or all points in one part)
_PART_FAILED = 11  # a part did not triangulate (collinear, near-collinear, too few)
_STITCH_FAILED = 12  # the tangent walk or the gap zipper met a degenerate configuration
_FLIPS_EXCEEDED = 13  # Lawson flipping did not finish within its flip budget
# The stitch's flip budget: a stitch needs a few flips per seam point; this bounds a runaway
# (a bug, or a cloud where the seam's flips would travel far) before the serial sweep takes over.
_STITCH_FLIPS_PER_POINT = 10
_STITCH_FLIPS_MIN = 1000


@njit(**NUMBA_OPTS)
def _split_at_median(x):
    """Split point indices at (about) the median x: left = x < xm, right = x >= xm, xm the
    median of an evenly strided sample of x (at most about 8192 values; only the balance of
    the halves depends on it). Every left point lies strictly left of every right point;
    exact duplicates (equal x) always land in the same part. Returns int32 (left, right)."""
    n = x.shape[0]
    stride = max(1, n // 8192)
    xm = np.median(x[::stride])
    # a value of the cloud itself (the median of an even sample is a midpoint)
    best = np.inf
    for i in range(0, n, stride):
        if x[i] >= xm and x[i] < best:
            best = x[i]
    xm = best
    nl = 0
    for i in range(n):
        if x[i] < xm:
            nl += 1
    left = np.empty(nl, np.int32)
    right = np.empty(n - nl, np.int32)
    il = 0
    ir = 0
    for i in range(n):
        if x[i] < xm:
            left[il] = i
            il += 1
        else:
            right[ir] = i
            ir += 1
    return left, right


@njit(**NUMBA_OPTS)
def _triangulate_part(x, y, idx, tol, xk, yk, tri, half):
    """Sweep of the points idx of the normalised cloud x, y (near-duplicate tolerance tol
    of the whole cloud), seeded at the part's own bounding-box centre, into xk, yk, tri,
    half (the part's slices of the joined arrays; see _sweep_cloud). Runs in its own
    thread (nogil). Returns (code, gmap, tri, half, hull, hull_edge, status_k, xk, yk):
    gmap[k] the index into x, y of the part's k-th point in insertion order; tri, half,
    hull, status_k, xk, yk as _sweep_cloud (insertion-order indices of the part);
    hull_edge[i] the half-edge from hull[i] to hull[i + 1] (clockwise ring)."""
    n = idx.shape[0]
    e32 = np.empty(0, np.int32)
    e64 = np.empty(0, np.float64)
    if n < 3:
        return _PART_FAILED, e32, e32, e32, e32, e32, np.empty(0, np.int8), e64, e64
    xs = np.empty(n, np.float64)
    ys = np.empty(n, np.float64)
    minx = np.inf
    maxx = -np.inf
    miny = np.inf
    maxy = -np.inf
    for k in range(n):
        px = x[idx[k]]
        py = y[idx[k]]
        xs[k] = px
        ys[k] = py
        minx = min(minx, px)
        maxx = max(maxx, px)
        miny = min(miny, py)
        maxy = max(maxy, py)
    code, ids, tri, half, hull, status_k, xk, yk = _sweep_cloud(
        xs, ys, 0.5 * minx + 0.5 * maxx, 0.5 * miny + 0.5 * maxy, tol, xk, yk, tri, half
    )
    if code != _OK:
        return _PART_FAILED, e32, e32, e32, e32, e32, np.empty(0, np.int8), e64, e64
    gmap = np.empty(n, np.int32)
    for k in range(n):
        gmap[k] = idx[ids[k]]
    # ring position of each hull vertex, then each unpaired half-edge at its start vertex
    nh = hull.shape[0]
    ring_pos = np.full(n, -1, np.int32)
    for i in range(nh):
        ring_pos[hull[i]] = i
    hull_edge = np.full(nh, -1, np.int32)
    for e in range(tri.shape[0]):
        if half[e] == -1:
            i = ring_pos[tri[e]]
            if i >= 0:
                hull_edge[i] = e
    return _OK, gmap, tri, half, hull, hull_edge, status_k, xk, yk


@njit(**NUMBA_OPTS)
def _offset_part(tri, half, v_off, e_off):
    """A part swept into its slice of the joined arrays, moved into their index space in
    place (in the part's thread): vertex indices + v_off, half-edge indices + e_off."""
    for e in range(tri.shape[0]):
        tri[e] += v_off
        h = half[e]
        if h >= 0:
            half[e] = h + e_off


@njit(**NUMBA_OPTS)
def _stitch(x, y, tri, half, m, ring_a, edge_a, ring_b, edge_b, max_flips):
    """Join two Delaunay triangulations whose points are separated by a vertical line
    (every point of a strictly left of every point of b) into the Delaunay triangulation
    of the union, in place.

    tri, half: both parts (clockwise triangles, half-edges) in one index space, the first
    m entries used, with room for the gap triangles. ring_a, ring_b: the parts' clockwise
    hull rings (vertex indices); edge_a[i] the half-edge from ring_a[i] to ring_a[i + 1].

    1. The lower and upper common tangents of the two hulls (walks from a's rightmost and
       b's leftmost vertex; strict tests, so of collinear points on a tangent the two
       innermost are joined).
    2. The gap between them (bounded by a's right chain and b's left chain, both convex)
       is zipped from the bottom up: each triangle joins the current base edge to the next
       vertex of one chain; of two valid candidates, the one whose vertex is not strictly
       inside the other's circumcircle (Guibas-Stolfi's rule), which also keeps every
       triangle free of the other chain's vertices.
    3. Lawson flips: the gap triangles' edges (including the parts' former hull edges) go
       on a stack; an edge whose opposite vertex is strictly inside the circumcircle (exact
       incircle) is flipped and the four edges of its quadrilateral are pushed. Every edge
       not pushed was locally Delaunay in its part and kept its two triangles, so when the
       stack is empty every edge is locally Delaunay: the triangulation is Delaunay.

    Returns (m, hull, code, touched): half-edges used, the clockwise hull ring of the
    union, and, with repeats, the triangles (indices t of half-edges 3t..3t+2) the stitch
    created or changed and every triangle holding a half-edge whose partner it rewrote or
    that was paired with a rewritten one (see _link_recorded): every other triangle and
    link is a part's, unchanged (what _check_seam relies on).
    """
    e32 = np.empty(0, np.int32)
    touched = np.empty(max(64, 2 * (ring_a.shape[0] + ring_b.shape[0])), np.int32)
    n_touched = 0
    ha = ring_a.shape[0]
    hb = ring_b.shape[0]
    ia = 0
    for i in range(ha):
        if x[ring_a[i]] > x[ring_a[ia]]:
            ia = i
    ib = 0
    for i in range(hb):
        if x[ring_b[i]] < x[ring_b[ib]]:
            ib = i
    guard = 2 * (ha + hb) + 8

    # lower tangent: a walks clockwise (down a's right side), b counter-clockwise, while
    # the next vertex is strictly right of a -> b
    lo_a = ia
    lo_b = ib
    steps = 0
    moved = True
    while moved:
        moved = False
        while steps < guard:
            c = lo_a + 1 if lo_a + 1 < ha else 0
            va = ring_a[lo_a]
            vb = ring_b[lo_b]
            vc = ring_a[c]
            if _orient2d(x[va], y[va], x[vb], y[vb], x[vc], y[vc]) < 0.0:
                lo_a = c
                moved = True
                steps += 1
            else:
                break
        while steps < guard:
            c = lo_b - 1 if lo_b > 0 else hb - 1
            va = ring_a[lo_a]
            vb = ring_b[lo_b]
            vc = ring_b[c]
            if _orient2d(x[va], y[va], x[vb], y[vb], x[vc], y[vc]) < 0.0:
                lo_b = c
                moved = True
                steps += 1
            else:
                break
    # upper tangent: a counter-clockwise, b clockwise, while the next vertex is strictly
    # left of a -> b
    hi_a = ia
    hi_b = ib
    moved = True
    while moved:
        moved = False
        while steps < guard:
            c = hi_a - 1 if hi_a > 0 else ha - 1
            va = ring_a[hi_a]
            vb = ring_b[hi_b]
            vc = ring_a[c]
            if _orient2d(x[va], y[va], x[vb], y[vb], x[vc], y[vc]) > 0.0:
                hi_a = c
                moved = True
                steps += 1
            else:
                break
        while steps < guard:
            c = hi_b + 1 if hi_b + 1 < hb else 0
            va = ring_a[hi_a]
            vb = ring_b[hi_b]
            vc = ring_b[c]
            if _orient2d(x[va], y[va], x[vb], y[vb], x[vc], y[vc]) > 0.0:
                hi_b = c
                moved = True
                steps += 1
            else:
                break
    if steps >= guard or lo_a == hi_a or lo_b == hi_b:
        return m, e32, _STITCH_FAILED, e32

    # zip the gap from the lower tangent up: l climbs a's chain counter-clockwise, r
    # climbs b's chain clockwise; base is the gap half-edge l -> r of the last triangle
    stack = np.empty(max(64, 3 * (ha + hb)), np.int32)
    top = 0
    l = lo_a
    r = lo_b
    base = -1
    while l != hi_a or r != hi_b:
        vl = ring_a[l]
        vr = ring_b[r]
        l2 = l - 1 if l > 0 else ha - 1
        r2 = r + 1 if r + 1 < hb else 0
        vl2 = ring_a[l2]
        vr2 = ring_b[r2]
        can_l = l != hi_a and _orient2d(x[vl], y[vl], x[vr], y[vr], x[vl2], y[vl2]) > 0.0
        can_r = r != hi_b and _orient2d(x[vl], y[vl], x[vr], y[vr], x[vr2], y[vr2]) > 0.0
        if can_l and can_r:
            # (vl, vr, vr2) counter-clockwise: take vl2 if strictly inside its circle
            if _incircle(x[vl], y[vl], x[vr], y[vr], x[vr2], y[vr2], x[vl2], y[vl2]) > 0.0:
                can_r = False
            else:
                can_l = False
        t = m
        if can_r:
            # clockwise (vl, vr2, vr): t+1 lies on b's hull edge vr -> vr2
            tri[t] = vl
            tri[t + 1] = vr2
            tri[t + 2] = vr
            half[t] = -1
            half[t + 1] = -1
            half[t + 2] = -1
            touched, n_touched = _link_recorded(half, t + 1, edge_b[r], touched, n_touched)
            touched, n_touched = _link_recorded(half, t + 2, base, touched, n_touched)
            base = t
            r = r2
        elif can_l:
            # clockwise (vl, vl2, vr): t lies on a's hull edge vl2 -> vl
            tri[t] = vl
            tri[t + 1] = vl2
            tri[t + 2] = vr
            half[t] = -1
            half[t + 1] = -1
            half[t + 2] = -1
            touched, n_touched = _link_recorded(half, t, edge_a[l2], touched, n_touched)
            touched, n_touched = _link_recorded(half, t + 2, base, touched, n_touched)
            base = t + 1
            l = l2
        else:
            return m, e32, _STITCH_FAILED, e32
        m += 3
        for k in range(3):
            stack, top = _push(stack, top, t + k)

    # Lawson flips from the gap's edges, recording what they change, within the budget
    stack, touched, n_touched, flips = _lawson(stack, top, tri, half, x, y, e32, max_flips, touched, n_touched)
    if flips < 0:
        return m, e32, _FLIPS_EXCEEDED, e32

    # hull of the union, clockwise: a's ring from lo_a to hi_a, the upper tangent, b's
    # ring from hi_b to lo_b, the lower tangent
    cnt_a = hi_a - lo_a if hi_a > lo_a else hi_a - lo_a + ha
    cnt_b = lo_b - hi_b if lo_b > hi_b else lo_b - hi_b + hb
    hull = np.empty(cnt_a + cnt_b + 2, np.int32)
    k = 0
    for i in range(cnt_a + 1):
        j = lo_a + i
        hull[k] = ring_a[j if j < ha else j - ha]
        k += 1
    for i in range(cnt_b + 1):
        j = hi_b + i
        hull[k] = ring_b[j if j < hb else j - hb]
        k += 1
    return m, hull, _OK, touched[:n_touched]


@njit(**INLINE_OPTS)
def _out_vertex(tri, e, gmap_a, gmap_b, na):
    v = tri[e]
    return gmap_a[v] if v < na else gmap_b[v - na]


@njit(**INLINE_OPTS)
def _live(t, hole_lo, hole_hi):
    """The t-th live triangle's index, skipping the unused half-edges [hole_lo, hole_hi)
    (multiples of 3) between the two-core path's parts."""
    t = np.int64(t)  # a prange index may be unsigned: mixed with int64 it would give a float
    return t if 3 * t < hole_lo else t + (hole_hi - hole_lo) // 3


@njit(**PARALLEL_OPTS)
def _parts_output(tri, gmap_a, gmap_b, na, hole_lo, hole_hi, out):
    """out[t] = counter-clockwise t-th live triangle in the caller's indices, from the
    clockwise half-edge arrays tri (vertices below na map through gmap_a, the others
    through gmap_b; the serial sweep passes its insertion order as gmap_a, na = N and an
    empty hole)."""
    for i in prange(out.shape[0]):
        t = _live(i, hole_lo, hole_hi)
        out[i, 0] = _out_vertex(tri, 3 * t, gmap_a, gmap_b, na)
        out[i, 1] = _out_vertex(tri, 3 * t + 2, gmap_a, gmap_b, na)  # vertex order 0, 2, 1
        out[i, 2] = _out_vertex(tri, 3 * t + 1, gmap_a, gmap_b, na)


def _output_by_first_vertex_body(tri, gmap_a, gmap_b, na, hole_lo, hole_hi, n_nodes, n_chunks, out, counts):
    """The rows of :func:`_parts_output`, ordered by their smallest vertex, ties by triangle
    index (a stable counting sort), written straight into out: no unsorted copy. The
    mesh's later passes (spacing, filter, CSR, recovery) then read neighbouring vertices
    for neighbouring triangles. Chunks own contiguous triangle ranges, each with its own
    histogram; a chunk's rows of one key go after the earlier chunks' rows of that key, so
    every chunk count gives the same array. counts: (n_chunks, n_nodes) scratch of out's dtype, any contents
    (slots < nt: the output's own dtype holds them, int32 while the mesh is int32: half the bytes)."""
    nt = out.shape[0]
    for c in prange(n_chunks):
        counts[c, :] = 0  # first touched by the thread that counts into it, not in one thread before
        for i in range(c * nt // n_chunks, (c + 1) * nt // n_chunks):
            t = _live(i, hole_lo, hole_hi)
            k = min(_out_vertex(tri, 3 * t, gmap_a, gmap_b, na),
                    min(_out_vertex(tri, 3 * t + 1, gmap_a, gmap_b, na), _out_vertex(tri, 3 * t + 2, gmap_a, gmap_b, na)))
            counts[c, k] += 1
    # slots: key-major, chunk-minor. The prefix sum in parallel too: each chunk sums a range of keys,
    # then turns its range into slots from the sum of the ranges before it
    block = np.zeros(n_chunks + 1, dtype=np.int64)
    for b in prange(n_chunks):
        s = 0
        for k in range(b * n_nodes // n_chunks, (b + 1) * n_nodes // n_chunks):
            for c in range(n_chunks):
                s += counts[c, k]
        block[b + 1] = s
    for b in range(n_chunks):
        block[b + 1] += block[b]
    for b in prange(n_chunks):
        total = block[b]
        for k in range(b * n_nodes // n_chunks, (b + 1) * n_nodes // n_chunks):
            for c in range(n_chunks):
                v = counts[c, k]
                counts[c, k] = total
                total += v
    for c in prange(n_chunks):
        for i in range(c * nt // n_chunks, (c + 1) * nt // n_chunks):
            t = _live(i, hole_lo, hole_hi)
            v0 = _out_vertex(tri, 3 * t, gmap_a, gmap_b, na)
            v1 = _out_vertex(tri, 3 * t + 2, gmap_a, gmap_b, na)
            v2 = _out_vertex(tri, 3 * t + 1, gmap_a, gmap_b, na)
            k = min(v0, min(v1, v2))
            q = counts[c, k]
            counts[c, k] = q + 1
            out[q, 0] = v0
            out[q, 1] = v1
            out[q, 2] = v2


_output_by_first_vertex = njit(**PARALLEL_OPTS)(_output_by_first_vertex_body)
_output_by_first_vertex_serial = njit(**NUMBA_OPTS)(_output_by_first_vertex_body)


def _check_seam_body(tri, half, hull, x, y, touched, n_inserted, hole_lo, hole_hi):
    """Sanity check of the stitched union whose two parts each passed :func:`_check`.
    Returns 0 if valid, else the code of the first failed test (as _check's; 10: an edge
    of a stitched triangle is not locally Delaunay, the part's own edges were tested by _check).

    Every triangle and link outside ``touched`` is a part's, unchanged (see
    :func:`_link_recorded`), so it is still clockwise with a non-zero exact orientation,
    paired consistently, and every inserted point is still a vertex (a flip keeps the four
    vertices of its quadrilateral). What the stitch can break is checked here: every
    half-edge of a touched triangle in range and paired consistently, the touched triangles
    clockwise and each of their edges locally Delaunay under the exact incircle (what the
    flips guarantee), the number of unpaired half-edges (one streaming pass: no random
    access) equal to the union's hull ring, which is convex, and Euler's count
    T = 2 V - 2 - h for the union. The half-edges [hole_lo, hole_hi) are unused (the room
    left between the parts): nothing may point into them."""
    m = tri.shape[0]
    nt = (m - (hole_hi - hole_lo)) // 3
    if nt <= 0:
        return 1
    n_boundary = 0
    n_out_of_range = 0
    for e in prange(m):
        if hole_lo <= e < hole_hi:
            continue
        h = half[e]
        n_boundary += h == -1
        n_out_of_range += (h < -1) | (h >= m) | ((h >= hole_lo) & (h < hole_hi))
    if n_out_of_range > 0:
        return 3
    n_unpaired = 0
    n_mismatched = 0
    n_not_cw = 0
    n_not_delaunay = 0
    for i in prange(touched.shape[0]):
        t = touched[i]
        a = tri[3 * t]
        b = tri[3 * t + 1]
        c = tri[3 * t + 2]
        if _orient2d(x[a], y[a], x[b], y[b], x[c], y[c]) >= 0.0:
            n_not_cw += 1
        for k in range(3):
            e = 3 * t + k
            h = half[e]
            if h == -1:
                continue
            if half[h] != e:
                n_unpaired += 1
                continue
            en = 3 * t + (k + 1) % 3
            hn = h - h % 3 + (h + 1) % 3
            if tri[e] != tri[hn] or tri[en] != tri[h]:
                n_mismatched += 1
                continue
            n_not_delaunay += _not_locally_delaunay(tri, x, y, e, h)
    if n_unpaired > 0:
        return 3
    if n_mismatched > 0:
        return 4
    nh = hull.shape[0]
    if n_boundary != nh:
        return 5
    for i in range(nh):
        a = hull[i]
        b = hull[(i + 1) % nh]
        c = hull[(i + 2) % nh]
        if _orient2d(x[a], y[a], x[b], y[b], x[c], y[c]) > 0.0:
            return 6
    if nt != 2 * n_inserted - 2 - nh:
        return 8
    if n_not_cw > 0:
        return 2
    if n_not_delaunay > 0:
        return 10
    return 0


# one body, two compilations: the serial one is the reference of the parallel one
_check_seam = njit(**PARALLEL_OPTS)(_check_seam_body)
_check_seam_serial = njit(**NUMBA_OPTS)(_check_seam_body)


# --------------------------------------------------------------------------------------
# Python wrapper
# --------------------------------------------------------------------------------------

_MAX_POINTS_NUMBA = 300_000_000  # int32 half-edge indices: 3 (2N - 5) < 2**31
# Below this many points the two-part path does not pay (thread start, split and stitch
# against a sweep of a few ms); see benchmarks/delaunay_speed.py.
_PARALLEL_MIN_POINTS = 50_000


def _validate(points) -> np.ndarray:
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"points must be an (N, 2) array of numbers: {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InputError(f"points must have shape (N, 2), got {pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise InputError(
            f"points contain NaN or Inf in {bad.size} row(s), first at index {int(bad[0])}: {pts[bad[0]].tolist()}"
        )
    return np.ascontiguousarray(pts)


def _delaunay_scipy(pts: np.ndarray) -> np.ndarray:
    from scipy.spatial import Delaunay, QhullError

    if pts.shape[0] < 3:
        return np.empty((0, 3), np.int64)
    try:
        s = Delaunay(pts).simplices.astype(np.int64)
    except QhullError:
        return np.empty((0, 3), np.int64)
    a, b, c = pts[s[:, 0]], pts[s[:, 1]], pts[s[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    neg = cross < 0
    s[neg, 1], s[neg, 2] = s[neg, 2], s[neg, 1].copy()
    return np.ascontiguousarray(s[cross != 0])


def _near_duplicates_ok(x, y, status_internal_mask, used_mask, tol=1e-6) -> bool:
    """Every point skipped for 'no visible hull edge' must lie within tol (normalised
    units, extent 1) of an inserted point; otherwise the sweep lost a real point."""
    from scipy.spatial import cKDTree

    q = np.column_stack([x[status_internal_mask], y[status_internal_mask]])
    tree = cKDTree(np.column_stack([x[used_mask], y[used_mask]]))
    d, _ = tree.query(q, k=1)
    return bool(np.all(d <= tol))


def _delaunay_numba(pts: np.ndarray, check: bool):
    """Serial numba path. Returns (tri, gmap, ok): the sweep's clockwise half-edge vertex
    array and its map to input indices (the arguments of the output kernels, with na = N),
    and ok False if check was asked and failed. No triangle (too few, collinear,
    near-collinear: flat to float precision) gives an empty tri and ok True."""
    if pts.shape[0] > _MAX_POINTS_NUMBA:
        if check:
            return None, None, False
        raise InputError(f"the numba backend handles at most {_MAX_POINTS_NUMBA} points, got {pts.shape[0]}")
    ids, code, tri, half, hull, status, x, y = _triangulate(pts)
    if code != _OK or not check:
        return tri, ids, True
    # x, y and tri are in insertion order; status is by input index
    n_inserted = int(np.count_nonzero(status == 0))
    res = _check(tri, half, hull, x, y, n_inserted)
    if res != 0:
        log.warning("delaunay: numba result failed sanity check %d", res)
        return tri, ids, False
    return tri, ids, _skipped_points_ok(pts, status)


def _skipped_points_ok(pts, status) -> bool:
    """Every point the sweeps skipped for lying inside the hull (status 2) must be a
    near-duplicate of an inserted one (status 0); status by input index."""
    inside = status == 2
    if inside.any():
        xs, ys, bcx, bcy, tol = _normalise(pts)
        xs = xs - bcx
        ys = ys - bcy
        if not _near_duplicates_ok(xs, ys, inside, status == 0):
            log.warning("delaunay: numba sweep skipped points that are not near-duplicates")
            return False
    return True


def _sweep_half(x, y, idx, tol, check, xk, yk, tri, half, v_off, e_off):
    """One part's work in its own thread: the sweep into its slices of the joined arrays,
    the serial path's full sanity check of the part (:func:`_check`, 0 if valid or not
    asked), then its indices moved into the joined index space (vertices + v_off,
    half-edges + e_off). Returns (part, check code, inserted count, sweep CPU s, total CPU s)."""
    t0 = time.thread_time()
    part = _triangulate_part(x, y, idx, tol, xk, yk, tri, half)
    t1 = time.thread_time()
    code, gmap, tri, half, hull, hull_edge, status_k, xk, yk = part
    res = 0
    n_inserted = 0
    if code == _OK:
        n_inserted = int(np.count_nonzero(status_k == 0))
        if check:
            res = _check(tri, half, hull, xk, yk, n_inserted)
        if v_off or e_off:
            _offset_part(tri, half, v_off, e_off)
    return part, res, n_inserted, t1 - t0, time.thread_time() - t0


def _two_parts_mesh(pts: np.ndarray, check: bool, timings: dict | None = None):
    """The two-core path up to the stitched half-edge arrays (see :func:`_delaunay_two_parts`).

    Returns None where the split does not apply, else (tri, gmap_a, gmap_b, na, hole_lo,
    hole_hi, ok, seam): tri the joined clockwise half-edge vertex array (part a's vertices
    below na; the half-edges [hole_lo, hole_hi) unused), ok the verdict of the sanity
    checks (True if not asked), and seam the internal arrays (X, Y, half, hull, touched,
    n_inserted, codes) for tests; tri empty if the union is flat.
    """
    clock = [time.perf_counter()]

    def lap(stage):
        now = time.perf_counter()
        if timings is not None:
            timings[stage] = now - clock[0]
        clock[0] = now

    n = pts.shape[0]
    if n > _MAX_POINTS_NUMBA:
        return None
    x, y, bcx, bcy, tol = _normalise_into(pts, empty(n), empty(n))
    if not tol > 0.0:
        return None
    if np.ptp(y) > np.ptp(x):
        x, y = -y, x
    left, right = _split_at_median(x)
    na = left.shape[0]
    nb = right.shape[0]
    if na < 3 or nb < 3:
        log.debug("delaunay: no two-part split (%d | %d points)", na, nb)
        return None
    # the joined arrays, allocated before the sweeps: each part is swept straight into its
    # slice (a's half-edges from 0, b's from off_b, the most a can use; between them an
    # unused hole), then the gap's triangles (at most one per hull vertex) after b's; no
    # copy. Pages never written are never touched.
    X = np.empty(n, np.float64)
    Y = np.empty(n, np.float64)
    off_b = 3 * max(2 * na - 5, 1)
    end_b = off_b + 3 * max(2 * nb - 5, 1)
    TRI = np.empty(end_b + 3 * n, np.int32)
    HALF = np.empty(end_b + 3 * n, np.int32)
    lap("split")
    with ThreadPoolExecutor(max_workers=1) as pool:
        future = pool.submit(
            _sweep_half, x, y, right, tol, check, X[na:], Y[na:], TRI[off_b:end_b], HALF[off_b:end_b], na, off_b
        )
        res_a = _sweep_half(x, y, left, tol, check, X[:na], Y[:na], TRI[:off_b], HALF[:off_b], 0, 0)
        res_b = future.result()
    lap("sweeps")
    part_a, chk_a, nins_a, cpu_a, cpu_all_a = res_a
    part_b, chk_b, nins_b, cpu_b, cpu_all_b = res_b
    if timings is not None:
        timings["sweep_cpu_a"] = cpu_a
        timings["sweep_cpu_b"] = cpu_b
        timings["thread_cpu_a"] = cpu_all_a
        timings["thread_cpu_b"] = cpu_all_b
    code_a, gmap_a, tri_a, _, hull_a, edge_a, st_a, _, _ = part_a
    code_b, gmap_b, tri_b, _, hull_b, edge_b, st_b, _, _ = part_b
    if code_a != _OK or code_b != _OK:
        log.debug("delaunay: a part did not triangulate (codes %d, %d)", code_a, code_b)
        return None
    ma = tri_a.shape[0]
    mb = tri_b.shape[0]
    del part_a, part_b, res_a, res_b, tri_a, tri_b  # views of the joined arrays
    m, hull, code, touched = _stitch(
        X, Y, TRI, HALF, off_b + mb, hull_a, edge_a,
        (hull_b + na).astype(np.int32), (edge_b + off_b).astype(np.int32),
        _STITCH_FLIPS_PER_POINT * n + _STITCH_FLIPS_MIN,
    )
    if code != _OK:
        log.warning("delaunay: two-part stitch failed (code %d); using the serial sweep", code)
        return None
    tri = TRI[:m]
    half = HALF[:m]
    lap("stitch")
    n_inserted = nins_a + nins_b
    seam = (X, Y, half, hull, touched, n_inserted, (chk_a, chk_b))
    if _is_flat(hull, X, Y, tol):
        return np.empty(0, np.int32), gmap_a, gmap_b, na, 0, 0, True, seam
    if not check:
        return tri, gmap_a, gmap_b, na, ma, off_b, True, seam
    ok = True
    if chk_a != 0 or chk_b != 0:
        log.warning("delaunay: a part of the two-part path failed sanity check %d / %d", chk_a, chk_b)
        ok = False
    else:
        res = _check_seam(tri, half, hull, X, Y, touched, n_inserted, ma, off_b)
        if res != 0:
            log.warning("delaunay: the two-part seam failed sanity check %d", res)
            ok = False
    if ok and ((st_a == 2).any() or (st_b == 2).any()):
        status = np.zeros(n, np.int8)
        status[gmap_a] = st_a
        status[gmap_b] = st_b
        ok = _skipped_points_ok(pts, status)
    lap("check")
    return tri, gmap_a, gmap_b, na, ma, off_b, ok, seam


def _delaunay_two_parts(pts: np.ndarray, check: bool, timings: dict | None = None):
    """Two-core numba path: the points are split at the median x (of the longer bounding-box
    axis: a tall cloud is turned a quarter turn first, which is exact and keeps every
    predicate's sign), each part is swept in its own thread straight into its slice of the
    joined arrays (no copy), and the same thread runs the serial path's sanity check on it;
    :func:`_stitch` joins them into the Delaunay triangulation of the whole cloud; the
    stitched region is checked by :func:`_check_seam`.

    Returns (triangles (M, 3) int64 as :func:`delaunay`, ok) as the serial path would, or
    None when the split does not apply (a part with fewer than 3 points, a part that does
    not triangulate, a degenerate stitch): the caller then runs the serial sweep.
    timings: if a dict, it receives the wall seconds of the stages (split, sweeps -- with
    the parts' checks and placement --, stitch, check, output) and the CPU seconds of each
    thread's sweep (sweep_cpu_a, sweep_cpu_b) and of all its work (thread_cpu_a, _b).
    """
    res = _two_parts_mesh(pts, check, timings)
    if res is None:
        return None
    tri, gmap_a, gmap_b, na, hole_lo, hole_hi, ok, _ = res
    t0 = time.perf_counter()
    out = _emit(tri, gmap_a, gmap_b, na, hole_lo, hole_hi, pts.shape[0], None)
    if timings is not None:
        timings["output"] = time.perf_counter() - t0
    return out, ok


def _use_two_parts(n: int, parallel) -> bool:
    if parallel is None:
        return n >= _PARALLEL_MIN_POINTS and numba.get_num_threads() >= 2
    return bool(parallel)


def delaunay(points, *, backend="auto", parallel=None) -> np.ndarray:
    """Delaunay triangulation of (N, 2) float64 points -> (M, 3) int64 vertex indices, counter-clockwise.

    backend: "auto" (numba delaunator, falling back to scipy if it fails an internal sanity check),
    "numba", or "scipy" (scipy.spatial.Delaunay / qhull).
    parallel: the numba backends' two-core path (split at the median of the longer axis,
    one sweep per half in two threads, the gap between the halves stitched and made
    Delaunay by exact edge flips). None (default): used from 50,000 points when numba
    has at least two threads (``NUMBA_NUM_THREADS``); True: whenever the split applies
    (at least 3 points on each side, each half triangulable); False: the serial sweep.
    Wherever the split does not apply, or (under "auto") the result fails the sanity
    check, the serial sweep runs instead. Both give a Delaunay triangulation; among
    cocircular points (lattices) they may choose different ones.

    points: (N, 2) coordinates in any unit (the result does not depend on the unit: the
    numba path normalises them with an exact power-of-two scale).
    Returns int64 indices into ``points``; every triangle has strictly positive signed
    area (exact predicates). Among cocircular points (lattices) one of the valid Delaunay
    triangulations is returned.

    Points that appear in no triangle:
      * exact duplicates (all but the first copy);
      * near-duplicates: a point within 2**-52 times the bounding-box extent (in both x
        and y) of the point inserted just before it in the sweep order (of its half, on
        the two-core path);
      * rarely, a point within about 1e-8 extent of another one (float rounding of the
        insertion-order key can put it inside the hull already built); "auto" checks
        that every such point is within 1e-6 extent of an inserted point and falls back
        to scipy otherwise.
    Fewer than 3 distinct points, all collinear, or a cloud so flat that its convex hull
    area is below 1e-12 times the extent squared (collinear up to float round-off, e.g.
    y = 2 x + 1 evaluated in floats): an empty (0, 3) array (qhull rejects these too).
    Raises ``InputError`` (a ``ValueError``) for a wrong shape, NaN or Inf.
    """
    return _delaunay_any(points, backend, parallel, None)


def delaunay_by_first_vertex(points, *, backend="auto", parallel=None, n_chunks=None) -> np.ndarray:
    """The triangles of :func:`delaunay` (same options, same set, same vertex order in
    each row), int32 while the indices fit (int64 beyond), the rows ordered by their
    smallest vertex, ties in :func:`delaunay`'s order (a stable counting sort, fused into
    the numba paths' output pass: no unsorted copy is made). For points in a spatial
    (Morton) order this puts neighbouring triangles next to each other in memory: what
    :func:`fem_strain.mesh.build_mesh` wants. n_chunks: parallel chunks of the sort
    (default: numba's thread count; the result does not depend on it)."""
    if n_chunks is None:
        n_chunks = numba.get_num_threads()
    return _delaunay_any(points, backend, parallel, max(1, int(n_chunks)))


def _emit(tri, gmap_a, gmap_b, na, hole_lo, hole_hi, n, sort_chunks, room=None):
    """The output (M, 3) of the clockwise half-edge vertex array tri (see _parts_output):
    int64 in triangle order (sort_chunks None), else sorted by smallest vertex with the
    index dtype of the mesh (int32 while 3 M and N + 1 fit). room: an array the output pass may
    write the sorted rows into (the two-core path's half-edge links, dead by then: pages the
    sweeps have touched already, where a new array would be fresh ones), used if its dtype and
    size fit; it must not be tri."""
    nt = (tri.shape[0] - (hole_hi - hole_lo)) // 3
    if sort_chunks is None:
        out = np.empty((nt, 3), np.int64)
        _parts_output(tri, gmap_a, gmap_b, na, hole_lo, hole_hi, out)
        return out
    big = max(3 * nt, n + 1) >= np.iinfo(np.int32).max
    dtype = np.int64 if big else np.int32
    if room is not None and room.dtype == dtype and room.size >= 3 * nt and room.flags.c_contiguous:
        out = room[:3 * nt].reshape(nt, 3)
    else:
        out = np.empty((nt, 3), dtype)
    chunks = min(sort_chunks, max(n, 1))
    _output_by_first_vertex(tri, gmap_a, gmap_b, na, hole_lo, hole_hi, n, chunks, out, empty((chunks, n), out.dtype))
    return out


def _delaunay_any(points, backend, parallel, sort_chunks):
    if backend not in ("auto", "numba", "scipy"):
        raise InputError(f"backend must be 'auto', 'numba' or 'scipy', got {backend!r}")
    if parallel not in (None, True, False):
        raise InputError(f"parallel must be None, True or False, got {parallel!r}")
    pts = _validate(points)
    n = pts.shape[0]
    if backend != "scipy":
        check = backend == "auto"
        if _use_two_parts(n, parallel):
            res = _two_parts_mesh(pts, check)
            if res is not None:
                tri, gmap_a, gmap_b, na, hole_lo, hole_hi, ok, seam = res
                if ok:
                    # the rows into the half-edge links (seam[2]): nothing reads them after the checks
                    return _emit(tri, gmap_a, gmap_b, na, hole_lo, hole_hi, n, sort_chunks, room=seam[2])
                log.warning("delaunay: two-part result failed the sanity check; using the serial sweep for %d points",
                            n)
        tri, ids, ok = _delaunay_numba(pts, check=check)
        if ok or backend == "numba":
            if tri is None:
                return np.empty((0, 3), np.int64)
            return _emit(tri, ids, ids, n, 0, 0, n, sort_chunks)
        log.warning("delaunay: falling back to scipy.spatial.Delaunay for %d points", n)
    out = _delaunay_scipy(pts)
    if sort_chunks is None:
        return out
    # the last resort only: numpy's stable sort is the reference of the counting sort
    big = max(3 * out.shape[0], n + 1) >= np.iinfo(np.int32).max
    return out[np.argsort(out.min(axis=1), kind="stable")].astype(np.int64 if big else np.int32)
