"""Element -> particle recovery of the displacement gradient H.

P1 gradients are constant per triangle; the particles sit at the nodes, where
the gradient jumps. We recover *H* (a linear quantity) at the nodes and only
then evaluate the nonlinear measures from the recovered ``F = I + H``.
Averaging ``E`` (or ``J``) itself would be wrong: ``E`` is quadratic in ``F``,
so the mean of the element ``E`` differs from ``E`` of the mean ``F`` by the
spread of the element gradients (for a rigid rotation plus noise, averaged E
is biased positive while E of averaged F is not), and ``J`` of an average is
not the average of ``J``.

Recoveries (all take the sorted :class:`~fem_strain.mesh.ReferenceMesh`):

``"adaptive"`` (default)
    A least-squares **cubic** fit of the particle displacements over each
    node's patch (its 2-ring, grown to the 3-ring while it has fewer than
    ``ADAPTIVE_MIN_PATCH = 16`` nodes), differentiated at the node, with a
    per-node **smoothness indicator** that falls back to the area average
    where the patch does not resolve the field:

        rho = sqrt(SS_cubic / SS_linear)

    the RMS residual of the cubic fit relative to that of the linear fit over
    the same patch (both from one Cholesky factorisation of the nested normal
    equations, :mod:`fem_strain.polyfit`). On a resolved field the cubic
    explains what the linear fit misses, so rho is small (below 0.01 in tanh
    bands of half-width 10 spacings, ~1e-4 on the smooth benchmark map);
    across a band only a few spacings wide, or on grain-scale noise, it
    explains little (rho -> 1). Above ``ADAPTIVE_THRESHOLD = 0.15`` (FEM option
    ``smoothness_threshold``) the node
    takes the area average of its element gradients, which never overshoots.
    Where the patch is too small or too flat for a cubic (13 nodes), the fit
    drops to quadratic, then linear (the indicator then compares that fit
    with the linear one), then to the area average.
    Measured (``tests/fem_strain/test_fem.py``, packing and jittered, 8000 particles):
    on tanh shear bands of half-width 2 / 4 / 10 / 20 spacings the H error is
    about 0.5-1.0 / 0.15-0.45 / 0.03-0.07 / 0.01-0.02 x that of area averaging
    (interior / boundary band), where PPR is 1.8-2.7x worse at 2-4 spacings
    and 0.2-0.9x at 10-20; on the smooth nonlinear map the error falls as
    h^3.2-h^3.6 (PPR h^2), 100-300x below PPR's at 3e4 particles. The
    kernel fits eight nodes at a time (see ``_adaptive`` and the README's
    performance section).
    On grain-scale noise the indicator falls back nearly everywhere (the
    result is the area average): use a gauge (``smoothing_length``) there.
``"ppr"``
    Polynomial-preserving recovery (Zhang & Naga 2005): a least-squares
    quadratic fit of the particle displacements over each node's patch (its
    1-ring, grown to the 2-ring where the 1-ring has fewer than 9 nodes, e.g.
    on the boundary), differentiated at the node. Exact for quadratic
    displacement fields, so the gradient error is O(h^2) on smooth fields
    where P1 averaging and OVITO's local linear fit are O(h). Falls back to a
    linear fit, then to the area average, where a patch is too degenerate
    for a quadratic (counted in ``info["recovery_fallbacks"]``).
``"average"``
    Area-weighted average of the element gradients around each node; equals
    the lumped-mass L2 projection. First order.
``"l2"``
    Consistent L2 projection through scikit-fem: the P1 mass matrix assembled
    by ``skfem.asm`` on the mesh, solved with Jacobi-preconditioned CG
    (scikit-fem's direct ``project`` is ~25 s at 1e6 triangles). First order
    at nodes, smoother than ``average``; the slowest option.

Gauge (``smoothing_length`` in metres, or ``smoothing_factor`` in mean
spacings, replaces the recovery): the gradient is recovered over that scale
by a **kernel-weighted least-squares fit** of the displacements over the
particles within the length of the node, with the Wendland C2 kernel
``w = (1 - d/l)^4 (1 + 4 d/l)`` (a smooth coarse-graining kernel of compact
support ``l``; weight 1 at the node, 0 at ``d = l``), cubic where at least
2 particles per coefficient are within the length (else quadratic, then
linear). The particles are collected by a breadth-first search through the
mesh, only through particles within the length, so the gauge does not reach
across a gap, a pore or a concave free surface that the mesh does not span.
The length is the radius of the neighbourhood, as ``lsq``'s ``cutoff``; the
kernel's weights make the effective averaging width smaller (its weighted
RMS radius is 0.37 l, a uniform disk's 0.71 l), so a gauge matches an
``lsq`` cutoff of roughly half its length.
"""
from __future__ import annotations

import numba
import numpy as np

from typing import NamedTuple

from .polyfit import (LANES, N_TERMS, PACKED_TERMS, PAD, accumulate, clear, coefficients, coefficients_lanes,
                      cubic_moments_lane, cubic_rhs_lane, factor_lanes, factor_nested, gather_patch, pack_lane,
                      scale_and_pad, solve_lanes, unpack_lane, wendland_c2, weighted_cubic_moments)
from .numba_config import INLINE_OPTS, NUMBA_OPTS, PARALLEL_OPTS
from .spatial import empty

__all__ = ["RECOVERIES", "ELEMENT_RECOVERIES", "recover", "p1_gradient", "scatter_rows", "area_average", "l2_projection", "patch_recovery", "adaptive_recovery",
           "gauge_recovery", "AdaptiveFactor", "adaptive_factor", "FACTOR_REUSE"]

#: the recoveries of ``fem``'s ``recovery=`` option: name -> description (the first is the default)
RECOVERY_DESCRIPTIONS = {
    "adaptive": "cubic patch fit with a smoothness indicator falling back to the area average in under-resolved "
                "bands",
    "ppr": "quadratic patch fit, 2nd order",
    "average": "area-weighted",
    "l2": "scikit-fem L2 projection",
}
RECOVERIES = tuple(RECOVERY_DESCRIPTIONS)

_MAX_PATCH = 96


@numba.njit(**PARALLEL_OPTS)
def _area_average(He, area, indptr, node_tris):
    n = indptr.shape[0] - 1
    out = np.full((n, 2, 2), np.nan)
    for i in numba.prange(n):
        w = 0.0
        s00 = 0.0
        s01 = 0.0
        s10 = 0.0
        s11 = 0.0
        for p in range(indptr[i], indptr[i + 1]):
            t = node_tris[p]
            a = area[t]
            w += a
            s00 += a * He[t, 0, 0]
            s01 += a * He[t, 0, 1]
            s10 += a * He[t, 1, 0]
            s11 += a * He[t, 1, 1]
        if w > 0.0:
            out[i, 0, 0] = s00 / w
            out[i, 0, 1] = s01 / w
            out[i, 1, 0] = s10 / w
            out[i, 1, 1] = s11 / w
    return out


