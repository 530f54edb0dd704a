"""Local polynomial least-squares fits of a 2D displacement field (numba kernels shared by FEM and FD).

One primitive serves three users: the FEM ``"adaptive"`` recovery (unit
weights, cubic over a mesh patch), the FEM / FD gauge (``smoothing_length``:
Wendland-weighted quadratic over the particles within the length) and the FD
grid's moving-least-squares interpolation (``interpolation="mls"``).

The fit is of ``u(X) - u_c`` (two components) in the monomials of the local,
size-scaled coordinates ``(X - X_c) / h``, ordered by degree::

    1, x, y,  x^2, xy, y^2,  x^3, x^2 y, x y^2, y^3

so the normal matrix of a lower degree is the leading block of the higher
one, and one Cholesky factorisation ``G = L L^T`` gives the nested fits of
degree 1, 2 and 3 at once: with ``y = L^-1 r``, the weighted residual of the
degree-``d`` fit is ``sum w u^2 - |y[:k_d]|^2`` (``k_d`` = 3, 6, 10). A pivot
smaller than ``tol`` times the largest diagonal entry stops the factorisation
there: the patch then supports only the lower degrees (too few or too
collinear points for more).

Weights: unit, or the Wendland C2 kernel ``w(q) = (1 - q)^4 (4 q + 1)`` for
``q = d / R < 1`` (zero beyond the support radius ``R``; smooth, so the MLS
interpolant built from it is C2). Fits of any weights and degree >= 1
reproduce an affine field exactly.
"""
from __future__ import annotations

import numba
import numpy as np

from .numba_config import INLINE_OPTS, NUMBA_OPTS

__all__ = ["N_TERMS", "wendland_c2", "accumulate", "clear", "factor_nested", "coefficients", "gauge_length",
           "weighted_cubic_moments", "LANES", "PAD", "gather_patch", "scale_and_pad", "cubic_moments_lane",
           "cubic_rhs_lane", "factor_lanes", "solve_lanes", "coefficients_lanes", "PACKED_TERMS", "pack_lane",
           "unpack_lane"]

#: largest (particles per fit) x (number of fits) a gauge may ask for: about 10 minutes of fitting
MAX_GAUGE_WORK = 2e10

#: number of monomials of the fit of degree 1, 2, 3 (index = degree)
N_TERMS = (1, 3, 6, 10)



@numba.njit(**INLINE_OPTS)
def wendland_c2(q):
    """Wendland's C2 kernel (compact support q < 1), w(0) = 1."""
    if q >= 1.0:
        return 0.0
    a = 1.0 - q
    a2 = a * a
    return a2 * a2 * (4.0 * q + 1.0)


@numba.njit(**INLINE_OPTS)
def clear(G, r, su, k):
    for a in range(k):
        for b in range(k):
            G[a, b] = 0.0
        r[a, 0] = 0.0
        r[a, 1] = 0.0
    su[0] = 0.0
    su[1] = 0.0


@numba.njit(**INLINE_OPTS)
def accumulate(G, r, su, p, k, dx, dy, w, u0, u1):
    """Add one point (scaled offsets dx, dy, weight w, values u0, u1) to the upper triangle of G (k x k) and r."""
    p[0] = 1.0
    p[1] = dx
    p[2] = dy
    if k > 3:
        p[3] = dx * dx
        p[4] = dx * dy
        p[5] = dy * dy
    if k > 6:
        p[6] = p[3] * dx
        p[7] = p[3] * dy
        p[8] = p[5] * dx
        p[9] = p[5] * dy
    for a in range(k):
        wa = w * p[a]
        for b in range(a, k):
            G[a, b] += wa * p[b]
        r[a, 0] += wa * u0
        r[a, 1] += wa * u1
    su[0] += w * u0 * u0
    su[1] += w * u1 * u1


