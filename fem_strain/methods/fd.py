"""FD path: the paper's finite-difference grid (An & So 2021, section 2.3), done properly.

1. A regular grid over the bounding box of the **reference** positions:
   ``nx = round(Lx / h) + 1`` nodes along x (at least 2), spacing
   ``hx = Lx / (nx - 1)`` (so the grid covers the box exactly), the same
   along y; ``h = grid_spacing`` (metres) or, by default, the mean particle
   spacing (:func:`mean_spacing`); or ``grid_shape = (nx, ny)``. An extent
   smaller than ``h`` (a strip) is widened symmetrically to ``h``.
2. The displacement at each node, by one of two interpolations:

   ``interpolation="mls"`` (default): **moving least squares**. Every
   particle within the support radius ``R`` of the node (``smoothing_length``
   in metres, ``smoothing_factor`` in mean spacings, default
   ``MLS_RADIUS_FACTOR = 3`` mean spacings) enters a least-squares fit of the
   displacement with the Wendland C2 weight ``(1 - d/R)^4 (1 + 4 d/R)``
   (:mod:`fem_strain.polyfit`): quadratic where at least
   ``MLS_MIN_QUADRATIC = 8`` particles are in the support and determine it,
   else the leading monomials that are determined (linear at least); the
   node value is the fit's constant term. Where the support holds fewer than
   8 particles (grid corners and edges, next to holes) it grows to 1.5 R,
   then 2 R. Only particles enter the fit, so nodes at a free surface or a
   hole get one-sided fits of the material that is there. Exact for affine
   maps (to ~1e-11 relative), and the weight is smooth, so the interpolant
   is C2 and its differences converge: the H error falls as h^2 (measured
   rate 1.9-2.1 on the smooth benchmark map, ``tests/fem_strain/test_fd.py``), e.g.
   1e-4 RMS at 16,000 particles, where IDW stays at 0.04.

   ``interpolation="idw"``: the paper's procedure, inverse-distance weighting
   (weights ``d^-power``) of the ``k`` nearest particles (a fused numba
   cell-list search, or ``scipy.spatial.cKDTree.query`` with ``knn="kdtree"``).
   A node closer than ``1e-12 h`` to a particle takes that particle's
   displacement (no division by zero). IDW reproduces constants only (not a
   uniform strain), so its error does not fall with resolution. The paper's
   exact procedure (4 nearest, central differences, copied edge rows) is in
   :mod:`fem_strain.benchmark.paper_fd`, as the benchmark's yardstick.

   Either way, a node farther than ``mask_distance`` (default 1.5 mean
   spacings) from its nearest particle is outside the material and
   **masked** (MLS also masks a node with fewer than 3 usable particles).
3. ``H = du/dX`` at each valid node, per direction (x, then y independently):
   second-order central difference ``(f[+1] - f[-1]) / 2h`` when both
   neighbours are valid; otherwise second-order one-sided
   ``(-3 f0 + 4 f1 - f2) / 2h`` (or its mirror) when the two nodes on one
   side are valid (grid edges, next to masked nodes); otherwise first-order
   ``(f1 - f0) / h`` with the single valid neighbour; a node with no valid
   neighbour in a direction gets no gradient (``grid["valid"]`` False).
4. ``H`` is mapped back to the particles by bilinear interpolation on the
   reference grid, using only valid nodes of the particle's cell with the
   weights renormalised; a particle whose four cell nodes are all invalid is
   flagged ``outside_grid`` and gets NaN. A (nearly) collinear cloud, thinner
   than half a mean spacing in one direction, has no gradient across it: every
   particle is flagged ``degenerate`` (NaN).

Grid arrays are returned in ``result.grid`` (row-major ``(ny, nx)``, x fastest):
``x`` (nx,), ``y`` (ny,) node coordinates (m); ``mask`` (ny, nx) True where
the node is outside the material (IDW masking); ``valid`` (ny, nx) True where
the node has a gradient; ``u`` (ny, nx, 2) node displacement (m); ``H``
(ny, nx, 2, 2); and each requested field (``E11`` ... ) on the grid, NaN at
invalid nodes, evaluated by :mod:`fem_strain.measures`.

``smoothing_length`` is FD's gauge, the equivalent of ``lsq``'s cutoff (a
radius of the neighbourhood that enters the fit); with Wendland weights the
effective averaging radius is smaller than a uniform cutoff's (weighted RMS
radius 0.37 R against 0.71 R).
"""
from __future__ import annotations