def scatter_rows(Hs, order):
    """out[order[k]] = Hs[k] for (N, 2, 2) Hs: the sorted nodes back to the caller's order, in parallel (into
    :func:`fem_strain.spatial.empty`).

    A separate pass on purpose: writing through ``order`` inside the recovery kernels
    (random rows from both threads) made the adaptive recovery 0.65 s slower at 1e6."""
    out = empty(Hs.shape)
    _scatter_rows(Hs, order, out)
    return out


@numba.njit(**PARALLEL_OPTS)
def _scatter_rows(Hs, order, out):
    for k in numba.prange(Hs.shape[0]):
        o = order[k]
        out[o, 0, 0] = Hs[k, 0, 0]
        out[o, 0, 1] = Hs[k, 0, 1]
        out[o, 1, 0] = Hs[k, 1, 0]
        out[o, 1, 1] = Hs[k, 1, 1]


def area_average(mesh, He):
    """(N, 2, 2) area-weighted node average of element gradients He (M, 2, 2)."""
    return _area_average(He, mesh.area, mesh.node_indptr, mesh.node_tris)


def l2_projection(mesh, He, *, rtol: float = 1e-10):
    """(N, 2, 2) consistent L2 projection of He onto P1 via scikit-fem's mass matrix."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import cg
    from skfem import Basis, BilinearForm, ElementTriP1, asm
    from skfem.quadrature import get_quadrature

    n = mesh.n_points
    m = mesh.to_skfem()
    # a degree-2 rule integrates the P1 x P1 mass matrix exactly
    basis = Basis(m, ElementTriP1(), quadrature=get_quadrature(m.elem(), 2))

    @BilinearForm
    def mass(u, v, w):
        return u * v

    M = asm(mass, basis).tocsr()
    # int(H_e phi_i) = H_e * area / 3 for each vertex of a P1 triangle
    rhs = np.zeros((n, 4))
    contrib = (He.reshape(-1, 4) * (mesh.area / 3.0)[:, None])
    for k in range(3):
        np.add.at(rhs, mesh.triangles[:, k], contrib)
    # nodes in no triangle have an empty row: pin them to 0 and mark NaN afterwards
    isolated = ~mesh.has_element
    if isolated.any():
        M = M + sp.diags(isolated.astype(float))
    d = M.diagonal()
    P = sp.diags(1.0 / d)
    out = np.empty((n, 4))
    for c in range(4):
        x0 = rhs[:, c] / d
        sol, info = cg(M, rhs[:, c], x0=x0, rtol=rtol, atol=0.0, M=P, maxiter=500)
        out[:, c] = sol
    out[isolated] = np.nan
    return out.reshape(n, 2, 2)


@numba.njit(**NUMBA_OPTS)
def _cholesky_solve(G, r, k, L, y):
    """Solve G a = r (r is (6, 2)) for the leading k x k block in place; False if not SPD enough.

    The pivot test (relative to the largest diagonal entry) rejects patches
    too flat or too small for the fit instead of returning noise.
    """
    scale = 0.0
    for i in range(k):
        scale = max(scale, G[i, i])
    for j in range(k):
        s = G[j, j]
        for p in range(j):
            s -= L[j, p] * L[j, p]
        if s <= 1e-10 * scale:
            return False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, k):
            s = G[i, j]
            for p in range(j):
                s -= L[i, p] * L[j, p]
            L[i, j] = s / L[j, j]
    for c in range(2):
        for i in range(k):
            s = r[i, c]
            for p in range(i):
                s -= L[i, p] * y[p]
            y[i] = s / L[i, i]
        for i in range(k - 1, -1, -1):
            s = y[i]
            for p in range(i + 1, k):
                s -= L[p, i] * r[p, c]
            r[i, c] = s / L[i, i]
    return True


@numba.njit(**INLINE_OPTS)
def _fan(i, lo, hi, tri, node_tris, nxt, prv):
    """The next and previous vertex (CCW) of each of node i's triangles node_tris[lo:hi], into nxt, prv[:hi - lo].

    Selects, not an if-chain of stores: which corner is i is unpredictable, and the branches
    took about half of :func:`node_neighbours`."""
    for p in range(lo, hi):
        t = node_tris[p]
        a = tri[t, 0]
        b = tri[t, 1]
        c = tri[t, 2]
        ia = a == i
        ib = b == i
        nxt[p - lo] = b if ia else (c if ib else a)
        prv[p - lo] = c if ia else (a if ib else b)


@numba.njit(**INLINE_OPTS)
def _is_next(v, m, nxt):
    """True if v is among nxt[:m]; a full scan without an early exit (m is a node's triangle count, ~6):
    the exit branch mispredicted."""
    found = False
    for q in range(m):
        found |= nxt[q] == v
    return found


def _node_neighbours_count_body(tri, indptr, node_tris, n_chunks, ptr, totals, fans):
    """The counting pass of :func:`node_neighbours`: each chunk's running sums of its nodes' distinct
    neighbours into ptr[i + 1], its total into totals[c + 1] (then summed: each chunk's start), its largest
    fan into fans[c]."""
    n = indptr.shape[0] - 1
    ptr[0] = 0
    totals[0] = 0
    for c in numba.prange(n_chunks):
        lo_i = c * n // n_chunks
        hi_i = (c + 1) * n // n_chunks
        max_fan = 0
        for i in range(lo_i, hi_i):
            max_fan = max(max_fan, indptr[i + 1] - indptr[i])
        fans[c] = max_fan
        nxt = np.empty(max_fan, dtype=tri.dtype)
        prv = np.empty(max_fan, dtype=tri.dtype)
        s = 0
        for i in range(lo_i, hi_i):
            lo = indptr[i]
            m = indptr[i + 1] - lo
            _fan(i, lo, lo + m, tri, node_tris, nxt, prv)
            k = m
            for p in range(m):
                k += not _is_next(prv[p], m, nxt)
            s += k
            ptr[i + 1] = s  # the chunk's own running sum; its offset is added in the filling pass
        totals[c + 1] = s
    for c in range(n_chunks):
        totals[c + 1] += totals[c]


def _node_neighbours_fill_body(tri, indptr, node_tris, n_chunks, ptr, totals, fans, idx):
    """The filling pass of :func:`node_neighbours` (after the counting pass, idx of its total size)."""
    n = indptr.shape[0] - 1
    for c in numba.prange(n_chunks):
        lo_i = c * n // n_chunks
        hi_i = (c + 1) * n // n_chunks
        nxt = np.empty(fans[c], dtype=tri.dtype)
        prv = np.empty(fans[c], dtype=tri.dtype)
        # a node's list starts where the one before it ended: the chunk's first at the earlier chunks' total
        k = totals[c]
        before = 0  # the chunk's running sum up to the node before
        for i in range(lo_i, hi_i):
            lo = indptr[i]
            m = indptr[i + 1] - lo
            count = ptr[i + 1] - before  # the counting pass's distinct neighbours of i
            before = ptr[i + 1]
            _fan(i, lo, lo + m, tri, node_tris, nxt, prv)
            for p in range(m):
                idx[k + p] = nxt[p]
            k += m
            if count > m:
                # a boundary fan (rare: a well-predicted branch): its previous vertices that are no next
                # vertex; an interior fan has none, and its m * m membership tests are not run again
                for p in range(m):
                    v = prv[p]
                    if not _is_next(v, m, nxt):
                        idx[k] = v
                        k += 1
            ptr[i + 1] += totals[c]  # the chunk's own entries: no other chunk reads them


_nb_count = numba.njit(**PARALLEL_OPTS)(_node_neighbours_count_body)
_nb_fill = numba.njit(**PARALLEL_OPTS)(_node_neighbours_fill_body)
_nb_count_serial = numba.njit(**NUMBA_OPTS)(_node_neighbours_count_body)
_nb_fill_serial = numba.njit(**NUMBA_OPTS)(_node_neighbours_fill_body)


def node_neighbours(tri, indptr, node_tris, n_chunks, *, serial=False):
    """CSR of the distinct mesh neighbours of each node: (nb_ptr (N+1,) int64, nb_idx of tri's dtype), over
    n_chunks contiguous chunks (the same arrays for any count; ``serial``: one thread, the tests' twin).

    In a planar triangulation with consistently oriented (CCW) triangles each
    directed edge i -> j belongs to at most one triangle, so the "next"
    vertices of i's triangles are already distinct; a "previous" vertex adds a
    neighbour only on the boundary of the fan. Each node's list: the next vertices
    in the order of its triangles, then those previous vertices in the same order.
    Each node's fan is read into a small per-thread buffer (no per-triangle-corner
    temporaries: they were 48 MB at 1e6 nodes and half of this kernel's time), no set;
    a counting pass, then a filling pass. Both arrays from :func:`fem_strain.spatial.empty` (nb_idx between
    the passes).
    """
    n = indptr.shape[0] - 1
    ptr = empty(n + 1, np.int64)
    totals = np.zeros(n_chunks + 1, dtype=np.int64)
    fans = np.empty(n_chunks, dtype=np.int64)  # each chunk's largest fan, for both passes' buffers
    (_nb_count_serial if serial else _nb_count)(tri, indptr, node_tris, n_chunks, ptr, totals, fans)
    idx = empty(int(totals[n_chunks]), tri.dtype)
    (_nb_fill_serial if serial else _nb_fill)(tri, indptr, node_tris, n_chunks, ptr, totals, fans, idx)
    return ptr, idx


def node_neighbours_serial(tri, indptr, node_tris, n_chunks):
    """:func:`node_neighbours` on one thread."""
    return node_neighbours(tri, indptr, node_tris, n_chunks, serial=True)


@numba.njit(**NUMBA_OPTS)
def _grow_patch(i, nb_ptr, nb_idx, min_rings, max_rings, min_patch, cap, stamp, patch):
    """Node i and its mesh rings: at least ``min_rings``, more (up to ``max_rings``) while fewer than ``min_patch`` nodes.

    stamp[j] == i marks j as already in node i's patch (no clearing between
    nodes). Returns the patch size (capped at ``cap``; patch needs room for
    ``cap`` + the largest node degree). A neighbour list that cannot overflow
    the cap is added without a branch per neighbour (every neighbour is
    written at the end, the count advances only for new ones): about half of
    the 2-ring's candidates are repeats, and the branch mispredicted.
    """
    n_patch = 1
    patch[0] = i
    stamp[i] = i
    lo = 0
    hi = 1
    for ring in range(max_rings):
        if ring >= min_rings and n_patch >= min_patch:
            break
        for q in range(lo, hi):
            jq = patch[q]
            start = nb_ptr[jq]
            stop = nb_ptr[jq + 1]
            if n_patch + (stop - start) <= cap:
                for p in range(start, stop):
                    j = nb_idx[p]
                    patch[n_patch] = j
                    fresh = stamp[j] != i
                    stamp[j] = i
                    n_patch += fresh
            else:
                for p in range(start, stop):
                    j = nb_idx[p]
                    if stamp[j] != i and n_patch < cap:
                        stamp[j] = i
                        patch[n_patch] = j
                        n_patch += 1
        lo = hi
        hi = n_patch
    return n_patch


@numba.njit(**INLINE_OPTS)
def p1_gradient(X, x, a, b, c):
    """P1 displacement gradient (h00, h01, h10, h11) of the CCW triangle (a, b, c) from reference / current
    positions X, x (N, 2): H = dU D^-1, D the reference edge vectors as columns. Edge differences of
    neighbouring positions keep all digits for large offsets. The one P1 formula of the package
    (``methods.fem.p1_gradients`` and the fits' fallback)."""
    X1 = X[b, 0] - X[a, 0]
    Y1 = X[b, 1] - X[a, 1]
    X2 = X[c, 0] - X[a, 0]
    Y2 = X[c, 1] - X[a, 1]
    u1 = (x[b, 0] - x[a, 0]) - X1
    v1 = (x[b, 1] - x[a, 1]) - Y1
    u2 = (x[c, 0] - x[a, 0]) - X2
    v2 = (x[c, 1] - x[a, 1]) - Y2
    det = X1 * Y2 - X2 * Y1
    inv = 1.0 / det
    # D^-1 = [[Y2, -X2], [-Y1, X1]] / det
    return ((u1 * Y2 - u2 * Y1) * inv, (-u1 * X2 + u2 * X1) * inv,
            (v1 * Y2 - v2 * Y1) * inv, (-v1 * X2 + v2 * X1) * inv)


@numba.njit(**INLINE_OPTS)
def _node_average(i, X, x, tri, indptr, node_tris, area, out):
    """Area average of the P1 gradients of the triangles around node i, written to out[i].

    The fits' fallback. Each triangle's gradient is evaluated here (:func:`p1_gradient`, the bits of
    ``p1_gradients``), so the fits need no (M, 2, 2) array of element gradients: a fallback node is a few
    % of the nodes on a resolved field."""
    w = 0.0
    h00 = h01 = h10 = h11 = 0.0
    for p in range(indptr[i], indptr[i + 1]):
        t = node_tris[p]
        g00, g01, g10, g11 = p1_gradient(X, x, tri[t, 0], tri[t, 1], tri[t, 2])
        a = area[t]
        w += a
        h00 += a * g00
        h01 += a * g01
        h10 += a * g10
        h11 += a * g11
    out[i, 0, 0] = h00 / w
    out[i, 0, 1] = h01 / w
    out[i, 1, 0] = h10 / w
    out[i, 1, 1] = h11 / w


@numba.njit(**NUMBA_OPTS)
def _fit_node(i, X, x, nb_ptr, nb_idx, min_patch, stamp, patch, G, r, r6, L, y):
    """Quadratic (else linear) LS fit of the displacements x - X over node i's patch; returns (h00, h01, h10, h11,
    level)."""
    # stamp[j] == i marks j as already in node i's patch (no clearing between nodes)
    n_patch = 1
    patch[0] = i
    stamp[i] = i
    for p in range(nb_ptr[i], nb_ptr[i + 1]):
        j = nb_idx[p]
        if n_patch < patch.shape[0]:
            stamp[j] = i
            patch[n_patch] = j
            n_patch += 1
    if n_patch < min_patch:
        n1 = n_patch
        for q in range(1, n1):
            jq = patch[q]
            for p in range(nb_ptr[jq], nb_ptr[jq + 1]):
                j = nb_idx[p]
                if stamp[j] != i and n_patch < patch.shape[0]:
                    stamp[j] = i
                    patch[n_patch] = j
                    n_patch += 1
    # local coordinates scaled to the patch size keep G well scaled for any units
    h = 0.0
    for q in range(1, n_patch):
        j = patch[q]
        dx = X[j, 0] - X[i, 0]
        dy = X[j, 1] - X[i, 1]
        h = max(h, dx * dx + dy * dy)
    h = np.sqrt(h)
    # normal equations of the basis (1, dx, dy, dx^2, dx dy, dy^2), accumulated in
    # scalars (registers) rather than arrays: this loop is the recovery's hot spot
    g00 = g01 = g02 = g03 = g04 = g05 = 0.0
    g11 = g12 = g13 = g14 = g15 = 0.0
    g22 = g23 = g24 = g25 = 0.0
    g33 = g34 = g35 = 0.0
    g44 = g45 = 0.0
    g55 = 0.0
    a0 = a1 = a2 = a3 = a4 = a5 = 0.0
    b0 = b1 = b2 = b3 = b4 = b5 = 0.0
    xi = X[i, 0]
    yi = X[i, 1]
    ui = x[i, 0] - xi
    vi = x[i, 1] - yi
    inv_h = 1.0 / h
    for q in range(n_patch):
        j = patch[q]
        dx = (X[j, 0] - xi) * inv_h
        dy = (X[j, 1] - yi) * inv_h
        u0 = (x[j, 0] - X[j, 0]) - ui
        u1 = (x[j, 1] - X[j, 1]) - vi
        xx = dx * dx
        xy = dx * dy
        yy = dy * dy
        g00 += 1.0
        g01 += dx
        g02 += dy
        g03 += xx
        g04 += xy
        g05 += yy
        g13 += xx * dx
        g14 += xx * dy
        g15 += xy * dy
        g25 += yy * dy
        g33 += xx * xx
        g34 += xx * xy
        g35 += xx * yy
        g45 += xy * yy
        g55 += yy * yy
        a0 += u0
        a1 += dx * u0
        a2 += dy * u0
        a3 += xx * u0
        a4 += xy * u0
        a5 += yy * u0
        b0 += u1
        b1 += dx * u1
        b2 += dy * u1
        b3 += xx * u1
        b4 += xy * u1
        b5 += yy * u1
    # the moment matrix has repeated entries (e.g. <dx dx> = G[1,1] = G[0,3])
    g11 = g03
    g12 = g04
    g22 = g05
    g23 = g14
    g24 = g15
    g44 = g35
    G[0, 0], G[0, 1], G[0, 2], G[0, 3], G[0, 4], G[0, 5] = g00, g01, g02, g03, g04, g05
    G[1, 1], G[1, 2], G[1, 3], G[1, 4], G[1, 5] = g11, g12, g13, g14, g15
    G[2, 2], G[2, 3], G[2, 4], G[2, 5] = g22, g23, g24, g25
    G[3, 3], G[3, 4], G[3, 5] = g33, g34, g35
    G[4, 4], G[4, 5] = g44, g45
    G[5, 5] = g55
    for a in range(6):
        for b in range(a):
            G[a, b] = G[b, a]
    r[0, 0], r[1, 0], r[2, 0], r[3, 0], r[4, 0], r[5, 0] = a0, a1, a2, a3, a4, a5
    r[0, 1], r[1, 1], r[2, 1], r[3, 1], r[4, 1], r[5, 1] = b0, b1, b2, b3, b4, b5
    # explicit loops and typed block sizes, not ``r6[:, :] = r`` and literal 6 / 3: numba
    # compiles a broadcasting error path for the slice copy and one _cholesky_solve per
    # literal (about 8 s of a cold first run)
    if n_patch >= 7:
        for a in range(6):
            r6[a, 0] = r[a, 0]
            r6[a, 1] = r[a, 1]
        if _cholesky_solve(G, r6, np.int64(6), L, y):
            return r6[1, 0] / h, r6[2, 0] / h, r6[1, 1] / h, r6[2, 1] / h, 0
    if n_patch >= 3 and _cholesky_solve(G, r, np.int64(3), L, y):
        return r[1, 0] / h, r[2, 0] / h, r[1, 1] / h, r[2, 1] / h, 1
    return 0.0, 0.0, 0.0, 0.0, 2


@numba.njit(**PARALLEL_OPTS)
def _ppr(X, x, nb_ptr, nb_idx, indptr, node_tris, tri, area, min_patch, n_chunks):
    n = X.shape[0]
    out = np.full((n, 2, 2), np.nan)
    level = np.zeros(n, dtype=np.int8)
    # one contiguous chunk per thread, each with its own work arrays and stamp array
    stamps = np.full((n_chunks, n), -1, dtype=np.int64)
    for c in numba.prange(n_chunks):
        stamp = stamps[c]
        patch = np.empty(_MAX_PATCH, dtype=np.int64)
        G = np.empty((6, 6))
        r = np.empty((6, 2))
        r6 = np.empty((6, 2))
        L = np.empty((6, 6))
        y = np.empty(6)
        lo = c * n // n_chunks
        hi = (c + 1) * n // n_chunks
        for i in range(lo, hi):
            if indptr[i + 1] == indptr[i]:
                continue
            h00, h01, h10, h11, lev = _fit_node(i, X, x, nb_ptr, nb_idx, min_patch, stamp, patch, G, r, r6, L, y)
            level[i] = lev
            if lev == 2:
                # degenerate patch: fall back to the area average of the element gradients
                _node_average(i, X, x, tri, indptr, node_tris, area, out)
                continue
            out[i, 0, 0] = h00
            out[i, 0, 1] = h01
            out[i, 1, 0] = h10
            out[i, 1, 1] = h11
    return out, level


def mesh_neighbours(mesh):
    """Distinct-neighbour CSR of the mesh nodes, built once and kept on the (cached) mesh."""
    nb = getattr(mesh, "_neighbours", None)
    if nb is None:
        nb = node_neighbours(mesh.triangles, mesh.node_indptr, mesh.node_tris,
                             max(1, min(numba.get_num_threads(), mesh.n_points)))
        mesh._neighbours = nb
    return nb


def patch_recovery(mesh, x, *, min_patch: int = 9):
    """(N, 2, 2) PPR gradient at the nodes from the sorted current positions x (N, 2) (``x[k]`` of
    ``mesh.points[k]``).

    The patch is the node and its mesh neighbours, grown by the neighbours'
    neighbours while it has fewer than ``min_patch`` nodes (so, in practice,
    the 2-ring: ~19 nodes inside, fewer on the boundary).
    Returns (H, level) with level (N,) int8: 0 quadratic, 1 linear, 2 area average.
    """
    nb_ptr, nb_idx = mesh_neighbours(mesh)
    n_chunks = max(1, min(numba.get_num_threads(), mesh.n_points))
    return _ppr(mesh.points, x, nb_ptr, nb_idx, mesh.node_indptr, mesh.node_tris, mesh.triangles, mesh.area,
                min_patch, n_chunks)


#: adaptive recovery: patch of at least 2 rings, grown to 3 while it has fewer than this many nodes
ADAPTIVE_MIN_PATCH = 16
#: adaptive recovery: the smoothness indicator above which a node falls back to the area average
ADAPTIVE_THRESHOLD = 0.15
_MAX_ADAPTIVE_PATCH = 192
#: gauge fit: polynomial degree (lowered where the particles within the length do not support it)
GAUGE_DEGREE = 3
#: gauge fit: at least this many particles per coefficient for a fit of a given degree
_GAUGE_MIN_PER_TERM = 2
#: gauge fit: pivot tolerance of the weighted normal equations (outer particles have small weights)
_GAUGE_TOL = 1e-7
_FIT_TOL = 1e-10


@numba.njit(**NUMBA_OPTS)
def _finish_lanes(node, n_lanes, okf, res, su, inv_h, threshold, L, y, kdf, coef, dinv,
                  X, x, tri, indptr, node_tris, area, out, level, indicator):
    """The adaptive decision and output of a batch of fitted nodes (factored and solved lanes)."""
    for b in range(n_lanes):
        i = node[b]
        ok = okf[b]
        deg = 3 if ok >= 10 else (2 if ok >= 6 else (1 if ok >= 3 else 0))
        kdf[b] = 0.0
        if deg == 0:
            _node_average(i, X, x, tri, indptr, node_tris, area, out)
            level[i] = 3
            continue
        # smoothness indicator: RMS residual of the highest fit relative to the linear fit's;
        # a patch linear to 1e-6 of its displacement variation is smooth (below that the
        # residuals, differences of sums of squares, are rounding)
        rho = 0.0
        if deg > 1 and res[1, b] > 1e-12 * (su[0, b] + su[1, b]):
            rho = np.sqrt(res[deg, b] / res[1, b])
        if indicator.shape[0] > 0:  # an empty array: not asked for (the default path reads only H and level)
            indicator[i] = rho
        if rho > threshold:
            _node_average(i, X, x, tri, indptr, node_tris, area, out)
            level[i] = 4
            continue
        kdf[b] = N_TERMS[deg]
        level[i] = 3 - deg
    coefficients_lanes(L, y, kdf, coef, dinv)
    for b in range(n_lanes):
        if kdf[b] > 0.0:
            i = node[b]
            out[i, 0, 0] = coef[1, 0, b] * inv_h[b]
            out[i, 0, 1] = coef[2, 0, b] * inv_h[b]
            out[i, 1, 0] = coef[1, 1, b] * inv_h[b]
            out[i, 1, 1] = coef[2, 1, b] * inv_h[b]


@numba.njit(**NUMBA_OPTS)
def _lane_work():
    """Work arrays of one thread's batches: G, r, su, L, y, res, coef, dinv (lane last) and per-lane kf, okf,
    kdf, inv_h, node, scale, live. L starts as unit factors: the lane kernels run all LANES lanes, and a
    lane no node has used yet must hold finite numbers."""
    L = np.zeros((10, 10, LANES))
    for a in range(10):
        L[a, a, :] = 1.0
    return (np.zeros((10, 10, LANES)), np.zeros((10, 2, LANES)), np.zeros((2, LANES)), L,
            np.zeros((10, 2, LANES)), np.zeros((4, LANES)), np.zeros((10, 2, LANES)), np.zeros(LANES),
            np.zeros(LANES), np.zeros(LANES), np.zeros(LANES), np.zeros(LANES, dtype=np.int64), np.zeros(LANES),
            np.zeros(LANES), np.ones((10, LANES)))


@numba.njit(**NUMBA_OPTS)
def _patch_buffer(nb_ptr):
    """One thread's patch buffer for :func:`_grow_patch`: room for the cap plus the largest node degree."""
    max_degree = 0
    for i in range(nb_ptr.shape[0] - 1):
        max_degree = max(max_degree, nb_ptr[i + 1] - nb_ptr[i])
    return np.empty(_MAX_ADAPTIVE_PATCH + max_degree, dtype=np.int64)


@numba.njit(**NUMBA_OPTS)
def _offset_work():
    """One thread's gathered-offset buffers px, py, pu, pv (:func:`fem_strain.polyfit.gather_patch`)."""
    m = _MAX_ADAPTIVE_PATCH + PAD
    return np.empty(m), np.empty(m), np.empty(m), np.empty(m)


@numba.njit(**NUMBA_OPTS)
def _fit_terms(n_patch):
    """Terms of the patch's fit: a cubic needs 10 coefficients, so ask for a few more points than that."""
    return 10.0 if n_patch >= 13 else (6.0 if n_patch >= 7 else 3.0)


@numba.njit(**PARALLEL_OPTS)
def _adaptive(X, x, nb_ptr, nb_idx, indptr, node_tris, tri, area, min_patch, threshold, stamps, want_indicator, out):
    """The adaptive recovery over contiguous chunks of nodes, one per row of ``stamps`` (n_chunks, N), any contents
    (each chunk fills its own row with -1, see :func:`_stamps`). H goes into ``out`` (N, 2, 2), any contents
    (each chunk sets its rows; :func:`fem_strain.spatial.empty` makes it). Returns
    (out, level, indicator); the indicator is an empty array unless ``want_indicator`` (8 B per node of fresh
    pages nobody reads otherwise).

    Nodes go through in batches of LANES: each node's patch is grown and gathered and its
    moments summed into its lane, then the batch is factored and solved together
    (:mod:`fem_strain.polyfit`'s lane kernels, the arithmetic of ``factor_nested`` per lane).
    """
    n = X.shape[0]
    n_chunks = stamps.shape[0]
    level = np.empty(n, dtype=np.int8)
    indicator = np.empty(n if want_indicator else 0)
    for c in numba.prange(n_chunks):
        stamp = stamps[c]
        stamp[:] = -1
        # the chunk's rows and its stamp row first touched by its own thread (np.full would write all
        # of them, 41 B per node and fresh pages, in one thread before the loop)
        for j in range(c * n // n_chunks, (c + 1) * n // n_chunks):
            out[j, 0, 0] = np.nan
            out[j, 0, 1] = np.nan
            out[j, 1, 0] = np.nan
            out[j, 1, 1] = np.nan
            level[j] = 0
            if want_indicator:
                indicator[j] = np.nan
        patch = _patch_buffer(nb_ptr)
        px, py, pu, pv = _offset_work()
        G, r, su, L, y, res, coef, kf, okf, kdf, inv_h, node, scale, live, dinv = _lane_work()
        i = c * n // n_chunks
        hi = (c + 1) * n // n_chunks
        while i < hi:
            nl = 0
            while nl < LANES and i < hi:
                if indptr[i + 1] == indptr[i]:
                    i += 1
                    continue
                n_patch = _grow_patch(i, nb_ptr, nb_idx, 2, 3, min_patch, _MAX_ADAPTIVE_PATCH, stamp, patch)
                hmax = gather_patch(i, X, x, patch, 0, n_patch, px, py, pu, pv)
                node[nl] = i
                kf[nl] = _fit_terms(n_patch)
                inv_h[nl] = 0.0
                if hmax > 0.0 and n_patch >= 3:
                    inv_h[nl] = 1.0 / hmax
                    # the 10 x 10 sums hold the smaller fits' as leading blocks
                    n_pad = scale_and_pad(px, py, pu, pv, n_patch, inv_h[nl])
                    cubic_moments_lane(px, py, n_pad, n_patch, G, nl)
                    cubic_rhs_lane(px, py, pu, pv, n_pad, r, su, nl)
                else:
                    kf[nl] = 0.0  # no fit: the lane factors nothing and falls back to the area average
                nl += 1
                i += 1
            if nl == 0:
                break
            factor_lanes(G, kf, L, okf, _FIT_TOL, nl, scale, live)
            solve_lanes(L, r, su, okf, nl, y, res, dinv)
            _finish_lanes(node, nl, okf, res, su, inv_h, threshold, L, y, kdf, coef, dinv,
                          X, x, tri, indptr, node_tris, area, out, level, indicator)
    return out, level, indicator


@numba.njit(**PARALLEL_OPTS)
def _adaptive_patch_sizes(nb_ptr, nb_idx, indptr, min_patch, stamps):
    """(N,) size of each node's adaptive patch (0 for nodes in no triangle)."""
    n = indptr.shape[0] - 1
    n_chunks = stamps.shape[0]
    sizes = np.zeros(n, dtype=np.int64)
    for c in numba.prange(n_chunks):
        stamp = stamps[c]
        stamp[:] = -1
        patch = _patch_buffer(nb_ptr)
        for i in range(c * n // n_chunks, (c + 1) * n // n_chunks):
            if indptr[i + 1] > indptr[i]:
                sizes[i] = _grow_patch(i, nb_ptr, nb_idx, 2, 3, min_patch, _MAX_ADAPTIVE_PATCH, stamp, patch)
    return sizes


@numba.njit(**PARALLEL_OPTS)
def _adaptive_factor(X, nb_ptr, nb_idx, indptr, min_patch, stamps, patch_ptr, patch_idx, packed, fit_ok, fit_inv_h):
    """The displacement-independent half of :func:`_adaptive`, kept per node: the patch (into patch_idx at
    patch_ptr), the Cholesky factor of its normal matrix (packed rows), the number of terms factored and 1 / h."""
    n = X.shape[0]
    n_chunks = stamps.shape[0]
    for c in numba.prange(n_chunks):
        stamp = stamps[c]
        stamp[:] = -1
        patch = _patch_buffer(nb_ptr)
        px, py, pu, pv = _offset_work()
        G, r, su, L, y, res, coef, kf, okf, kdf, inv_h, node, scale, live, dinv = _lane_work()
        i = c * n // n_chunks
        hi = (c + 1) * n // n_chunks
        while i < hi:
            nl = 0
            while nl < LANES and i < hi:
                if indptr[i + 1] == indptr[i]:
                    i += 1
                    continue
                n_patch = _grow_patch(i, nb_ptr, nb_idx, 2, 3, min_patch, _MAX_ADAPTIVE_PATCH, stamp, patch)
                for q in range(n_patch):
                    patch_idx[patch_ptr[i] + q] = patch[q]
                hmax = gather_patch(i, X, X, patch, 0, n_patch, px, py, pu, pv)
                node[nl] = i
                kf[nl] = _fit_terms(n_patch)
                inv_h[nl] = 0.0
                if hmax > 0.0 and n_patch >= 3:
                    inv_h[nl] = 1.0 / hmax
                    n_pad = scale_and_pad(px, py, pu, pv, n_patch, inv_h[nl])
                    cubic_moments_lane(px, py, n_pad, n_patch, G, nl)
                else:
                    kf[nl] = 0.0
                nl += 1
                i += 1
            if nl == 0:
                break
            factor_lanes(G, kf, L, okf, _FIT_TOL, nl, scale, live)
            for b in range(nl):
                pack_lane(L, b, packed, node[b])
                fit_ok[node[b]] = okf[b]
                fit_inv_h[node[b]] = inv_h[b]


@numba.njit(**PARALLEL_OPTS)
def _adaptive_reuse(X, x, patch_ptr, patch_idx, packed, fit_ok, fit_inv_h, indptr, node_tris, tri, area, threshold,
                    n_chunks, want_indicator, out):
    """:func:`_adaptive` from a kept factor (:func:`_adaptive_factor`): only the right-hand sides are summed,
    then the same solve and decision; identical results. ``out`` (N, 2, 2) NaN on entry (the nodes in no
    triangle keep it)."""
    n = X.shape[0]
    level = np.zeros(n, dtype=np.int8)
    indicator = np.full(n if want_indicator else 0, np.nan)
    for c in numba.prange(n_chunks):
        px, py, pu, pv = _offset_work()
        G, r, su, L, y, res, coef, kf, okf, kdf, inv_h, node, scale, live, dinv = _lane_work()
        i = c * n // n_chunks
        hi = (c + 1) * n // n_chunks
        while i < hi:
            nl = 0
            while nl < LANES and i < hi:
                if indptr[i + 1] == indptr[i]:
                    i += 1
                    continue
                start = patch_ptr[i]
                n_patch = patch_ptr[i + 1] - start
                gather_patch(i, X, x, patch_idx, start, n_patch, px, py, pu, pv)
                node[nl] = i
                okf[nl] = fit_ok[i]
                inv_h[nl] = fit_inv_h[i]
                if inv_h[nl] > 0.0:
                    n_pad = scale_and_pad(px, py, pu, pv, n_patch, inv_h[nl])
                    cubic_rhs_lane(px, py, pu, pv, n_pad, r, su, nl)
                unpack_lane(packed, i, L, nl)
                nl += 1
                i += 1
            if nl == 0:
                break
            solve_lanes(L, r, su, okf, nl, y, res, dinv)
            _finish_lanes(node, nl, okf, res, su, inv_h, threshold, L, y, kdf, coef, dinv,
                          X, x, tri, indptr, node_tris, area, out, level, indicator)
    return out, level, indicator


def _stamps(n_chunks: int, n: int) -> np.ndarray:
    """Per-chunk patch stamps (n_chunks, n), int32 while node indices fit, not initialised: each kernel
    that takes them (``_adaptive``, ``_adaptive_patch_sizes``, ``_adaptive_factor``) fills its chunk's row
    with -1 in that chunk's thread, so the fresh pages are touched by both threads, not by numpy in one."""
    return np.empty((n_chunks, n), dtype=np.int32 if n < 2**31 - 1 else np.int64)


class AdaptiveFactor(NamedTuple):
    """What the adaptive recovery's fit keeps of a mesh: everything that does not depend on the displacements.

    The normal matrix of a node's cubic fit depends only on the reference positions of its patch, so its
    Cholesky factor serves every frame of a series against one reference; a frame then only sums the
    right-hand sides and solves (:func:`_adaptive_reuse`). About 530 B per node (the factor is 55 float64).
    """

    min_patch: int
    patch_ptr: np.ndarray  # (N + 1,) int64
    patch_idx: np.ndarray  # (patch_ptr[-1],) the patches, in the order the cold path grows them
    packed: np.ndarray  # (N, 55) lower triangles of the factors, row by row
    fit_ok: np.ndarray  # (N,) int8 terms factored (0: no fit)
    inv_h: np.ndarray  # (N,) 1 / patch radius (0: no fit)


#: attribute of the (cached) ReferenceMesh that holds its AdaptiveFactor
FACTOR_ATTRIBUTE = "_adaptive_factor"


def adaptive_factor(mesh, *, min_patch: int = ADAPTIVE_MIN_PATCH, keep: bool = True):
    """The :class:`AdaptiveFactor` of ``mesh``: the kept one, else built now.

    keep=True: build it only if the mesh is in the mesh cache and the factor fits in the cache's byte
    budget next to it (other meshes are evicted first, least recently used); it is then kept on the mesh
    and counted in :func:`fem_strain.mesh.mesh_cache_info`. Returns None when it would not be kept.
    keep=False: build and return it without keeping it.
    """
    from .mesh import attach_to_cached_mesh, cached_mesh_has_room

    factor = getattr(mesh, FACTOR_ATTRIBUTE, None)
    if factor is not None and factor.min_patch == min_patch:
        return factor
    nb_ptr, nb_idx = mesh_neighbours(mesh)
    n = mesh.n_points
    n_chunks = max(1, min(numba.get_num_threads(), n))
    sizes = _adaptive_patch_sizes(nb_ptr, nb_idx, mesh.node_indptr, min_patch, _stamps(n_chunks, n))
    patch_ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(sizes, out=patch_ptr[1:])
    del sizes
    idx_dtype = mesh.triangles.dtype
    nbytes = patch_ptr.nbytes + int(patch_ptr[-1]) * np.dtype(idx_dtype).itemsize + n * (PACKED_TERMS * 8 + 1 + 8)
    if keep and not cached_mesh_has_room(mesh, nbytes):
        return None
    patch_idx = np.empty(int(patch_ptr[-1]), dtype=idx_dtype)
    packed = np.zeros((n, PACKED_TERMS))
    fit_ok = np.zeros(n, dtype=np.int8)
    inv_h = np.zeros(n)
    _adaptive_factor(mesh.points, nb_ptr, nb_idx, mesh.node_indptr, min_patch, _stamps(n_chunks, n), patch_ptr,
                     patch_idx, packed, fit_ok, inv_h)
    factor = AdaptiveFactor(int(min_patch), patch_ptr, patch_idx, packed, fit_ok, inv_h)
    if keep:
        attach_to_cached_mesh(mesh, FACTOR_ATTRIBUTE, factor)
    return factor


def adaptive_recovery(mesh, x, *, threshold: float = ADAPTIVE_THRESHOLD, min_patch: int = ADAPTIVE_MIN_PATCH,
                      factor=None, indicator: bool = True):
    """(N, 2, 2) adaptive recovery at the nodes from the sorted current positions x (N, 2) (``x[k]`` of
    ``mesh.points[k]``; the displacements ``x - X`` are formed in the kernel, no (N, 2) array of them); see the
    module docstring.

    Returns (H, level, indicator): level (N,) int8 0 cubic, 1 quadratic,
    2 linear fit, 3 area average (degenerate patch), 4 area average (indicator
    above ``threshold``); indicator (N,) the smoothness indicator (NaN where
    no fit was made; None if ``indicator=False``, which spares its array). ``factor``: an :class:`AdaptiveFactor` of this mesh and
    ``min_patch`` (:func:`adaptive_factor`): the same results, only the
    right-hand sides are summed.
    """
    n_chunks = max(1, min(numba.get_num_threads(), mesh.n_points))
    if factor is not None:
        if factor.min_patch != min_patch or factor.patch_ptr.shape[0] != mesh.n_points + 1:
            raise ValueError("the AdaptiveFactor was built for another mesh or min_patch")
        H, level, ind = _adaptive_reuse(mesh.points, x, factor.patch_ptr, factor.patch_idx, factor.packed,
                                        factor.fit_ok, factor.inv_h, mesh.node_indptr, mesh.node_tris, mesh.triangles,
                                        mesh.area, float(threshold), n_chunks, bool(indicator),
                                        np.full((mesh.n_points, 2, 2), np.nan))
    else:
        nb_ptr, nb_idx = mesh_neighbours(mesh)
        H, level, ind = _adaptive(mesh.points, x, nb_ptr, nb_idx, mesh.node_indptr, mesh.node_tris, mesh.triangles,
                                  mesh.area, min_patch, float(threshold), _stamps(n_chunks, mesh.n_points),
                                  bool(indicator), empty((mesh.n_points, 2, 2)))
    return H, level, (ind if indicator else None)


@numba.njit(**PARALLEL_OPTS)
def _gauge(X, x, U, nb_ptr, nb_idx, indptr, node_tris, tri, area, length, degree, n_chunks):
    n = X.shape[0]
    out = np.full((n, 2, 2), np.nan)
    level = np.zeros(n, dtype=np.int8)
    count = np.zeros(n, dtype=np.int64)
    stamps = np.full((n_chunks, n), -1, dtype=np.int64)
    queues = np.empty((n_chunks, n), dtype=np.int64)
    r2max = length * length
    inv_l = 1.0 / length
    kmax = N_TERMS[degree]
    for c in numba.prange(n_chunks):
        stamp = stamps[c]
        queue = queues[c]
        G = np.empty((10, 10))
        r = np.empty((10, 2))
        su = np.empty(2)
        pv = np.empty(10)
        L = np.empty((10, 10))
        y = np.empty((10, 2))
        res = np.empty(4)
        coef = np.empty((10, 2))
        lo = c * n // n_chunks
        hi = (c + 1) * n // n_chunks
        for i in range(lo, hi):
            if indptr[i + 1] == indptr[i]:
                continue
            # breadth-first search through the mesh, only through nodes within the length:
            # the gauge does not reach across a gap, a pore or a concave free surface
            queue[0] = i
            stamp[i] = i
            head = 0
            tail = 1
            while head < tail:
                j = queue[head]
                head += 1
                for p in range(nb_ptr[j], nb_ptr[j + 1]):
                    m = nb_idx[p]
                    if stamp[m] == i:
                        continue
                    stamp[m] = i
                    ex = X[m, 0] - X[i, 0]
                    ey = X[m, 1] - X[i, 1]
                    if ex * ex + ey * ey < r2max:
                        queue[tail] = m
                        tail += 1
            count[i] = tail
            if kmax == 10:
                weighted_cubic_moments(X, U, i, queue, tail, inv_l, G, r, su)
            else:
                clear(G, r, su, kmax)
                for q in range(tail):
                    j = queue[q]
                    dx = (X[j, 0] - X[i, 0]) * inv_l
                    dy = (X[j, 1] - X[i, 1]) * inv_l
                    accumulate(G, r, su, pv, kmax, dx, dy, wendland_c2(np.sqrt(dx * dx + dy * dy)),
                               U[j, 0] - U[i, 0], U[j, 1] - U[i, 1])
            # a fit of degree d only with a comfortable surplus of particles over its coefficients
            d = degree
            while d > 1 and tail < _GAUGE_MIN_PER_TERM * N_TERMS[d]:
                d -= 1
            ok = factor_nested(G, r, su, N_TERMS[d], L, y, res, _GAUGE_TOL) if tail >= 3 else 0
            while d >= 1 and ok < N_TERMS[d]:
                d -= 1
            if d == 0:
                _node_average(i, X, x, tri, indptr, node_tris, area, out)
                level[i] = 3
                continue
            coefficients(L, y, N_TERMS[d], coef)
            out[i, 0, 0] = coef[1, 0] * inv_l
            out[i, 0, 1] = coef[2, 0] * inv_l
            out[i, 1, 0] = coef[1, 1] * inv_l
            out[i, 1, 1] = coef[2, 1] * inv_l
            level[i] = 3 - d
    return out, level, count


def gauge_recovery(mesh, x, length: float, degree: int = GAUGE_DEGREE):
    """(N, 2, 2) gradient over the gauge ``length`` (m): Wendland-weighted quadratic LS fit over mesh-connected particles.

    Returns (H, level, count): level 1 quadratic, 2 linear, 3 area average
    (fewer than 3 usable particles); count (N,) particles within the length.
    """
    nb_ptr, nb_idx = mesh_neighbours(mesh)
    n_chunks = max(1, min(numba.get_num_threads(), mesh.n_points))
    U = x - mesh.points  # the weighted moments take displacements (fem_strain.polyfit, shared with fd)
    return _gauge(mesh.points, x, U, nb_ptr, nb_idx, mesh.node_indptr, mesh.node_tris, mesh.triangles, mesh.area,
                  float(length), int(degree), n_chunks)


def _level_counts(level, names):
    return {name: int((level == k).sum()) for k, name in names.items()}


#: ``factor_reuse`` values of the FEM path (see :func:`recover`)
FACTOR_REUSE = ("auto", "always", "off")


def recover(name: str, mesh, x, He, *, smoothing_length=None, threshold=ADAPTIVE_THRESHOLD, gauge_degree=GAUGE_DEGREE,
            factor_reuse="off", mesh_reused=False):
    """Dispatch; returns (H_nodes (N, 2, 2) in the mesh's sorted order, info dict). x (N, 2): the sorted current
    positions; He (M, 2, 2): the element gradients, read only by the recoveries in :data:`ELEMENT_RECOVERIES`
    (None will do for the others). ``smoothing_length`` (m) replaces the recovery by the gauge fit.
    :func:`scatter_rows` puts H back in the caller's order.

    ``factor_reuse`` (adaptive recovery): ``"auto"`` uses the :class:`AdaptiveFactor` kept on the mesh and
    builds one when the mesh is used again (``mesh_reused``: it came from the mesh cache), so a single call
    pays nothing; ``"always"`` builds it on the first call too; ``"off"`` neither uses nor builds one.
    The factor is kept only where the mesh cache's budget has room for it; results are identical either way.
    """
    if factor_reuse not in FACTOR_REUSE:
        raise ValueError(f"unknown factor_reuse {factor_reuse!r}; valid: {', '.join(FACTOR_REUSE)}")
    if smoothing_length is not None:
        H, level, count = gauge_recovery(mesh, x, smoothing_length, gauge_degree)
        used = count[mesh.has_element]
        info = {"recovery": "gauge", "smoothing_length": float(smoothing_length),
                "gauge_fits": _level_counts(level, {0: "cubic", 1: "quadratic", 2: "linear", 3: "average"}),
                "gauge_particles_median": float(np.median(used)) if used.size else 0.0}
    elif name not in _RECOVERY_FUNCTIONS:
        raise ValueError(f"unknown recovery {name!r}; valid: {', '.join(RECOVERIES)}")
    elif name == "adaptive":
        H, info = _recover_adaptive(mesh, x, threshold, factor_reuse, mesh_reused)
    else:
        H, info = _RECOVERY_FUNCTIONS[name](mesh, x, He, threshold)
    return H, info


def _recover_adaptive(mesh, x, threshold, factor_reuse="off", mesh_reused=False):
    factor, how = None, "off"
    if factor_reuse != "off":
        factor = getattr(mesh, FACTOR_ATTRIBUTE, None)
        how = "reused"
        if factor is None and (factor_reuse == "always" or mesh_reused):
            factor = adaptive_factor(mesh)
            how = "built" if factor is not None else "no room in the mesh cache"
        elif factor is None:
            how = "not built (first use of the mesh)"
    H, level, _ = adaptive_recovery(mesh, x, threshold=threshold, factor=factor, indicator=False)
    return H, {"recovery_levels": _level_counts(level, {0: "cubic", 1: "quadratic", 2: "linear", 3: "average",
                                                        4: "average_indicator"}),
               "fit_factor": how}


def _recover_ppr(mesh, x, He, threshold):
    H, fb = patch_recovery(mesh, x)
    return H, {"recovery_fallbacks": {"linear": int((fb == 1).sum()), "average": int((fb == 2).sum())}}


#: name -> f(mesh, x, He, threshold) -> (H_nodes, info); the names are RECOVERIES
_RECOVERY_FUNCTIONS = {
    "adaptive": _recover_adaptive,
    "ppr": _recover_ppr,
    "average": lambda mesh, x, He, threshold: (area_average(mesh, He), {}),
    "l2": lambda mesh, x, He, threshold: (l2_projection(mesh, He), {}),
}
#: the recoveries that read the element gradients (the others fit the displacements and evaluate the few
#: element gradients their fallbacks need themselves)
ELEMENT_RECOVERIES = ("average", "l2")
assert tuple(_RECOVERY_FUNCTIONS) == RECOVERIES
