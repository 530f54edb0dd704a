"""FEM path: P1 triangles on the filtered Delaunay mesh of the reference positions.

The displacement field is interpolated with linear (P1) shape functions on
each triangle, so ``H = du/dX`` is constant per element (the paper's section
2.3). Element gradients are then recovered at the particles
(:mod:`fem_strain.recovery`). The patch-fit recoveries (the default ``adaptive``, ``ppr``, the gauge) read the
displacements, not the element gradients, so on those paths the (M, 2, 2) gradients are evaluated only when an
element field is read (``result.element``); ``J_e`` (the inverted-element flags) is always evaluated.

scikit-fem is the FEM framework: ``gradient="skfem"`` evaluates the element
gradients with ``skfem.CellBasis(MeshTri, ElementTriP1())`` and
``basis.interpolate(u).grad``; the default ``gradient="kernel"`` is a fused
numba evaluation of the very same P1 gradient formula (one pass over the
triangles, no temporaries), tested against scikit-fem to round-off in the test
suite and several times faster (DESIGN.md 6: CellBasis + interpolate take ~4 s
at 2e6 triangles). The ``"l2"`` recovery assembles scikit-fem's mass matrix.
"""
from __future__ import annotations

import time

import numba
import numpy as np

from ..mesh import cached_mesh
from ..recovery import (ELEMENT_RECOVERIES, FACTOR_REUSE, RECOVERIES, RECOVERY_DESCRIPTIONS, p1_gradient, recover,
                        scatter_rows)
from . import MethodOutput, Option, no_stage, positive
from ..polyfit import gauge_length
from ..numba_config import INLINE_OPTS, PARALLEL_OPTS
from ..spatial import take_rows

NAME = "fem"
DESCRIPTION = "P1 finite elements (scikit-fem) on the filtered Delaunay mesh of the reference particles, with gradient recovery"

#: reported to ``on_stage`` as each ends (see fem_strain.methods)
STAGES = ("mesh", "gradient", "recovery")

OPTIONS = (
    Option("recovery", RECOVERIES[0], str, "element -> particle recovery of H: "
           + ", ".join(f"{name} ({text})" for name, text in RECOVERY_DESCRIPTIONS.items()), choices=RECOVERIES),
    Option("smoothness_threshold", 0.15, float, "recovery='adaptive': fall back to the area average where the cubic fit's RMS residual exceeds this fraction of the linear fit's (0: always average; 1: never)", check=lambda v: None if 0.0 <= v <= 1.0 else "must be in [0, 1]"),
    Option("factor_reuse", "auto", str, "recovery='adaptive': keep each node's fit factorisation (it depends only on the reference) on the cached mesh and reuse it for later calls on that mesh: auto (build it when a cached mesh is used again, so a single call pays nothing), always (build it on the first call too), off; kept only where the mesh cache's byte budget has room (~530 B per particle); results identical", choices=FACTOR_REUSE),
    Option("smoothing_length", None, float, "gauge length in metres: recover H by a Wendland-weighted least-squares cubic (quadratic, linear where fewer particles) fit over the mesh-connected particles within this distance (the equivalent of lsq's cutoff); replaces the recovery", check=positive, allow_none=True),
    Option("smoothing_factor", None, float, "gauge length as a multiple of the mean particle spacing sqrt(area / N) (like lsq's cutoff_factor)", check=positive, allow_none=True),
    Option("alpha", 1.5, float, "keep triangles with circumradius <= alpha * local particle spacing", check=positive),
    Option("max_edge", None, float, "also drop triangles whose longest edge exceeds max_edge * local spacing", check=positive, allow_none=True),
    Option("use_radius", True, bool, "take the local spacing from particle radii (2r) when the reference has them"),
    Option("gradient", "kernel", str, "element gradient evaluation: kernel (fused numba P1) or skfem (CellBasis.interpolate)", choices=("kernel", "skfem")),
    Option("delaunay", "auto", str, "triangulation backend: auto (numba delaunator, qhull fallback), numba, scipy", choices=("auto", "numba", "scipy")),
)


