"""Reference mesh: Delaunay of the reference positions, filtered to the material.

A plain Delaunay triangulation of particle centres fills the whole convex hull:
across a concave free surface (the top of a sandbox, a gap, a fault scarp) it
makes long sliver triangles whose gradients are meaningless (DESIGN.md 6: RMS
error of J up to 40 at 1e6 particles). We keep a triangle only when its
circumradius is at most ``alpha`` times the local particle spacing (an alpha
shape scaled to the local spacing, so dense and loose regions are treated
alike):

* local spacing of a particle ``h_i``: ``2 r_i`` when radii are known (the
  centre distance of touching disks), otherwise the mean length of its three
  shortest Delaunay edges (the Delaunay graph contains the nearest-neighbour
  graph, so these are essentially its three nearest neighbours);
* spacing of a triangle: the mean of its vertices' ``h_i``;
* keep if ``R <= alpha * h`` (default ``alpha = 1.5``; an equilateral triangle
  of touching disks has ``R = 0.58 h``, a square pore split in two ``0.71 h``),
  and optionally if its longest edge is at most ``max_edge * h``.

Zero-area and sliver triangles have an infinite or huge circumradius and are
dropped by the same test, so no division by a vanishing area reaches the
gradient. Particles left in no triangle are reported by the caller.

Everything is kept in a spatially sorted order (Morton / Z-order of the
reference positions): DEM output in id order is spatially random, and the
gradient and recovery kernels run several times faster on sorted data.
"""
from __future__ import annotations

import hashlib
import os
import re
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numba
import numpy as np

from .errors import InputError
from .numba_config import INLINE_OPTS, NUMBA_OPTS, PARALLEL_OPTS
from .spatial import bounds_pass, empty, take_rows

__all__ = ["ReferenceMesh", "build_mesh", "morton_order", "cached_mesh", "set_mesh_cache_bytes", "mesh_cache_bytes",
           "mesh_cache_info", "clear_mesh_cache"]



def morton_order(points: np.ndarray, bits: int = 16, n_chunks: int | None = None) -> np.ndarray:
    """Permutation (N,) int64 sorting ``points`` (N, 2) along a Z-order curve (``bits`` <= 16 per axis),
    ties in input order. n_chunks: parallel chunks of the sort (default: one per thread; the result
    does not depend on it)."""
    if not 1 <= bits <= 16:
        raise InputError(f"morton_order: bits must be in 1..16 (a 32-bit code), got {bits}")
    n = points.shape[0]
    if n == 0:
        return np.empty(0, np.int64)
    if n >= 1 << 32:
        raise InputError(f"morton_order: at most 2**32 - 1 points, got {n}")
    x0, x1, y0, y1, _ = bounds_pass(points)
    span = max(x1 - x0, y1 - y0) or 1.0
    # the (N,) arrays from spatial.empty (how they are allocated makes a cold call's page faults)
    keys = empty(n, np.uint64)
    _morton_keys(points, x0, y0, ((1 << bits) - 1) / span, keys)
    return _sort_high_words(keys, empty(n, np.uint64),
                            filter_chunks(n) if n_chunks is None else max(1, min(int(n_chunks), n)))


@numba.njit(**PARALLEL_OPTS)
def _morton_keys(P, x0, y0, scale, out):
    """Per point, its 32-bit Z-order code in the high half of a uint64 and its index in the low half (into
    out (N,) uint64): sorting these words sorts by code with ties in index order, and carries the permutation
    along."""
    for i in numba.prange(P.shape[0]):
        x = np.uint64((P[i, 0] - x0) * scale)
        y = np.uint64((P[i, 1] - y0) * scale)
        x = (x | (x << np.uint64(8))) & np.uint64(0x00FF00FF)
        x = (x | (x << np.uint64(4))) & np.uint64(0x0F0F0F0F)
        x = (x | (x << np.uint64(2))) & np.uint64(0x33333333)
        x = (x | (x << np.uint64(1))) & np.uint64(0x55555555)
        y = (y | (y << np.uint64(8))) & np.uint64(0x00FF00FF)
        y = (y | (y << np.uint64(4))) & np.uint64(0x0F0F0F0F)
        y = (y | (y << np.uint64(2))) & np.uint64(0x33333333)
        y = (y | (y << np.uint64(1))) & np.uint64(0x55555555)
        out[i] = ((x | (y << np.uint64(1))) << np.uint64(32)) | np.uint64(i)