import time

import numba
import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from . import MethodOutput, Option, at_least, no_stage, positive
from ..polyfit import accumulate, clear, coefficients, factor_nested, gauge_length, wendland_c2
from ..numba_config import INLINE_OPTS, PARALLEL_OPTS
from ..spatial import cell_sort, mean_spacing, take_rows

NAME = "fd"
DESCRIPTION = "finite differences on a regular reference grid (moving-least-squares or IDW interpolation of particle displacements to the nodes, 2nd-order differences, bilinear back to the particles)"


def _shape_check(v):
    if len(v) != 2 or min(v) < 2:
        return "must be two integers (nx, ny), each >= 2"
    return None


#: reported to ``on_stage`` as each ends (see fem_strain.methods)
STAGES = ("grid", "interpolation", "gradient", "to_particles", "grid_fields")

OPTIONS = (
    Option("grid_spacing", None, float, "grid spacing h in metres (default: the mean particle spacing sqrt(area / N))", check=positive, allow_none=True),
    Option("grid_shape", None, tuple, "number of grid nodes (nx, ny) instead of grid_spacing", check=_shape_check, allow_none=True),
    Option("interpolation", "mls", str, "particle -> node interpolation of the displacement: mls (moving least squares, quadratic where the neighbourhood supports it; exact for affine maps, converges) or idw (inverse-distance weighting of the k nearest, the paper's procedure; does not converge)", choices=("mls", "idw")),
    Option("smoothing_length", None, float, "MLS support radius in metres: the gauge over which the displacement is fitted (the equivalent of lsq's cutoff); default 3 mean spacings", check=positive, allow_none=True),
    Option("smoothing_factor", None, float, "MLS support radius as a multiple of the mean particle spacing sqrt(area / N) (like lsq's cutoff_factor)", check=positive, allow_none=True),
    Option("k", 8, int, "interpolation='idw': number of nearest particles in the inverse-distance weighting", check=at_least(3)),
    Option("power", 2.0, float, "interpolation='idw': inverse-distance weighting exponent (weights d^-power)", check=positive),
    Option("mask_distance", 1.5, float, "mask grid nodes farther than mask_distance x mean spacing from the nearest particle", check=positive),
    Option("knn", "cells", str, "interpolation='idw': nearest-particle search: cells (fused numba cell-list kernel) or kdtree (scipy cKDTree.query)", choices=("cells", "kdtree")),
    Option("grid_fields", True, bool, "also evaluate the requested fields on the grid nodes (result.grid)"),
)


_MAX_NODES = 50_000_000
#: default MLS support radius, in mean particle spacings
MLS_RADIUS_FACTOR = 3.0
#: a node's MLS fit is quadratic only with at least this many particles in its support
MLS_MIN_QUADRATIC = 8
#: pivot tolerance of the weighted normal equations (particles near the support edge weigh little)
MLS_TOL = 1e-7


def make_grid(X, h=None, shape=None):
    """Grid geometry over the bounding box of X: (x0, y0, hx, hy, nx, ny)."""
    lo = X.min(axis=0)
    hi = X.max(axis=0)
    ext = hi - lo
    if shape is not None:
        nx, ny = int(shape[0]), int(shape[1])
        if nx * ny > _MAX_NODES:
            raise InputError(f"grid_shape {nx} x {ny} has more than {_MAX_NODES:,} nodes; use a coarser grid")
        # a degenerate extent still needs a positive spacing: use the other one
        base = float(ext.max()) / (max(nx, ny) - 1)
        for d, n in ((0, nx), (1, ny)):
            if ext[d] < base * 1e-9:
                lo[d] -= 0.5 * base * (n - 1)
                ext[d] = base * (n - 1)
    else:
        span = float(ext.max())
        if not h <= 1e3 * span:
            # also keeps lo - h/2 and the node coordinates finite for absurd spacings (1e308)
            raise InputError(
                f"grid_spacing {h!r} is more than 1000 times the reference box size {span:.6g} m; "
                "use a spacing of the order of the particle spacing (same units as the positions)"
            )
        n_pts = []
        for d in (0, 1):
            if ext[d] < h:  # a strip thinner than one cell: widen it to one cell
                lo[d] -= 0.5 * (h - ext[d])
                ext[d] = h
            # capped before int(): a spacing of 1e-308 would overflow to inf
            n_pts.append(max(2, int(min(round(ext[d] / max(h, 1e-300)), 1e12)) + 1))
        nx, ny = n_pts
        if nx * ny > _MAX_NODES:
            raise InputError(
                f"grid_spacing {h!r} gives a {nx} x {ny} grid over the reference box {ext.tolist()} m; "
                "use a larger spacing (same units as the positions)"
            )
    return float(lo[0]), float(lo[1]), float(ext[0]) / (nx - 1), float(ext[1]) / (ny - 1), nx, ny