@numba.njit(**PARALLEL_OPTS)
def p1_gradients(X, x, tri):
    """P1 displacement gradient per triangle.

    X, x: (N, 2) reference / current positions; tri: (M, 3) CCW triangles.
    Returns H (M, 2, 2) with H[t, i, j] = du_i/dX_j, and J_e = det(I + H) (M,).
    """
    m = tri.shape[0]
    H = np.empty((m, 2, 2))
    Je = np.empty(m)
    for t in numba.prange(m):
        h00, h01, h10, h11 = p1_gradient(X, x, tri[t, 0], tri[t, 1], tri[t, 2])
        H[t, 0, 0] = h00
        H[t, 0, 1] = h01
        H[t, 1, 0] = h10
        H[t, 1, 1] = h11
        Je[t] = 1.0 + h00 + h11 + h00 * h11 - h01 * h10
    return H, Je


@numba.njit(**INLINE_OPTS)
def _p1_jacobian(X, x, a, b, c):
    """J_e of one triangle: the expression of :func:`p1_gradients`, so the same bits."""
    h00, h01, h10, h11 = p1_gradient(X, x, a, b, c)
    return 1.0 + h00 + h11 + h00 * h11 - h01 * h10


@numba.njit(**PARALLEL_OPTS)
def p1_jacobians(X, x, tri):
    """J_e (M,) of :func:`p1_gradients`, bit for bit, without storing the (M, 2, 2) gradients.

    The adaptive recovery's fallback averages the element gradients of its few nodes itself, so the 64 MB
    of gradients of a 1e6 call (their first touch alone about 0.06 s of CPU on this VM) are evaluated only
    if someone asks for them."""
    m = tri.shape[0]
    Je = np.empty(m)
    for t in numba.prange(m):
        Je[t] = _p1_jacobian(X, x, tri[t, 0], tri[t, 1], tri[t, 2])
    return Je


@numba.njit(**PARALLEL_OPTS)
def p1_inverted(X, x, tri):
    """``p1_jacobians(X, x, tri) <= 0`` (M,) bool, without the (M,) float64 J_e: what the default path needs of
    the elements up front (the inverted flags; 1 B per triangle of fresh pages instead of 9)."""
    m = tri.shape[0]
    out = np.empty(m, dtype=np.bool_)
    for t in numba.prange(m):
        out[t] = _p1_jacobian(X, x, tri[t, 0], tri[t, 1], tri[t, 2]) <= 0.0
    return out


def skfem_gradients(mesh, U):
    """The same element gradients through scikit-fem (CellBasis + interpolate)."""
    from skfem import CellBasis, ElementTriP1
    from skfem.quadrature import get_quadrature

    m = mesh.to_skfem()
    basis = CellBasis(m, ElementTriP1(), quadrature=get_quadrature(m.elem(), 0))
    H = np.empty((m.t.shape[1], 2, 2))
    for i in range(2):
        g = basis.interpolate(U[:, i]).grad  # (2, M, n_qp)
        H[:, i, 0] = g[0, :, 0]
        H[:, i, 1] = g[1, :, 0]
    Je = 1.0 + H[:, 0, 0] + H[:, 1, 1] + H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] * H[:, 1, 0]
    return H, Je


class _DeferredGradients:
    """The element gradients (M, 2, 2) of :func:`p1_gradients` (``part=0``) or its J_e (M,) (``part=1``),
    evaluated when called (``MethodOutput.element`` may hold this instead of the array;
    :class:`fem_strain.result.LazyFields` calls it on first use)."""

    def __init__(self, X, x, triangles, part=0):
        self._args = (X, x, triangles)  # references only: a call that never reads an element field copies nothing
        self._part = part

    def __call__(self):
        X, x, triangles = self._args
        X = np.ascontiguousarray(X, dtype=np.float64)
        x = np.ascontiguousarray(x, dtype=np.float64)
        if self._part == 1:
            return p1_jacobians(X, x, triangles)
        return p1_gradients(X, x, triangles)[0]