def _sort_high_words_body(keys, tmp, n_chunks):
    """The low 32 bits (int64) of ``keys`` (uint64, overwritten, as is the scratch ``tmp`` of the same shape;
    the result is a view of one of them) after a stable sort on their high 32 bits: LSD radix sort, three passes of 11 bits, a pass whose digit is the same everywhere skipped.

    Each pass: every chunk (a contiguous range of the current order) counts its digits, then scatters
    its words to the slots after the earlier chunks' words of the same digit, so the sort is stable
    and gives the same array for any chunk count. One array of packed words moves instead of a key
    array and an index array (the sweep's ``delaunay._argsort_nonneg`` sorts full 64-bit float keys,
    so it cannot pack them): measured 3-4x faster than that sort on float codes at 1e6-4e6 points."""
    n = keys.shape[0]
    counts = np.zeros((n_chunks, 2048), dtype=np.int64)
    for p in range(3):
        shift = np.uint64(32 + 11 * p)
        counts[:] = 0
        for c in numba.prange(n_chunks):
            lo = c * n // n_chunks
            hi = (c + 1) * n // n_chunks
            for i in range(lo, hi):
                counts[c, (keys[i] >> shift) & np.uint64(2047)] += 1
        trivial = False
        total = 0
        for d in range(2048):
            s = 0
            for c in range(n_chunks):
                s += counts[c, d]
            trivial |= s == n
            # slots: digit-major, chunk-minor
            for c in range(n_chunks):
                v = counts[c, d]
                counts[c, d] = total
                total += v
        if trivial:
            continue
        for c in numba.prange(n_chunks):
            lo = c * n // n_chunks
            hi = (c + 1) * n // n_chunks
            for i in range(lo, hi):
                k = keys[i]
                d = (k >> shift) & np.uint64(2047)
                q = counts[c, d]
                counts[c, d] = q + 1
                tmp[q] = k
        keys, tmp = tmp, keys
    # the permutation in place of the sorted words (each element read, then overwritten by its low half):
    # no third (N,) array of fresh pages (8 B per point, about 3 us per 4 KiB page on this VM)
    order = keys.view(np.int64)
    for i in numba.prange(n):
        order[i] = np.int64(keys[i] & np.uint64(0xFFFFFFFF))
    return order


_sort_high_words = numba.njit(**PARALLEL_OPTS)(_sort_high_words_body)
_sort_high_words_serial = numba.njit(**NUMBA_OPTS)(_sort_high_words_body)


def _gather_rows(order, tri):
    """order[tri] in tri's dtype (the mesh's index dtype: the values are particle indices < N), into
    :func:`fem_strain.spatial.empty`."""
    out = empty(tri.shape, tri.dtype)
    _gather_rows_into(order, tri, out)
    return out


@numba.njit(**PARALLEL_OPTS)
def _gather_rows_into(order, tri, out):
    for t in numba.prange(tri.shape[0]):
        for k in range(3):
            out[t, k] = order[tri[t, k]]


def filter_chunks(n: int) -> int:
    """Node ranges of the chunked filter kernels: one per thread (the result does not depend on it)."""
    return max(1, min(numba.get_num_threads(), n))


@numba.njit(**INLINE_OPTS)
def _push_distinct(best, i, d):
    """Insert edge length d into node i's three smallest distinct lengths best[i] (ascending).

    Branch-free (min/max selects): the comparisons are unpredictable, and the branchy
    insertion took 3.5x longer at 1e6 particles."""
    b0 = best[i, 0]
    b1 = best[i, 1]
    b2 = best[i, 2]
    # each edge is seen twice (two triangles): a length already present inserts nothing
    # (bitwise |: a short-circuit "or" compiles to the branches this avoids)
    d = np.inf if (d == b0) | (d == b1) | (d == b2) else d
    best[i, 0] = min(b0, d)
    best[i, 1] = min(b1, max(b0, d))
    best[i, 2] = min(b2, max(b1, d))


@numba.njit(**INLINE_OPTS)
def _push_edge(X, best, i, j, lo, hi):
    """Edge i-j: its length into the spacing lists of those of i, j that lie in [lo, hi)."""
    own_i = (lo <= i) & (i < hi)
    own_j = (lo <= j) & (j < hi)
    if own_i | own_j:
        dx = X[j, 0] - X[i, 0]
        dy = X[j, 1] - X[i, 1]
        d = np.sqrt(dx * dx + dy * dy)  # the same bits from either end
        if own_i:
            _push_distinct(best, i, d)
        if own_j:
            _push_distinct(best, j, d)