@numba.njit(**PARALLEL_OPTS)
def idw(u, dist, idx, power, hit_tol, mask_dist):
    """Inverse-distance weighting of particle values to nodes.

    u: (N, 2) particle displacements; dist, idx: (M, k) nearest-particle
    distances (ascending) and indices per node. Returns U (M, 2) and
    masked (M,) bool (nearest particle farther than mask_dist).
    """
    m, k = dist.shape
    U = np.empty((m, 2))
    masked = np.zeros(m, dtype=np.bool_)
    for a in numba.prange(m):
        d0 = dist[a, 0]
        if d0 > mask_dist:
            masked[a] = True
            U[a, 0] = np.nan
            U[a, 1] = np.nan
            continue
        if d0 <= hit_tol:  # exact hit: that particle's value
            U[a, 0] = u[idx[a, 0], 0]
            U[a, 1] = u[idx[a, 0], 1]
            continue
        s = 0.0
        s0 = 0.0
        s1 = 0.0
        for b in range(k):
            j = idx[a, b]
            if j >= u.shape[0]:  # fewer than k particles (cKDTree pads with N)
                break
            w = (d0 / dist[a, b]) ** power  # scaled by d0^power: no overflow for tiny distances
            s += w
            s0 += w * u[j, 0]
            s1 += w * u[j, 1]
        U[a, 0] = s0 / s
        U[a, 1] = s1 / s
    return U, masked


@numba.njit(**PARALLEL_OPTS)
def idw_cells(P, u, start, ncx, ncy, cell, nx, ny, hx, hy, k, power, hit_tol, mask_dist):
    """Fused k-nearest search + inverse-distance weighting at the nodes of an (ny, nx) grid.

    P, u: (N, 2) cell-sorted particle positions (relative to the grid origin,
    >= 0) and displacements; start: (ncx * ncy + 1,) cell starts for square
    cells of size ``cell``. Node (i, j) sits at (i hx, j hy). The search grows
    Chebyshev rings of cells around the node's cell and stops once the k-th
    distance is within the ring's guaranteed clearance (``r * cell``), or once
    that clearance exceeds ``mask_dist`` with nothing found (masked node).
    Returns U (M, 2) (NaN at masked nodes) and masked (M,), M = nx * ny,
    identical to :func:`idw` on ``cKDTree.query`` neighbours (up to ties).
    """
    m = nx * ny
    U = np.empty((m, 2))
    masked = np.zeros(m, dtype=np.bool_)
    rmax = max(ncx, ncy)
    for j in numba.prange(ny):
        bd = np.empty(k)
        bi = np.empty(k, dtype=np.int64)
        gy = j * hy
        cy = min(int(gy / cell), ncy - 1)
        for i in range(nx):
            gx = i * hx
            cx = min(int(gx / cell), ncx - 1)
            cnt = 0
            r = 0
            while True:
                for yy in range(cy - r, cy + r + 1):
                    if yy < 0 or yy >= ncy:
                        continue
                    edge_y = yy == cy - r or yy == cy + r
                    xstep = 1 if edge_y else 2 * r
                    for xx in range(cx - r, cx + r + 1, max(xstep, 1)):
                        if xx < 0 or xx >= ncx:
                            continue
                        c = yy * ncx + xx
                        for q in range(start[c], start[c + 1]):
                            dx = P[q, 0] - gx
                            dy = P[q, 1] - gy
                            d2 = dx * dx + dy * dy
                            if cnt < k:
                                t = cnt
                                cnt += 1
                            elif d2 < bd[k - 1]:
                                t = k - 1
                            else:
                                continue
                            # insertion into the sorted top-k
                            while t > 0 and bd[t - 1] > d2:
                                bd[t] = bd[t - 1]
                                bi[t] = bi[t - 1]
                                t -= 1
                            bd[t] = d2
                            bi[t] = q
                clear = r * cell
                if cnt == k and bd[k - 1] <= clear * clear:
                    break
                if cnt > 0 and bd[0] > mask_dist * mask_dist and clear * clear >= bd[0]:
                    break  # the nearest is known exactly and too far: masked
                if cnt == 0 and clear > mask_dist:
                    break
                if r > rmax:
                    break
                r += 1
            a = j * nx + i
            if cnt == 0 or bd[0] > mask_dist * mask_dist:
                masked[a] = True
                U[a, 0] = np.nan
                U[a, 1] = np.nan
                continue
            d0 = np.sqrt(bd[0])
            if d0 <= hit_tol:
                U[a, 0] = u[bi[0], 0]
                U[a, 1] = u[bi[0], 1]
                continue
            s = 0.0
            s0 = 0.0
            s1 = 0.0
            for b in range(cnt):
                w = (d0 / np.sqrt(bd[b])) ** power
                s += w
                s0 += w * u[bi[b], 0]
                s1 += w * u[bi[b], 1]
            U[a, 0] = s0 / s
            U[a, 1] = s1 / s
    return U, masked