@numba.njit(fastmath={"contract"}, **NUMBA_OPTS)
def factor_nested(G, r, su, k, L, y, res, tol):
    """Cholesky of the upper-triangle-filled G (k x k) in L, forward solve y = L^-1 r (k x 2).

    Returns the number of leading terms factored successfully (pivots above
    ``tol`` x the largest diagonal entry): 0, or up to k; the usable fit
    degree is the largest d with N_TERMS[d] <= that number. res[d] is the
    weighted residual sum of squares (both components) of the degree-d fit
    for d = 1..3 where available (-1 otherwise).
    """
    scale = 0.0
    for i in range(k):
        scale = max(scale, G[i, i])
    ok = 0
    for j in range(k):
        s = G[j, j]
        for q in range(j):
            s -= L[j, q] * L[j, q]
        if not s > tol * scale:
            break
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, k):
            s = G[j, i]
            for q in range(j):
                s -= L[i, q] * L[j, q]
            L[i, j] = s / L[j, j]
        ok = j + 1
    for c in range(2):
        for i in range(ok):
            s = r[i, c]
            for q in range(i):
                s -= L[i, q] * y[q, c]
            y[i, c] = s / L[i, i]
    total = su[0] + su[1]
    acc = 0.0
    res[0] = -1.0
    n_done = 0
    for d in range(1, 4):
        kd = N_TERMS[d]
        if kd > ok:
            res[d] = -1.0
            continue
        for i in range(n_done, kd):
            acc += y[i, 0] * y[i, 0] + y[i, 1] * y[i, 1]
        n_done = kd
        res[d] = max(total - acc, 0.0)
    return ok


@numba.njit(**NUMBA_OPTS)
def coefficients(L, y, kd, coef):
    """Back substitution L^T coef = y for the leading kd terms (coef kd x 2, overwritten)."""
    for c in range(2):
        for i in range(kd - 1, -1, -1):
            s = y[i, c]
            for q in range(i + 1, kd):
                s -= L[q, i] * coef[q, c]
            coef[i, c] = s / L[i, i]


def gauge_length(X, smoothing_length, smoothing_factor, method):
    """The gauge (m) from the ``smoothing_length`` / ``smoothing_factor`` options of ``method``; None if neither is set.

    ``smoothing_factor`` is in mean particle spacings ``sqrt(area / N)``, the
    unit of lsq's ``cutoff_factor``.
    """
    from .errors import InputError

    if smoothing_length is not None and smoothing_factor is not None:
        raise InputError(f"give either smoothing_length or smoothing_factor for method {method!r}, not both")
    from .methods.lsq import mean_spacing

    s = mean_spacing(X)
    if smoothing_factor is None:
        if smoothing_length is None:
            return None
        length = float(smoothing_length)
    else:
        length = float(smoothing_factor) * s
    # one fit per particle (FEM) or grid node (FD, about as many), each over the particles within
    # the length: refuse gauges whose work would run for hours rather than start it
    n = X.shape[0]
    per_fit = min(float(n), np.pi * (length / s) ** 2)
    if per_fit * n > MAX_GAUGE_WORK:
        raise InputError(
            f"smoothing length {length:.6g} m ({length / s:.3g} mean spacings) for method {method!r} would fit about "
            f"{per_fit:,.0f} particles at each of {n:,} points; use a gauge below "
            f"{np.sqrt(MAX_GAUGE_WORK / n / np.pi) * s:.3g} m for this cloud (or lsq for a coarse average)"
        )
    return length


# exponents (x, y) of the cubic basis 1, x, y, x^2, xy, y^2, x^3, x^2 y, x y^2, y^3
_PX = (0, 1, 0, 2, 1, 0, 3, 2, 1, 0)
_PY = (0, 0, 1, 0, 1, 2, 0, 1, 2, 3)