def _edge_spacing_chunks_body(X, tri, n_chunks, best, h):
    n = X.shape[0]
    for c in numba.prange(n_chunks):
        # each chunk owns the nodes [lo, hi): it reads every triangle, writes only its own nodes
        lo = c * n // n_chunks
        hi = (c + 1) * n // n_chunks
        # its rows first touched here, by the thread that uses them: np.full would fill all (24 B per
        # node, fresh pages at 3 us each on this VM) in one thread before the parallel loop
        for i in range(lo, hi):
            best[i, 0] = np.inf
            best[i, 1] = np.inf
            best[i, 2] = np.inf
        for t in range(tri.shape[0]):
            a = tri[t, 0]
            b = tri[t, 1]
            e = tri[t, 2]
            _push_edge(X, best, a, b, lo, hi)
            _push_edge(X, best, b, e, lo, hi)
            _push_edge(X, best, e, a, lo, hi)
        for i in range(lo, hi):
            b0 = best[i, 0]
            b1 = best[i, 1]
            b2 = best[i, 2]
            if b0 == np.inf:
                h[i] = np.nan
            elif b1 == np.inf:
                h[i] = b0
            elif b2 == np.inf:
                h[i] = 0.5 * (b0 + b1)
            else:
                h[i] = (b0 + b1 + b2) / 3.0


_edge_spacing_kernel = numba.njit(**PARALLEL_OPTS)(_edge_spacing_chunks_body)
_edge_spacing_kernel_serial = numba.njit(**NUMBA_OPTS)(_edge_spacing_chunks_body)


def edge_spacing_chunks(X, tri, n_chunks, *, kernel=_edge_spacing_kernel):
    """(N,) per node, the mean of its three shortest distinct Delaunay edges, in one pass over the triangles
    (no node -> triangle CSR); chunks own node ranges, so any chunk count gives the same bits. The table of
    three lengths and the result from :func:`fem_strain.spatial.empty`."""
    n = X.shape[0]
    h = empty(n)
    kernel(X, tri, n_chunks, empty((n, 3)), h)
    return h


def edge_spacing_chunks_serial(X, tri, n_chunks):
    """:func:`edge_spacing_chunks` on one thread (its serial twin in the tests)."""
    return edge_spacing_chunks(X, tri, n_chunks, kernel=_edge_spacing_kernel_serial)


@numba.njit(**INLINE_OPTS)
def _triangle_test(X, tri, t, h_node, alpha, max_edge):
    """(keep, signed area) of triangle t: circumradius <= alpha h and longest edge <= max_edge h, h the
    mean spacing of its vertices; zero or negative area never kept."""
    a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
    e1x = X[b, 0] - X[a, 0]
    e1y = X[b, 1] - X[a, 1]
    e2x = X[c, 0] - X[a, 0]
    e2y = X[c, 1] - X[a, 1]
    e3x = X[c, 0] - X[b, 0]
    e3y = X[c, 1] - X[b, 1]
    la = np.sqrt(e1x * e1x + e1y * e1y)
    lb = np.sqrt(e2x * e2x + e2y * e2y)
    lc = np.sqrt(e3x * e3x + e3y * e3y)
    area = 0.5 * (e1x * e2y - e1y * e2x)
    h = (h_node[a] + h_node[b] + h_node[c]) / 3.0
    ok = False
    if area > 0.0:
        R = la * lb * lc / (4.0 * area)
        ok = R <= alpha * h and max(la, max(lb, lc)) <= max_edge * h
    return ok, area