@numba.njit(**PARALLEL_OPTS)
def mls_cells(P, u, start, ncx, ncy, cell, nx, ny, hx, hy, radius, mask_dist, min_quadratic):
    """Moving-least-squares values of the particle displacements at the nodes of an (ny, nx) grid.

    P, u: (N, 2) cell-sorted particle positions (relative to the grid origin,
    >= 0) and displacements; start: (ncx * ncy + 1,) cell starts for square
    cells of size ``cell``. At node a, every particle within ``radius``
    (1.5 or 2 x ``radius`` where fewer than ``min_quadratic`` particles are within it)
    enters a least-squares fit of u with Wendland C2 weights
    (:mod:`fem_strain.polyfit`): quadratic when at least ``min_quadratic``
    particles are in the support and their layout determines it, else linear;
    the node's value is the fit's constant term. Masked (NaN): nodes whose
    nearest particle is farther than ``mask_dist``, or with no determined
    linear fit (fewer than 3 non-collinear particles in the support). Where
    the quadratic is not fully determined (a strip two particles wide), the
    fit keeps the leading monomials that are.
    Returns U (M, 2), masked (M,) bool and level (M,) int8 (2 quadratic,
    1 linear or partly quadratic, 0 masked), M = nx * ny.
    """
    m = nx * ny
    U = np.full((m, 2), np.nan)
    masked = np.zeros(m, dtype=np.bool_)
    level = np.zeros(m, dtype=np.int8)
    for j in numba.prange(ny):
        G = np.empty((6, 6))
        r = np.empty((6, 2))
        su = np.empty(2)
        pv = np.empty(10)
        L = np.empty((6, 6))
        y = np.empty((6, 2))
        res = np.empty(4)
        coef = np.empty((6, 2))
        gy = j * hy
        cy = min(int(gy / cell), ncy - 1)
        for i in range(nx):
            gx = i * hx
            cx = min(int(gx / cell), ncx - 1)
            a = j * nx + i
            # the support grows (x1.5, x2) where it holds too few particles for a quadratic (grid corners, edges)
            for grow in range(3):
                rad = radius * (1.0 + 0.5 * grow)
                r2 = rad * rad
                inv_r = 1.0 / rad
                reach_g = int(np.ceil(rad / cell))
                clear(G, r, su, 6)
                cnt = 0
                d2min = np.inf
                u0 = 0.0
                u1 = 0.0
                for yy in range(max(cy - reach_g, 0), min(cy + reach_g + 1, ncy)):
                    for xx in range(max(cx - reach_g, 0), min(cx + reach_g + 1, ncx)):
                        c = yy * ncx + xx
                        for q in range(start[c], start[c + 1]):
                            dx = P[q, 0] - gx
                            dy = P[q, 1] - gy
                            d2 = dx * dx + dy * dy
                            if d2 < d2min:
                                d2min = d2
                            if d2 >= r2:
                                continue
                            if cnt == 0:
                                # values relative to the first particle's: of the order of the displacement
                                # differences, so the fit's rounding does not scale with the displacement itself
                                u0 = u[q, 0]
                                u1 = u[q, 1]
                            cnt += 1
                            accumulate(G, r, su, pv, 6, dx * inv_r, dy * inv_r, wendland_c2(np.sqrt(d2) * inv_r),
                                       u[q, 0] - u0, u[q, 1] - u1)
                if cnt >= min_quadratic or d2min > mask_dist * mask_dist:
                    break
            if d2min > mask_dist * mask_dist or cnt < 3:
                masked[a] = True
                continue
            k = 6 if cnt >= min_quadratic else 3
            # the leading terms that factored form a valid (smaller) least-squares basis:
            # e.g. 1, x, y, x^2, xy on a two-row strip, where y^2 is not determined
            kd = factor_nested(G, r, su, k, L, y, res, MLS_TOL)
            if kd < 3:
                masked[a] = True
                continue
            coefficients(L, y, kd, coef)
            U[a, 0] = coef[0, 0] + u0
            U[a, 1] = coef[0, 1] + u1
            level[a] = 2 if kd == 6 else 1
    return U, masked, level