@numba.njit(**INLINE_OPTS)
def store_cubic_moments(m, a, b, s0, s1, G, r, su):
    """Write the 28 moments ``m`` (graded order m00 m10 m01 m20 m11 m02 m30 ...: x^k y^l at
    d(d+1)/2 + l, d = k + l) into the upper triangle of G (10 x 10), ``a``/``b`` into r (10 x 2)
    and the squared sums into su (2,)."""
    for p in range(10):
        for q in range(p, 10):
            k = _PX[p] + _PX[q]
            d = k + _PY[p] + _PY[q]
            G[p, q] = m[d * (d + 1) // 2 + d - k]
        r[p, 0] = a[p]
        r[p, 1] = b[p]
    su[0] = s0
    su[1] = s1


@numba.njit(fastmath={"contract", "reassoc"}, **NUMBA_OPTS)
def weighted_cubic_moments(X, U, i, patch, n_patch, inv_h, G, r, su):
    """Normal equations of the cubic fit with Wendland C2 weights of support 1 / inv_h (the gauge fit's hot loop)."""
    m00 = m10 = m01 = m20 = m11 = m02 = m30 = m21 = m12 = m03 = m40 = m31 = m22 = m13 = m04 = m50 = m41 = m32 = m23 = m14 = m05 = m60 = m51 = m42 = m33 = m24 = m15 = m06 = 0.0
    a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = a8 = a9 = 0.0
    b0 = b1 = b2 = b3 = b4 = b5 = b6 = b7 = b8 = b9 = 0.0
    s0 = s1 = 0.0
    xi = X[i, 0]
    yi = X[i, 1]
    ui = U[i, 0]
    vi = U[i, 1]
    for q in range(n_patch):
        j = patch[q]
        x1 = (X[j, 0] - xi) * inv_h
        y1 = (X[j, 1] - yi) * inv_h
        wq = wendland_c2(np.sqrt(x1 * x1 + y1 * y1))
        u = (U[j, 0] - ui) * wq
        v = (U[j, 1] - vi) * wq
        x2 = x1 * x1
        x3 = x2 * x1
        x4 = x3 * x1
        x5 = x4 * x1
        x6 = x5 * x1
        y2 = y1 * y1
        y3 = y2 * y1
        y4 = y3 * y1
        y5 = y4 * y1
        y6 = y5 * y1
        m00 += wq
        m10 += wq * x1
        m01 += wq * y1
        m20 += wq * x2
        m11 += wq * x1 * y1
        m02 += wq * y2
        m30 += wq * x3
        m21 += wq * x2 * y1
        m12 += wq * x1 * y2
        m03 += wq * y3
        m40 += wq * x4
        m31 += wq * x3 * y1
        m22 += wq * x2 * y2
        m13 += wq * x1 * y3
        m04 += wq * y4
        m50 += wq * x5
        m41 += wq * x4 * y1
        m32 += wq * x3 * y2
        m23 += wq * x2 * y3
        m14 += wq * x1 * y4
        m05 += wq * y5
        m60 += wq * x6
        m51 += wq * x5 * y1
        m42 += wq * x4 * y2
        m33 += wq * x3 * y3
        m24 += wq * x2 * y4
        m15 += wq * x1 * y5
        m06 += wq * y6
        a0 += 1.0 * u
        b0 += 1.0 * v
        a1 += x1 * u
        b1 += x1 * v
        a2 += y1 * u
        b2 += y1 * v
        a3 += x2 * u
        b3 += x2 * v
        a4 += x1 * y1 * u
        b4 += x1 * y1 * v
        a5 += y2 * u
        b5 += y2 * v
        a6 += x3 * u
        b6 += x3 * v
        a7 += x2 * y1 * u
        b7 += x2 * y1 * v
        a8 += x1 * y2 * u
        b8 += x1 * y2 * v
        a9 += y3 * u
        b9 += y3 * v
        s0 += u * (U[j, 0] - ui)
        s1 += v * (U[j, 1] - vi)
    store_cubic_moments((m00, m10, m01, m20, m11, m02, m30, m21, m12, m03, m40, m31, m22, m13, m04, m50, m41, m32,
                         m23, m14, m05, m60, m51, m42, m33, m24, m15, m06),
                        (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9), (b0, b1, b2, b3, b4, b5, b6, b7, b8, b9), s0, s1,
                        G, r, su)


# ---------------------------------------------------------------------------------------------------------------
# The same unit-weight cubic fit for LANES patches at once (the adaptive recovery's hot path). The patch of each
# lane is gathered once into contiguous buffers of scaled offsets (px, py: (X_j - X_c) / h; pu, pv: U_j - U_c),
# zero-padded to a multiple of PAD points so the sums vectorise over the points (a zero point adds nothing to any
# moment but the count, which is set from n_patch). The 10 x 10 systems are stored lane-last, G[a, c, lane], and
# factored together: every lane runs the arithmetic of :func:`factor_nested` / :func:`coefficients` on its own
# numbers (the same operations in the same order, except that it multiplies by each pivot's reciprocal where those
# divide by the pivot), and eight independent dependency chains keep the core busy where one 10 x 10 Cholesky
# waits on its square roots and divisions. Factor and solve are separate so a fixed
# reference can keep the factor and only solve for new right-hand sides (``recovery.AdaptiveFactor``).

#: systems factored together
LANES = 8
#: entries of a packed lower-triangular 10 x 10 factor
PACKED_TERMS = 55
#: the patch buffers are zero-padded to a multiple of this many points
PAD = 4
assert LANES == 8, "factor_lanes, solve_lanes and coefficients_lanes are written out for eight lanes"


@numba.njit(**NUMBA_OPTS)
def gather_patch(i, X, x, patch, start, n_patch, px, py, pu, pv):
    """Offsets of patch[start:start + n_patch] from point i into px, py (reference positions X) and pu, pv
    (displacements x - X, formed here: the same bits as differences of a stored x - X, without that array);
    returns the largest distance. x = X gives zero displacements (the factor-only pass)."""
    xi = X[i, 0]
    yi = X[i, 1]
    ui = x[i, 0] - xi
    vi = x[i, 1] - yi
    h2 = 0.0
    for q in range(n_patch):
        j = patch[start + q]
        Xj = X[j, 0]
        Yj = X[j, 1]
        dx = Xj - xi
        dy = Yj - yi
        px[q] = dx
        py[q] = dy
        pu[q] = (x[j, 0] - Xj) - ui
        pv[q] = (x[j, 1] - Yj) - vi
        h2 = max(h2, dx * dx + dy * dy)
    return np.sqrt(h2)


@numba.njit(**NUMBA_OPTS)
def scale_and_pad(px, py, pu, pv, n_patch, inv_h):
    """Scale the position offsets by inv_h and zero-pad all four buffers to a multiple of PAD; returns the padded length."""
    n_pad = (n_patch + PAD - 1) // PAD * PAD
    for q in range(n_patch):
        px[q] *= inv_h
        py[q] *= inv_h
    for q in range(n_patch, n_pad):
        px[q] = 0.0
        py[q] = 0.0
        pu[q] = 0.0
        pv[q] = 0.0
    return n_pad


@numba.njit(fastmath={"contract", "reassoc"}, **NUMBA_OPTS)
def cubic_moments_lane(px, py, n_pad, n_patch, G, b):
    """Upper triangle of the unit-weight cubic normal matrix of the padded patch buffers into G[:, :, b].

    The 55 entries are the 28 distinct monomial moments of degree <= 6 (m_kl = sum x^k y^l).
    """
    m00 = float(n_patch)
    # two passes over the points, the moments of degree <= 4 then those of degree 5 and 6: with all 27
    # sums in one loop the vectorised body ran out of registers (spills) and the remainder ran scalar;
    # split, each loop's accumulators stay in registers (session 6: 65-86 ns per call against 85-240)
    m10 = m01 = m20 = m11 = m02 = m30 = m21 = m12 = m03 = m40 = m31 = m22 = m13 = m04 = 0.0
    for q in range(n_pad):
        x1 = px[q]
        y1 = py[q]
        x2 = x1 * x1
        x3 = x2 * x1
        x4 = x3 * x1
        y2 = y1 * y1
        y3 = y2 * y1
        y4 = y3 * y1
        m10 += x1
        m01 += y1
        m20 += x2
        m11 += x1 * y1
        m02 += y2
        m30 += x3
        m21 += x2 * y1
        m12 += x1 * y2
        m03 += y3
        m40 += x4
        m31 += x3 * y1
        m22 += x2 * y2
        m13 += x1 * y3
        m04 += y4
    m50 = m41 = m32 = m23 = m14 = m05 = m60 = m51 = m42 = m33 = m24 = m15 = m06 = 0.0
    for q in range(n_pad):
        x1 = px[q]
        y1 = py[q]
        x2 = x1 * x1
        x3 = x2 * x1
        x4 = x3 * x1
        x5 = x4 * x1
        x6 = x5 * x1
        y2 = y1 * y1
        y3 = y2 * y1
        y4 = y3 * y1
        y5 = y4 * y1
        y6 = y5 * y1
        m50 += x5
        m41 += x4 * y1
        m32 += x3 * y2
        m23 += x2 * y3
        m14 += x1 * y4
        m05 += y5
        m60 += x6
        m51 += x5 * y1
        m42 += x4 * y2
        m33 += x3 * y3
        m24 += x2 * y4
        m15 += x1 * y5
        m06 += y6
    G[0, 0, b] = m00
    G[0, 1, b] = m10
    G[0, 2, b] = m01
    G[0, 3, b] = m20
    G[0, 4, b] = m11
    G[0, 5, b] = m02
    G[0, 6, b] = m30
    G[0, 7, b] = m21
    G[0, 8, b] = m12
    G[0, 9, b] = m03
    G[1, 1, b] = m20
    G[1, 2, b] = m11
    G[1, 3, b] = m30
    G[1, 4, b] = m21
    G[1, 5, b] = m12
    G[1, 6, b] = m40
    G[1, 7, b] = m31
    G[1, 8, b] = m22
    G[1, 9, b] = m13
    G[2, 2, b] = m02
    G[2, 3, b] = m21
    G[2, 4, b] = m12
    G[2, 5, b] = m03
    G[2, 6, b] = m31
    G[2, 7, b] = m22
    G[2, 8, b] = m13
    G[2, 9, b] = m04
    G[3, 3, b] = m40
    G[3, 4, b] = m31
    G[3, 5, b] = m22
    G[3, 6, b] = m50
    G[3, 7, b] = m41
    G[3, 8, b] = m32
    G[3, 9, b] = m23
    G[4, 4, b] = m22
    G[4, 5, b] = m13
    G[4, 6, b] = m41
    G[4, 7, b] = m32
    G[4, 8, b] = m23
    G[4, 9, b] = m14
    G[5, 5, b] = m04
    G[5, 6, b] = m32
    G[5, 7, b] = m23
    G[5, 8, b] = m14
    G[5, 9, b] = m05
    G[6, 6, b] = m60
    G[6, 7, b] = m51
    G[6, 8, b] = m42
    G[6, 9, b] = m33
    G[7, 7, b] = m42
    G[7, 8, b] = m33
    G[7, 9, b] = m24
    G[8, 8, b] = m24
    G[8, 9, b] = m15
    G[9, 9, b] = m06


@numba.njit(fastmath={"contract", "reassoc"}, **NUMBA_OPTS)
def cubic_rhs_lane(px, py, pu, pv, n_pad, r, su, b):
    """Right-hand sides of the cubic fit (r[:, c, b] = sum p_a u_c) and the squared sums su[c, b] of the padded buffers."""
    a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = a8 = a9 = 0.0
    b0 = b1 = b2 = b3 = b4 = b5 = b6 = b7 = b8 = b9 = 0.0
    s0 = s1 = 0.0
    for q in range(n_pad):
        x1 = px[q]
        y1 = py[q]
        u = pu[q]
        v = pv[q]
        x2 = x1 * x1
        x3 = x2 * x1
        y2 = y1 * y1
        y3 = y2 * y1
        a0 += u
        b0 += v
        a1 += x1 * u
        b1 += x1 * v
        a2 += y1 * u
        b2 += y1 * v
        a3 += x2 * u
        b3 += x2 * v
        a4 += x1 * y1 * u
        b4 += x1 * y1 * v
        a5 += y2 * u
        b5 += y2 * v
        a6 += x3 * u
        b6 += x3 * v
        a7 += x2 * y1 * u
        b7 += x2 * y1 * v
        a8 += x1 * y2 * u
        b8 += x1 * y2 * v
        a9 += y3 * u
        b9 += y3 * v
        s0 += u * u
        s1 += v * v
    r[0, 0, b], r[1, 0, b], r[2, 0, b], r[3, 0, b], r[4, 0, b] = a0, a1, a2, a3, a4
    r[5, 0, b], r[6, 0, b], r[7, 0, b], r[8, 0, b], r[9, 0, b] = a5, a6, a7, a8, a9
    r[0, 1, b], r[1, 1, b], r[2, 1, b], r[3, 1, b], r[4, 1, b] = b0, b1, b2, b3, b4
    r[5, 1, b], r[6, 1, b], r[7, 1, b], r[8, 1, b], r[9, 1, b] = b5, b6, b7, b8, b9
    su[0, b] = s0
    su[1, b] = s1


# The three kernels below are written out lane by lane (one line per lane, b = 0..7) rather than as loops over the
# lanes: numba leaves LLVM's SLP vectoriser off (NUMBA_SLP_VECTORIZE=0) and the loop vectoriser gives up on
# eight-trip loops over arrays it cannot prove distinct, so the lane loops ran as scalar loops with their own
# overhead; the straight-line lanes keep eight independent chains in registers for the out-of-order core. They
# also multiply by the pivot reciprocals instead of dividing (one division per pivot and lane). Measured on the
# 1e6 jittered lattice, one thread: the adaptive kernel 0.86 -> 0.76 s (factor, solve and back substitution
# 0.33 -> 0.23 s). The results differ from a division by a pivot by rounding only.
@numba.njit(fastmath={"contract"}, **NUMBA_OPTS)
def factor_lanes(G, kf, L, okf, tol, n_lanes, scale, live):
    """:func:`factor_nested`'s Cholesky for lanes 0..n_lanes-1 of G (10, 10, LANES), lane b using its leading kf[b] terms.

    okf[b] (float) = number of leading terms factored (pivots above tol x the largest of the kf[b] diagonal
    entries). Columns beyond a lane's okf get a unit diagonal and zeros below it, so the solves below stay
    finite for every lane without branching on it; lanes n_lanes.. are factored as empty (unit L) and must
    hold finite numbers. scale, live: (LANES,) work arrays.
    """
    for b in range(LANES):
        sc = 0.0
        for i in range(10):
            sc = max(sc, G[i, i, b] if i < kf[b] else 0.0)
        scale[b] = tol * sc
        live[b] = 1.0 if b < n_lanes else 0.0
        okf[b] = 0.0
    for j in range(10):
        s0 = G[j, j, 0]
        s1 = G[j, j, 1]
        s2 = G[j, j, 2]
        s3 = G[j, j, 3]
        s4 = G[j, j, 4]
        s5 = G[j, j, 5]
        s6 = G[j, j, 6]
        s7 = G[j, j, 7]
        for q in range(j):
            a0 = L[j, q, 0]
            a1 = L[j, q, 1]
            a2 = L[j, q, 2]
            a3 = L[j, q, 3]
            a4 = L[j, q, 4]
            a5 = L[j, q, 5]
            a6 = L[j, q, 6]
            a7 = L[j, q, 7]
            s0 -= a0 * a0
            s1 -= a1 * a1
            s2 -= a2 * a2
            s3 -= a3 * a3
            s4 -= a4 * a4
            s5 -= a5 * a5
            s6 -= a6 * a6
            s7 -= a7 * a7
        # the pivot test of each lane as a 0/1 factor, not a branch
        g0 = live[0] * (1.0 if s0 > scale[0] else 0.0) * (1.0 if j < kf[0] else 0.0)
        g1 = live[1] * (1.0 if s1 > scale[1] else 0.0) * (1.0 if j < kf[1] else 0.0)
        g2 = live[2] * (1.0 if s2 > scale[2] else 0.0) * (1.0 if j < kf[2] else 0.0)
        g3 = live[3] * (1.0 if s3 > scale[3] else 0.0) * (1.0 if j < kf[3] else 0.0)
        g4 = live[4] * (1.0 if s4 > scale[4] else 0.0) * (1.0 if j < kf[4] else 0.0)
        g5 = live[5] * (1.0 if s5 > scale[5] else 0.0) * (1.0 if j < kf[5] else 0.0)
        g6 = live[6] * (1.0 if s6 > scale[6] else 0.0) * (1.0 if j < kf[6] else 0.0)
        g7 = live[7] * (1.0 if s7 > scale[7] else 0.0) * (1.0 if j < kf[7] else 0.0)
        live[0] = g0
        live[1] = g1
        live[2] = g2
        live[3] = g3
        live[4] = g4
        live[5] = g5
        live[6] = g6
        live[7] = g7
        okf[0] += g0
        okf[1] += g1
        okf[2] += g2
        okf[3] += g3
        okf[4] += g4
        okf[5] += g5
        okf[6] += g6
        okf[7] += g7
        d0 = np.sqrt(s0 * g0 + (1.0 - g0))
        d1 = np.sqrt(s1 * g1 + (1.0 - g1))
        d2 = np.sqrt(s2 * g2 + (1.0 - g2))
        d3 = np.sqrt(s3 * g3 + (1.0 - g3))
        d4 = np.sqrt(s4 * g4 + (1.0 - g4))
        d5 = np.sqrt(s5 * g5 + (1.0 - g5))
        d6 = np.sqrt(s6 * g6 + (1.0 - g6))
        d7 = np.sqrt(s7 * g7 + (1.0 - g7))
        L[j, j, 0] = d0
        L[j, j, 1] = d1
        L[j, j, 2] = d2
        L[j, j, 3] = d3
        L[j, j, 4] = d4
        L[j, j, 5] = d5
        L[j, j, 6] = d6
        L[j, j, 7] = d7
        w0 = g0 / d0
        w1 = g1 / d1
        w2 = g2 / d2
        w3 = g3 / d3
        w4 = g4 / d4
        w5 = g5 / d5
        w6 = g6 / d6
        w7 = g7 / d7
        for i in range(j + 1, 10):
            s0 = G[j, i, 0]
            s1 = G[j, i, 1]
            s2 = G[j, i, 2]
            s3 = G[j, i, 3]
            s4 = G[j, i, 4]
            s5 = G[j, i, 5]
            s6 = G[j, i, 6]
            s7 = G[j, i, 7]
            for q in range(j):
                s0 -= L[i, q, 0] * L[j, q, 0]
                s1 -= L[i, q, 1] * L[j, q, 1]
                s2 -= L[i, q, 2] * L[j, q, 2]
                s3 -= L[i, q, 3] * L[j, q, 3]
                s4 -= L[i, q, 4] * L[j, q, 4]
                s5 -= L[i, q, 5] * L[j, q, 5]
                s6 -= L[i, q, 6] * L[j, q, 6]
                s7 -= L[i, q, 7] * L[j, q, 7]
            L[i, j, 0] = s0 * w0
            L[i, j, 1] = s1 * w1
            L[i, j, 2] = s2 * w2
            L[i, j, 3] = s3 * w3
            L[i, j, 4] = s4 * w4
            L[i, j, 5] = s5 * w5
            L[i, j, 6] = s6 * w6
            L[i, j, 7] = s7 * w7


@numba.njit(fastmath={"contract"}, **NUMBA_OPTS)
def solve_lanes(L, r, su, okf, n_lanes, y, res, dinv):
    """Forward solve y = L^-1 r (10 x 2 per lane, all LANES lanes) and the nested residuals res[d, b] of
    :func:`factor_nested` for lanes 0..n_lanes-1; dinv (10, LANES) gets the pivot reciprocals
    (for :func:`coefficients_lanes`)."""
    for i in range(10):
        dinv[i, 0] = 1.0 / L[i, i, 0]
        dinv[i, 1] = 1.0 / L[i, i, 1]
        dinv[i, 2] = 1.0 / L[i, i, 2]
        dinv[i, 3] = 1.0 / L[i, i, 3]
        dinv[i, 4] = 1.0 / L[i, i, 4]
        dinv[i, 5] = 1.0 / L[i, i, 5]
        dinv[i, 6] = 1.0 / L[i, i, 6]
        dinv[i, 7] = 1.0 / L[i, i, 7]
    for c in range(2):
        for i in range(10):
            s0 = r[i, c, 0]
            s1 = r[i, c, 1]
            s2 = r[i, c, 2]
            s3 = r[i, c, 3]
            s4 = r[i, c, 4]
            s5 = r[i, c, 5]
            s6 = r[i, c, 6]
            s7 = r[i, c, 7]
            for q in range(i):
                s0 -= L[i, q, 0] * y[q, c, 0]
                s1 -= L[i, q, 1] * y[q, c, 1]
                s2 -= L[i, q, 2] * y[q, c, 2]
                s3 -= L[i, q, 3] * y[q, c, 3]
                s4 -= L[i, q, 4] * y[q, c, 4]
                s5 -= L[i, q, 5] * y[q, c, 5]
                s6 -= L[i, q, 6] * y[q, c, 6]
                s7 -= L[i, q, 7] * y[q, c, 7]
            y[i, c, 0] = s0 * dinv[i, 0]
            y[i, c, 1] = s1 * dinv[i, 1]
            y[i, c, 2] = s2 * dinv[i, 2]
            y[i, c, 3] = s3 * dinv[i, 3]
            y[i, c, 4] = s4 * dinv[i, 4]
            y[i, c, 5] = s5 * dinv[i, 5]
            y[i, c, 6] = s6 * dinv[i, 6]
            y[i, c, 7] = s7 * dinv[i, 7]
    for b in range(n_lanes):
        total = su[0, b] + su[1, b]
        acc = 0.0
        res[0, b] = -1.0
        n_done = 0
        for d in range(1, 4):
            kd = N_TERMS[d]
            if kd > okf[b]:
                res[d, b] = -1.0
                continue
            for i in range(n_done, kd):
                acc += y[i, 0, b] * y[i, 0, b] + y[i, 1, b] * y[i, 1, b]
            n_done = kd
            res[d, b] = max(total - acc, 0.0)


@numba.njit(fastmath={"contract"}, **NUMBA_OPTS)
def coefficients_lanes(L, y, kdf, coef, dinv):
    """:func:`coefficients` per lane (all LANES lanes) for its leading kdf[b] terms (coef[i, :, b] = 0 beyond
    them), with the pivot reciprocals dinv of :func:`solve_lanes`. Rows 1..9 only: the constant term (row 0)
    is the fit's value at the node, which no caller reads."""
    for c in range(2):
        for i in range(9, 0, -1):
            s0 = y[i, c, 0]
            s1 = y[i, c, 1]
            s2 = y[i, c, 2]
            s3 = y[i, c, 3]
            s4 = y[i, c, 4]
            s5 = y[i, c, 5]
            s6 = y[i, c, 6]
            s7 = y[i, c, 7]
            for q in range(i + 1, 10):
                s0 -= L[q, i, 0] * coef[q, c, 0]
                s1 -= L[q, i, 1] * coef[q, c, 1]
                s2 -= L[q, i, 2] * coef[q, c, 2]
                s3 -= L[q, i, 3] * coef[q, c, 3]
                s4 -= L[q, i, 4] * coef[q, c, 4]
                s5 -= L[q, i, 5] * coef[q, c, 5]
                s6 -= L[q, i, 6] * coef[q, c, 6]
                s7 -= L[q, i, 7] * coef[q, c, 7]
            coef[i, c, 0] = s0 * dinv[i, 0] * (1.0 if i < kdf[0] else 0.0)
            coef[i, c, 1] = s1 * dinv[i, 1] * (1.0 if i < kdf[1] else 0.0)
            coef[i, c, 2] = s2 * dinv[i, 2] * (1.0 if i < kdf[2] else 0.0)
            coef[i, c, 3] = s3 * dinv[i, 3] * (1.0 if i < kdf[3] else 0.0)
            coef[i, c, 4] = s4 * dinv[i, 4] * (1.0 if i < kdf[4] else 0.0)
            coef[i, c, 5] = s5 * dinv[i, 5] * (1.0 if i < kdf[5] else 0.0)
            coef[i, c, 6] = s6 * dinv[i, 6] * (1.0 if i < kdf[6] else 0.0)
            coef[i, c, 7] = s7 * dinv[i, 7] * (1.0 if i < kdf[7] else 0.0)


@numba.njit(**NUMBA_OPTS)
def pack_lane(L, b, out, row):
    """The lower triangle of lane b of L (10, 10, LANES) into out[row, :55], row by row."""
    k = 0
    for i in range(10):
        for j in range(i + 1):
            out[row, k] = L[i, j, b]
            k += 1


@numba.njit(**NUMBA_OPTS)
def unpack_lane(packed, row, L, b):
    """Inverse of :func:`pack_lane`."""
    k = 0
    for i in range(10):
        for j in range(i + 1):
            L[i, j, b] = packed[row, k]
            k += 1