def _filter_compact_body(X, tri, h_node, alpha, max_edge, n_chunks, area):
    m = tri.shape[0]
    starts = np.zeros(n_chunks + 1, dtype=np.int64)
    for c in numba.prange(n_chunks):
        # each chunk compacts its own range in place (row q <= row t: a row is read before it can be
        # overwritten), the areas into the same rows of ``area``
        lo = c * m // n_chunks
        hi = (c + 1) * m // n_chunks
        q = lo
        for t in range(lo, hi):
            ok, _ = _triangle_test(X, tri, t, h_node, alpha, max_edge)
            if ok:
                a, b, e = tri[t, 0], tri[t, 1], tri[t, 2]
                tri[q, 0] = a
                tri[q, 1] = b
                tri[q, 2] = e
                # the same expression as the test's: the same bits
                area[q] = 0.5 * ((X[b, 0] - X[a, 0]) * (X[e, 1] - X[a, 1]) - (X[b, 1] - X[a, 1]) * (X[e, 0] - X[a, 0]))
                q += 1
        starts[c + 1] = q - lo
    for c in range(n_chunks):
        starts[c + 1] += starts[c]
    # then the chunks' blocks moved down behind each other, in chunk order: a block's new place starts at or
    # before its old one (the earlier chunks kept at most their own rows), so a forward copy is safe, and
    # block c's new place may overlap block c - 1's old one, hence one after the other
    for c in range(1, n_chunks):
        lo = c * m // n_chunks
        dst = starts[c]
        for j in range(starts[c + 1] - dst):
            tri[dst + j, 0] = tri[lo + j, 0]
            tri[dst + j, 1] = tri[lo + j, 1]
            tri[dst + j, 2] = tri[lo + j, 2]
            area[dst + j] = area[lo + j]
    return starts[n_chunks]


_filter_kernel = numba.njit(**PARALLEL_OPTS)(_filter_compact_body)
_filter_kernel_serial = numba.njit(**NUMBA_OPTS)(_filter_compact_body)


def filter_triangles(X, tri, h_node, alpha, max_edge, n_chunks, *, kernel=_filter_kernel):
    """The filter test of every triangle and the compaction of the kept ones **in place** (``tri`` (M, 3) is
    overwritten): (kept (K, 3), signed area (K,)), views of the front of ``tri`` and of an (M,) array (from
    :func:`fem_strain.spatial.empty`), in triangle order; chunks own contiguous triangle ranges, so any chunk count gives the same
    arrays; the circumradius and edges are never stored."""
    area = empty(tri.shape[0])
    k = kernel(X, tri, h_node, alpha, max_edge, n_chunks, area)
    return tri[:k], area[:k]


def filter_triangles_serial(X, tri, h_node, alpha, max_edge, n_chunks):
    """:func:`filter_triangles` on one thread (its serial twin in the tests)."""
    return filter_triangles(X, tri, h_node, alpha, max_edge, n_chunks, kernel=_filter_kernel_serial)