@numba.njit(**INLINE_OPTS)
def _diff(f, ok, n, i, c, stride, h):
    """d f / d s at node index c (position i of n along this direction, neighbours at c +- stride).

    Returns (derivative, order) with order 0 if no valid neighbour.
    """
    lm = i >= 1 and ok[c - stride]
    lp = i + 1 < n and ok[c + stride]
    if lm and lp:
        return (f[c + stride] - f[c - stride]) / (2.0 * h), 2
    if lp and i + 2 < n and ok[c + 2 * stride]:
        return (-3.0 * f[c] + 4.0 * f[c + stride] - f[c + 2 * stride]) / (2.0 * h), 2
    if lm and i >= 2 and ok[c - 2 * stride]:
        return (3.0 * f[c] - 4.0 * f[c - stride] + f[c - 2 * stride]) / (2.0 * h), 2
    if lp:
        return (f[c + stride] - f[c]) / h, 1
    if lm:
        return (f[c] - f[c - stride]) / h, 1
    return np.nan, 0


@numba.njit(**PARALLEL_OPTS)
def grid_gradient(U0, U1, ok, nx, ny, hx, hy):
    """Displacement gradient at the nodes of an (ny, nx) grid (flattened, x fastest).

    U0, U1: (M,) node displacement components; ok: (M,) node has a value.
    Returns H (M, 2, 2) (NaN where no gradient), valid (M,) bool and
    order (M,) int8: the lowest difference order used at the node (0, 1, 2).
    """
    m = nx * ny
    H = np.full((m, 2, 2), np.nan)
    valid = np.zeros(m, dtype=np.bool_)
    order = np.zeros(m, dtype=np.int8)
    for j in numba.prange(ny):
        for i in range(nx):
            c = j * nx + i
            if not ok[c]:
                continue
            gx0, ox = _diff(U0, ok, nx, i, c, 1, hx)
            if ox == 0:
                continue
            gy0, oy = _diff(U0, ok, ny, j, c, nx, hy)
            if oy == 0:
                continue
            gx1, _ = _diff(U1, ok, nx, i, c, 1, hx)
            gy1, _ = _diff(U1, ok, ny, j, c, nx, hy)
            H[c, 0, 0] = gx0
            H[c, 0, 1] = gy0
            H[c, 1, 0] = gx1
            H[c, 1, 1] = gy1
            valid[c] = True
            order[c] = min(ox, oy)
    return H, valid, order