@numba.njit(**PARALLEL_OPTS)
def _node_any(flag_e, indptr, node_tris):
    n = indptr.shape[0] - 1
    out = np.zeros(n, dtype=np.bool_)
    for i in numba.prange(n):
        for p in range(indptr[i], indptr[i + 1]):
            if flag_e[node_tris[p]]:
                out[i] = True
                break
    return out


def compute(X, x, *, radius=None, fields=(), recovery=RECOVERIES[0], smoothness_threshold=0.15, factor_reuse="auto",
            smoothing_length=None,
            smoothing_factor=None, alpha=1.5, max_edge=None, use_radius=True, gradient="kernel", delaunay="auto",
            on_stage=no_stage) -> MethodOutput:
    """X, x: (N, 2) paired reference/current positions. Returns H per particle (N, 2, 2)."""
    gauge = gauge_length(X, smoothing_length, smoothing_factor, "fem")
    timings = {}
    mesh, cached = cached_mesh(
        X, radius if use_radius else None, alpha=alpha, max_edge=max_edge, delaunay_backend=delaunay
    )
    if cached:
        timings["mesh_cached"] = 0.0
    else:
        timings.update(mesh.timings)
    on_stage("mesh")

    t0 = time.perf_counter()
    xs = take_rows(x, mesh.order)
    if gradient == "skfem":
        He, Je = skfem_gradients(mesh, xs - mesh.points)
    elif gauge is None and recovery in ELEMENT_RECOVERIES:
        He, Je = p1_gradients(mesh.points, xs, mesh.triangles)
    else:
        # the patch fits and their fallbacks need no element gradients, and of J_e only its sign now (the
        # inverted flags); J_e and the gradients on first use (below)
        Je = None
        inverted_e = p1_inverted(mesh.points, xs, mesh.triangles)
        He = None
    timings["gradient"] = time.perf_counter() - t0
    on_stage("gradient")

    t0 = time.perf_counter()
    # the recoveries take the sorted current positions and form the displacements x - X in their kernels
    Hs, info = recover(recovery, mesh, xs, He, smoothing_length=gauge, threshold=smoothness_threshold,
                       factor_reuse=factor_reuse, mesh_reused=cached)
    del xs
    timings["recovery"] = time.perf_counter() - t0
    on_stage("recovery")

    t0 = time.perf_counter()
    H = scatter_rows(Hs, mesh.order)  # the sorted nodes back to the caller's order
    del Hs
    if Je is not None:
        inverted_e = Je <= 0.0
    n = X.shape[0]
    no_element = np.empty(n, dtype=bool)
    no_element[mesh.order] = ~mesh.has_element
    inverted = np.zeros(n, dtype=bool)
    warnings = []
    if inverted_e.any():
        inverted[mesh.order] = _node_any(inverted_e, mesh.node_indptr, mesh.node_tris)
        warnings.append(
            f"{int(inverted_e.sum())} inverted element(s) (J <= 0) touching {int(inverted.sum())} particle(s); "
            "see flags['inverted'] and element_flags['inverted']"
        )
    if no_element.any():
        warnings.append(
            f"{int(no_element.sum())} particle(s) belong to no triangle after mesh filtering "
            "(isolated, duplicate or beyond the free surface); their fields are NaN, see flags['no_element']"
        )
    timings["unsort"] = time.perf_counter() - t0
    info.update(
        {
            "n_triangles": int(mesh.triangles.shape[0]),
            "n_delaunay_triangles": int(mesh.n_delaunay),
            "n_dropped_triangles": int(mesh.n_delaunay - mesh.triangles.shape[0]),
            "mesh_cached": bool(cached),
        }
    )
    triangles = mesh.triangles_original()
    if He is None:
        # from the caller-order arrays the result keeps anyway: the same triangles in the same order, the same bits
        He = _DeferredGradients(X, x, triangles)
    if Je is None:
        Je = _DeferredGradients(X, x, triangles, part=1)
    return MethodOutput(
        H=H,
        flags={"no_element": no_element, "inverted": inverted},
        invalid_flags=("no_element",),
        element={"H": He, "J": Je, "area": mesh.area, "flags": {"inverted": inverted_e}},
        triangles=triangles,
        timings=timings,
        warnings=warnings,
        info=info,
    )