def _node_triangles_chunks_body(tri, n_nodes, n_chunks, ptr, idx):
    """CSR of the triangles around each node into ptr (N+2,) int64 (its first N + 1 the indptr) and idx (3M,)
    of tri's dtype, each node's triangles in ascending order; chunks own node ranges (same arrays for any
    chunk count).

    Every pass runs on the chunks, none on one thread: the counts go to ptr[v + 2] and are summed
    within each chunk, the chunks' offsets are added in a second pass, and the fill uses ptr[v + 1]
    (the start of v) as v's cursor, which leaves it at the end of v, i.e. the start of v + 1: after
    the fill ptr[:N + 1] is the CSR's indptr, with no cursor copy and no serial prefix sum over the
    nodes. A chunk's cursors ptr[lo + 1 .. hi] are its own: ptr[lo + 1] got its final value from the
    chunk before in the offset pass, which ended before the fill began."""
    ptr[0] = 0
    ptr[1] = 0
    totals = np.zeros(n_chunks + 1, dtype=np.int64)
    for c in numba.prange(n_chunks):
        lo = c * n_nodes // n_chunks
        hi = (c + 1) * n_nodes // n_chunks
        for i in range(lo, hi):
            ptr[i + 2] = 0
        for t in range(tri.shape[0]):
            for k in range(3):
                v = tri[t, k]
                if lo <= v < hi:
                    ptr[v + 2] += 1
        s = 0
        for i in range(lo, hi):
            s += ptr[i + 2]
            ptr[i + 2] = s
        totals[c + 1] = s
    for c in range(n_chunks):
        totals[c + 1] += totals[c]
    for c in numba.prange(n_chunks):
        off = totals[c]
        for i in range(c * n_nodes // n_chunks, (c + 1) * n_nodes // n_chunks):
            ptr[i + 2] += off
    for c in numba.prange(n_chunks):
        lo = c * n_nodes // n_chunks
        hi = (c + 1) * n_nodes // n_chunks
        for t in range(tri.shape[0]):
            for k in range(3):
                v = tri[t, k]
                if lo <= v < hi:
                    q = ptr[v + 1]
                    idx[q] = t
                    ptr[v + 1] = q + 1


_node_triangles_kernel = numba.njit(**PARALLEL_OPTS)(_node_triangles_chunks_body)
_node_triangles_kernel_serial = numba.njit(**NUMBA_OPTS)(_node_triangles_chunks_body)


def node_triangles(tri, n_nodes, n_chunks, *, kernel=_node_triangles_kernel):
    """CSR of the triangles around each node (indptr (N+1,) int64, indices (3M,) of tri's dtype, each node's
    triangles in ascending order; any chunk count gives the same arrays), from :func:`fem_strain.spatial.empty`:
    every vertex of every triangle is one entry, so the sizes are known up front."""
    ptr = empty(n_nodes + 2, np.int64)
    idx = empty(3 * tri.shape[0], tri.dtype)
    kernel(tri, n_nodes, n_chunks, ptr, idx)
    return ptr[:n_nodes + 1], idx


def node_triangles_serial(tri, n_nodes, n_chunks):
    """:func:`node_triangles` on one thread (its serial twin in the tests)."""
    return node_triangles(tri, n_nodes, n_chunks, kernel=_node_triangles_kernel_serial)


@dataclass
class ReferenceMesh:
    """The filtered triangulation of one reference configuration.

    All arrays are in the *sorted* order: ``points[k] = X[order[k]]`` where X
    is the positions array the mesh was built from.

    points: (N, 2) float64 sorted reference positions.
    order: (N,) int64, sorted -> original index.
    triangles: (M, 3) int32 (int64 beyond 2**31 entries) kept triangles (sorted indices, CCW), ordered
        by their smallest vertex so that neighbouring triangles are neighbours in memory.
    area: (M,) triangle areas in the reference configuration.
    spacing: (N,) local particle spacing used by the filter.
    node_indptr, node_tris: CSR of the kept triangles around each node (indptr int64, node_tris of the
        triangles' dtype).
    has_element: (N,) bool.
    n_delaunay: number of Delaunay triangles before filtering.
    """

    points: np.ndarray
    order: np.ndarray
    triangles: np.ndarray
    area: np.ndarray
    spacing: np.ndarray
    node_indptr: np.ndarray
    node_tris: np.ndarray
    has_element: np.ndarray
    n_delaunay: int
    alpha: float
    max_edge: float | None
    timings: dict = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return self.points.shape[0]

    def triangles_original(self) -> np.ndarray:
        """(M, 3) triangles indexed in the original (unsorted) order, in the dtype of ``triangles``
        (int32 while the indices fit: 12 B per triangle instead of 24)."""
        return _gather_rows(self.order, self.triangles)

    def to_skfem(self):
        """``skfem.MeshTri`` on the sorted points (vertices without a triangle included)."""
        from skfem import MeshTri

        return MeshTri(np.ascontiguousarray(self.points.T), np.ascontiguousarray(self.triangles.T, dtype=np.int64))


def _delaunay(points: np.ndarray, backend: str, n_chunks: int) -> np.ndarray:
    """Delaunay triangles of the sorted points, int32 where they fit, ordered by smallest vertex."""
    from .delaunay import delaunay_by_first_vertex

    return delaunay_by_first_vertex(points, backend=backend, n_chunks=n_chunks)


def build_mesh(
    points,
    radius=None,
    *,
    alpha: float = 1.5,
    max_edge: float | None = None,
    delaunay_backend: str = "auto",
) -> ReferenceMesh:
    """Triangulate and filter reference positions.

    points: (N, 2) float64 reference positions (validated, finite).
    radius: (N,) particle radii or None (spacing then from Delaunay edges).
    alpha: keep triangles with circumradius <= alpha * local spacing.
    max_edge: also drop triangles whose longest edge exceeds max_edge * spacing.
    Raises InputError if nothing triangulable remains (collinear or < 3 distinct points).
    """
    timings = {}
    t0 = time.perf_counter()
    points = np.ascontiguousarray(points, dtype=np.float64)
    n = points.shape[0]
    if n < 3:
        raise InputError(f"at least 3 particles are needed for a triangulation, got {n}")
    order = morton_order(points)
    P = take_rows(points, order)
    timings["sort"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    chunks = filter_chunks(n)
    # int32 indices while they fit (half the memory and bandwidth of int64), ordered by smallest vertex
    # in the triangulation's own output pass: every later pass then reads neighbouring vertices
    tri = _delaunay(P, delaunay_backend, chunks)
    timings["triangulation"] = time.perf_counter() - t0
    n_delaunay = int(tri.shape[0])
    if n_delaunay == 0:
        raise InputError(
            f"the {n} reference positions do not span an area (all collinear or coincident): no triangle can be formed"
        )

    t0 = time.perf_counter()
    if radius is not None:
        h_node = np.take(np.asarray(radius, dtype=np.float64), order)
        h_node *= 2.0  # the same bits as 2.0 * r[order], without a second (N,) temporary
    else:
        h_node = edge_spacing_chunks(P, tri, chunks)
    # compacted in place: the kept rows, still in first-vertex order, are the front of the triangulation's
    # own array (no second (M, 3) array of fresh pages)
    kept, area = filter_triangles(P, tri, h_node, alpha, np.inf if max_edge is None else max_edge, chunks)
    del tri
    indptr, node_tris = node_triangles(kept, n, chunks)
    has_element = indptr[1:] != indptr[:-1]  # np.diff would make an (N,) int64 temporary first
    timings["filter"] = time.perf_counter() - t0
    if kept.shape[0] == 0:
        raise InputError(
            f"no triangle passed the mesh filter (alpha={alpha}, max_edge={max_edge}) out of "
            f"{n_delaunay} Delaunay triangles; the particles are too sparse for the spacing, increase alpha"
        )
    return ReferenceMesh(
        points=P,
        order=order,
        triangles=kept,
        area=area,
        spacing=h_node,
        node_indptr=indptr,
        node_tris=node_tris,
        has_element=has_element,
        n_delaunay=n_delaunay,
        alpha=alpha,
        max_edge=max_edge,
        timings=timings,
    )


# A series of snapshots is usually analysed against one reference: triangulate it once.
# The cache is bounded by bytes, not by a count (four meshes of 4e6 particles held several GB).
# Sizes are counted live: recovery attaches arrays to a cached mesh (its neighbour CSR) after
# it was stored. Least recently used meshes go first.
_CACHE: OrderedDict[tuple, ReferenceMesh] = OrderedDict()
_CACHE_LOCK = threading.Lock()
MESH_CACHE_ENV = "FEM_STRAIN_MESH_CACHE_BYTES"
DEFAULT_MESH_CACHE_BYTES = 1 << 30  # 1 GiB: ~140 B per particle with the recovery's neighbour CSR: one 7e6 mesh, seven of 1e6
_cache_budget: int | None = None  # None: from MESH_CACHE_ENV, else DEFAULT_MESH_CACHE_BYTES

_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


def _parse_bytes(value, where: str) -> int:
    """A byte count from an int or a string such as "0", "512M", "2G", "1.5g", "300000000"."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        n = int(value)
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kmgt]?)i?b?\s*", str(value).lower())
        if m is None:
            raise InputError(f"{where}: expected a byte count such as 0, 500000000, 512M or 2G, got {value!r}")
        n = int(float(m.group(1)) * _UNITS[m.group(2)])
    if n < 0:
        raise InputError(f"{where}: the mesh cache budget must be >= 0 bytes (0 disables the cache), got {value!r}")
    return n


def _mesh_nbytes(mesh: ReferenceMesh) -> int:
    """Bytes of the arrays a mesh holds, including tuples of arrays attached later (``_neighbours``)."""
    total = 0
    for v in vars(mesh).values():
        for a in (v if isinstance(v, (tuple, list)) else (v,)):
            if isinstance(a, np.ndarray):
                total += a.nbytes
    return int(total)


def mesh_cache_bytes() -> int:
    """The mesh cache budget in bytes (see :func:`set_mesh_cache_bytes`)."""
    if _cache_budget is not None:
        return _cache_budget
    env = os.environ.get(MESH_CACHE_ENV)
    if env is None or not env.strip():
        return DEFAULT_MESH_CACHE_BYTES
    return _parse_bytes(env, f"environment variable {MESH_CACHE_ENV}")


def set_mesh_cache_bytes(budget) -> int:
    """Bound the FEM mesh cache to ``budget`` bytes; returns the previous budget.

    budget: bytes (int) or a string such as ``"512M"``, ``"2G"``; ``0`` disables
    the cache; ``None`` restores the default (``FEM_STRAIN_MESH_CACHE_BYTES`` from
    the environment, else 1 GiB). Least recently used meshes are evicted until
    the rest fit; a mesh larger than the budget is simply not cached.
    """
    global _cache_budget
    previous = mesh_cache_bytes()
    _cache_budget = None if budget is None else _parse_bytes(budget, "set_mesh_cache_bytes")
    with _CACHE_LOCK:
        _evict(mesh_cache_bytes(), 0)
    return previous


def clear_mesh_cache() -> None:
    """Drop every cached mesh (frees their memory once no result refers to them)."""
    with _CACHE_LOCK:
        _CACHE.clear()


def mesh_cache_info() -> dict:
    """``{"entries", "bytes", "budget", "sizes"}``: what the mesh cache holds now (sizes oldest first)."""
    with _CACHE_LOCK:
        sizes = [_mesh_nbytes(m) for m in _CACHE.values()]
    return {"entries": len(sizes), "bytes": int(sum(sizes)), "budget": mesh_cache_bytes(), "sizes": sizes}


def _evict(budget: int, incoming: int) -> None:
    """Drop least recently used entries until ``incoming`` more bytes fit in ``budget`` (lock held)."""
    total = sum(_mesh_nbytes(m) for m in _CACHE.values())
    while _CACHE and total + incoming > budget:
        _, mesh = _CACHE.popitem(last=False)
        total -= _mesh_nbytes(mesh)


def _in_cache(mesh: ReferenceMesh) -> bool:
    return any(m is mesh for m in _CACHE.values())


def cached_mesh_has_room(mesh: ReferenceMesh, extra: int) -> bool:
    """True if ``mesh`` is in the cache and would still fit the budget with ``extra`` more bytes attached."""
    budget = mesh_cache_bytes()
    with _CACHE_LOCK:
        return _in_cache(mesh) and _mesh_nbytes(mesh) + int(extra) <= budget


def attach_to_cached_mesh(mesh: ReferenceMesh, name: str, value) -> bool:
    """Keep ``value`` (an array or a tuple of arrays, e.g. the recovery's fit factor) on a cached mesh as
    attribute ``name``, counted in the budget: attached only if the mesh is in the cache and still fits the
    budget with it; older meshes are then evicted, least recently used first, until all fit. Returns whether
    it was attached."""
    budget = mesh_cache_bytes()
    extra = sum(a.nbytes for a in (value if isinstance(value, tuple) else (value,)) if isinstance(a, np.ndarray))
    with _CACHE_LOCK:
        if not _in_cache(mesh) or _mesh_nbytes(mesh) + extra > budget:
            return False
        setattr(mesh, name, value)
        for key in [k for k, m in _CACHE.items() if m is mesh]:
            _CACHE.move_to_end(key)  # most recently used: evicted last
        _evict(budget, 0)
    return True


def _content_digest(points, radius) -> str:
    """SHA-256 of the bytes of the positions (and radii): it runs on the CPU's SHA instructions,
    measured 1.4-1.7x faster than BLAKE2b here (0.016 against 0.027 s for 1e6 positions and radii;
    two threads on halves gained nothing more)."""
    h = hashlib.sha256(np.ascontiguousarray(points).reshape(-1).view(np.uint8))
    if radius is not None:
        h.update(np.ascontiguousarray(radius).reshape(-1).view(np.uint8))
    return h.hexdigest()


def cached_mesh(points, radius=None, **options) -> tuple[ReferenceMesh, bool]:
    """:func:`build_mesh` with an LRU cache bounded by bytes (:func:`set_mesh_cache_bytes`), keyed
    by the bytes of the reference positions (and radii and options). Returns (mesh, was_cached)."""
    key = (_content_digest(points, radius), points.shape, radius is not None, tuple(sorted(options.items())))
    budget = mesh_cache_bytes()  # a bad environment value fails here, before the work
    with _CACHE_LOCK:
        mesh = _CACHE.get(key)
        if mesh is not None:
            _CACHE.move_to_end(key)
            return mesh, True
        _evict(budget, 0)  # meshes may have grown since they were stored
    mesh = build_mesh(points, radius, **options)
    nbytes = _mesh_nbytes(mesh)
    if nbytes <= budget:
        with _CACHE_LOCK:
            _evict(budget, nbytes)
            _CACHE[key] = mesh
    return mesh, False