@numba.njit(**PARALLEL_OPTS)
def grid_to_particles(X, order, Hn, valid, x0, y0, hx, hy, nx, ny):
    """Bilinear interpolation of node H (M, 2, 2) to the points X (N, 2) of the reference grid.

    Only valid nodes of each point's cell contribute (weights renormalised).
    Point p's result is written to row order[p] (X may be in a spatially
    sorted order for locality). Returns H (N, 2, 2) and outside (N,) bool
    (no valid node in the cell; H NaN).
    """
    n = X.shape[0]
    H = np.empty((n, 2, 2))
    outside = np.zeros(n, dtype=np.bool_)
    for p in numba.prange(n):
        sx = (X[p, 0] - x0) / hx
        sy = (X[p, 1] - y0) / hy
        i = min(max(int(np.floor(sx)), 0), nx - 2)
        j = min(max(int(np.floor(sy)), 0), ny - 2)
        fx = min(max(sx - i, 0.0), 1.0)
        fy = min(max(sy - j, 0.0), 1.0)
        a00 = 0.0
        a01 = 0.0
        a10 = 0.0
        a11 = 0.0
        ws = 0.0
        for dj in range(2):
            wy = fy if dj == 1 else 1.0 - fy
            for di in range(2):
                c = (j + dj) * nx + (i + di)
                if not valid[c]:
                    continue
                w = wy * (fx if di == 1 else 1.0 - fx)
                ws += w
                a00 += w * Hn[c, 0, 0]
                a01 += w * Hn[c, 0, 1]
                a10 += w * Hn[c, 1, 0]
                a11 += w * Hn[c, 1, 1]
        o = order[p]
        if ws <= 0.0:
            # all cell nodes invalid (or the point sits exactly on invalid ones)
            outside[o] = True
            H[o, :, :] = np.nan
            continue
        H[o, 0, 0] = a00 / ws
        H[o, 0, 1] = a01 / ws
        H[o, 1, 0] = a10 / ws
        H[o, 1, 1] = a11 / ws
    return H, outside


def compute(X, x, *, radius=None, fields=(), grid_spacing=None, grid_shape=None, interpolation="mls",
            smoothing_length=None, smoothing_factor=None, k=8, power=2.0, mask_distance=1.5, knn="cells",
            grid_fields=True, on_stage=no_stage) -> MethodOutput:
    """X, x: (N, 2) paired reference/current positions (m). Returns H per particle (N, 2, 2)."""
    if grid_spacing is not None and grid_shape is not None:
        raise InputError("give either grid_spacing or grid_shape for method 'fd', not both")
    gauge = gauge_length(X, smoothing_length, smoothing_factor, "fd")
    if gauge is not None and interpolation != "mls":
        raise InputError("smoothing_length / smoothing_factor set the MLS support of method 'fd': "
                         "they need interpolation='mls', not 'idw' (whose scale is k)")
    timings = {}
    t0 = time.perf_counter()
    n = X.shape[0]
    s = mean_spacing(X)
    h = s if grid_spacing is None else grid_spacing
    x0, y0, hx, hy, nx, ny = make_grid(X, h, grid_shape)
    # coordinates relative to the grid origin keep their digits for large offsets
    Xr = np.ascontiguousarray(X - np.array([x0, y0]))
    u = x - X
    gx = np.arange(nx) * hx
    gy = np.arange(ny) * hy
    timings["grid"] = time.perf_counter() - t0
    on_stage("grid")

    t0 = time.perf_counter()
    kk = min(k, n)
    hit_tol = 1e-12 * min(hx, hy)
    level = None
    mls_radius = None
    if interpolation == "mls":
        mls_radius = gauge if gauge is not None else MLS_RADIUS_FACTOR * s
        ext = np.maximum(Xr.max(axis=0), [(nx - 1) * hx, (ny - 1) * hy])
        # cells of half the support (2 rings searched), but never many more cells than particles
        cell = max(0.5 * mls_radius, float(np.sqrt(max(ext[0], s) * max(ext[1], s) / n)))
        ncx = int(ext[0] / cell) + 1
        ncy = int(ext[1] / cell) + 1
        perm, start = cell_sort(Xr, cell, ncx, ncy)
        Ps = take_rows(Xr, perm)
        us = take_rows(u, perm)
        timings["mls_sort"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        Un, masked, level = mls_cells(Ps, us, start, ncx, ncy, cell, nx, ny, hx, hy, mls_radius,
                                      mask_distance * s, MLS_MIN_QUADRATIC)
        timings["mls"] = time.perf_counter() - t0
    elif knn == "cells":
        # cell list: about one particle per cell, in a spatially coherent order
        # the cells cover every node, so a ring's clearance r * cell holds for all of them
        ext = np.maximum(Xr.max(axis=0), [(nx - 1) * hx, (ny - 1) * hy])
        cell = s
        ncx = int(ext[0] / cell) + 1
        ncy = int(ext[1] / cell) + 1
        perm, start = cell_sort(Xr, cell, ncx, ncy)
        Ps = take_rows(Xr, perm)
        us = take_rows(u, perm)
        timings["idw_sort"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        Un, masked = idw_cells(Ps, us, start, ncx, ncy, cell, nx, ny, hx, hy, kk, float(power), hit_tol,
                               mask_distance * s)
        timings["idw"] = time.perf_counter() - t0
    else:
        nodes = np.empty((nx * ny, 2))
        nodes[:, 0] = np.tile(gx, ny)
        nodes[:, 1] = np.repeat(gy, nx)
        tree = cKDTree(Xr, balanced_tree=False, compact_nodes=False)
        dist, idx = tree.query(nodes, k=kk, workers=-1)
        if kk == 1:
            dist, idx = dist[:, None], idx[:, None]
        timings["idw_query"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        Un, masked = idw(u, dist, idx.astype(np.int64, copy=False), float(power), hit_tol, mask_distance * s)
        timings["idw"] = time.perf_counter() - t0

    on_stage("interpolation")
    t0 = time.perf_counter()
    Hn, valid, order = grid_gradient(
        np.ascontiguousarray(Un[:, 0]), np.ascontiguousarray(Un[:, 1]), ~masked, nx, ny, hx, hy
    )
    timings["differences"] = time.perf_counter() - t0
    on_stage("gradient")

    t0 = time.perf_counter()
    if knn == "cells" or interpolation == "mls":  # the sorted copy: coherent memory access
        H, outside = grid_to_particles(Ps, perm, Hn, valid, 0.0, 0.0, hx, hy, nx, ny)
    else:
        H, outside = grid_to_particles(Xr, np.arange(n), Hn, valid, 0.0, 0.0, hx, hy, nx, ny)
    timings["to_particles"] = time.perf_counter() - t0
    on_stage("to_particles")

    grid = {
        "x": gx + x0,
        "y": gy + y0,
        "mask": masked.reshape(ny, nx),
        "valid": valid.reshape(ny, nx),
        "order": order.reshape(ny, nx),
        "u": Un.reshape(ny, nx, 2),
        "H": Hn.reshape(ny, nx, 2, 2),
    }
    if grid_fields:
        t0 = time.perf_counter()
        from ..measures import evaluate, is_h_field

        names = tuple(f for f in fields if is_h_field(f))
        with np.errstate(invalid="ignore"):
            vals = evaluate(Hn, names)
        for name, arr in vals.items():
            grid[name] = arr.reshape((ny, nx) + arr.shape[1:])
        timings["grid_fields"] = time.perf_counter() - t0
    on_stage("grid_fields")

    warnings = []
    # a cloud thinner than half a particle spacing in one direction (a line of
    # particles) carries no information on the derivative across it: the
    # widened grid would return IDW artefacts, so every particle is flagged
    thin = np.ptp(X, axis=0) < 0.5 * s
    degenerate = np.full(n, bool(thin.any()))
    if thin.any():
        H[:] = np.nan
        warnings.append(
            f"the reference cloud is (nearly) one-dimensional: its extent {np.ptp(X, axis=0).tolist()} m is below half "
            f"the mean spacing {s:.3g} m in {'x' if thin[0] else 'y'}; FD cannot estimate the gradient across it, "
            "all fields are NaN, see flags['degenerate']"
        )
    if outside.any():
        warnings.append(
            f"{int(outside.sum())} particle(s) lie in grid cells with no valid node (isolated or beyond "
            "the masked region); their fields are NaN, see flags['outside_grid']"
        )
    info = {
        "grid_shape": (nx, ny),
        "grid_spacing": (hx, hy),
        "mean_spacing": s,
        "n_nodes_masked": int(masked.sum()),
        "n_nodes_valid": int(valid.sum()),
        "n_nodes_first_order": int((order == 1).sum()),
        "interpolation": interpolation,
    }
    if level is not None:
        info["mls_radius"] = mls_radius
        info["n_nodes_mls_linear"] = int((level == 1).sum())
    return MethodOutput(
        H=H,
        flags={"outside_grid": outside, "degenerate": degenerate},
        invalid_flags=("outside_grid", "degenerate"),
        grid=grid,
        timings=timings,
        warnings=warnings,
        info=info,
    )
