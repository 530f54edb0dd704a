"""The chunked (parallel) mesh-filter kernels against their serial twins and naive numpy references.

Each chunked kernel splits the nodes into ranges owned by one chunk, so its result must be
bit-identical for any chunk count and for the parallel and serial compilations of the same body.
The numpy references restate the filter of mesh.py's docstring independently.
"""
import numpy as np
import pytest

from fem_strain import mesh as fm
from fem_strain.delaunay import delaunay, delaunay_by_first_vertex


def _clouds():
    rng = np.random.default_rng(7)
    jitter = np.stack(np.meshgrid(np.arange(40), np.arange(30)), -1).reshape(-1, 2).astype(float)
    jitter += rng.uniform(-0.3, 0.3, jitter.shape)
    lattice = np.stack(np.meshgrid(np.arange(25), np.arange(20)), -1).reshape(-1, 2).astype(float)  # co-circular
    dup = np.vstack([jitter[:300], jitter[:20]])  # duplicates: nodes in no triangle
    # a concave free surface: slivers across the notch must go
    notch = jitter[~((jitter[:, 0] > 15) & (jitter[:, 0] < 25) & (jitter[:, 1] > 12))]
    for name, P in (("jittered", jitter), ("lattice", lattice), ("duplicates", dup), ("notch", notch)):
        P = np.ascontiguousarray(P[fm.morton_order(P)])
        tri = delaunay(P)
        yield name, P, np.ascontiguousarray(tri, dtype=np.int32)


def _spacing_twin(P, tri):
    """Mean of each node's three shortest distinct incident edge lengths (NaN without an edge)."""
    n = P.shape[0]
    e = np.vstack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]).astype(np.int64)
    e = np.vstack([e, e[:, ::-1]])
    d = np.sqrt(((P[e[:, 1]] - P[e[:, 0]]) ** 2).sum(axis=1))
    h = np.full(n, np.nan)
    for i in range(n):
        ds = np.unique(d[e[:, 0] == i])[:3]  # unique: sorted, distinct
        if ds.size:
            h[i] = ds.sum() / ds.size if ds.size < 3 else (ds[0] + ds[1] + ds[2]) / 3.0
    return h


def _keep_twin(P, tri, h, alpha, max_edge):
    a, b, c = (P[tri[:, k]] for k in range(3))
    la = np.linalg.norm(b - a, axis=1)
    lb = np.linalg.norm(c - a, axis=1)
    lc = np.linalg.norm(c - b, axis=1)
    area = 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        R = np.where(area > 0, la * lb * lc / (4 * area), np.inf)
    hm = h[tri].mean(axis=1)
    return (area > 0) & (R <= alpha * hm * (1 + 1e-12)) & (np.maximum(np.maximum(la, lb), lc) <= max_edge * hm), area


@pytest.mark.parametrize("chunks", [1, 3, 7])
def test_chunked_filter_kernels_match_serial_twins_and_references(chunks):
    for name, P, tri in _clouds():
        n = P.shape[0]
        h = fm.edge_spacing_chunks(P, tri, chunks)
        np.testing.assert_array_equal(h, fm.edge_spacing_chunks_serial(P, tri, 1), err_msg=name)
        np.testing.assert_allclose(h, _spacing_twin(P, tri), rtol=1e-14, err_msg=name)
        if name == "duplicates":
            assert np.isnan(h).sum() == 20  # the second copy of each duplicate is in no triangle
        # by smallest vertex, ties by Delaunay order, straight from the triangulation's output pass
        srt = delaunay_by_first_vertex(P, n_chunks=chunks)
        assert srt.dtype == np.int32
        np.testing.assert_array_equal(srt, tri[np.argsort(tri.min(axis=1), kind="stable")])
        np.testing.assert_array_equal(fm.edge_spacing_chunks(P, srt, chunks), h)  # any triangle order
        for alpha, max_edge in ((1.5, np.inf), (0.8, 1.2)):
            # the kernels compact their input in place: each gets its own copy
            work = srt.copy()
            kept, area = fm.filter_triangles(P, work, h, alpha, max_edge, chunks)
            assert np.shares_memory(kept, work) and kept.shape[0] <= work.shape[0]
            kept_s, area_s = fm.filter_triangles_serial(P, srt.copy(), h, alpha, max_edge, 1)
            np.testing.assert_array_equal(kept, kept_s)
            np.testing.assert_array_equal(area, area_s)
            keep, area_twin = _keep_twin(P, srt, h, alpha, max_edge)
            np.testing.assert_array_equal(kept, srt[keep], err_msg=f"{name} alpha={alpha}")
            np.testing.assert_array_equal(area, area_twin[keep])
            assert kept.dtype == srt.dtype
            ip, it = fm.node_triangles(kept, n, chunks)
            ip_s, it_s = fm.node_triangles_serial(kept, n, 1)
            np.testing.assert_array_equal(ip, ip_s)
            np.testing.assert_array_equal(it, it_s)
            np.testing.assert_array_equal(ip, np.r_[0, np.cumsum(np.bincount(kept.ravel(), minlength=n))])
            for i in range(0, n, 37):
                np.testing.assert_array_equal(it[ip[i]:ip[i + 1]], np.flatnonzero((kept == i).any(axis=1)))
            for more in (n, n + 5):  # a chunk per node, and empty chunks
                ip_m, it_m = fm.node_triangles(kept, n, more)
                np.testing.assert_array_equal(ip_m, ip)
                np.testing.assert_array_equal(it_m, it)
        if name == "notch":
            assert (~keep).sum() > 10  # the slivers across the notch are dropped


def test_build_mesh_int32_indices_and_original_order():
    name, P, tri = next(_clouds())
    perm = np.random.default_rng(3).permutation(P.shape[0])
    m = fm.build_mesh(P[perm])
    assert m.triangles.dtype == np.int32 and m.node_tris.dtype == np.int32
    orig = m.triangles_original()
    assert orig.dtype == np.int32  # what res.mesh.triangles holds: 12 B per triangle
    np.testing.assert_array_equal(orig, m.order[m.triangles])


@pytest.mark.parametrize("chunks", [1, 2, 5])
def test_morton_order_radix_sort_matches_a_stable_numpy_sort(chunks):
    """The packed-word radix sort against numpy's stable argsort of the Z-order codes computed
    independently (bit interleaving in Python integers), ties in input order."""
    rng = np.random.default_rng(11)
    # a dense cloud (many shared codes at 8 bits: ties), a far offset, a tall strip, exact duplicates
    clouds = [rng.random((5000, 2)), rng.random((3000, 2)) * [1e-3, 1.0] + 1e6, np.repeat(rng.random((700, 2)), 3, axis=0)]
    for P in clouds:
        for bits in (16, 8):
            lo = P.min(axis=0)
            scale = ((1 << bits) - 1) / float(np.max(P.max(axis=0) - lo))
            q = ((P - lo) * scale).astype(np.uint64)
            codes = np.zeros(len(P), np.uint64)
            for b in range(16):  # bit b of x goes to bit 2 b, of y to 2 b + 1
                codes |= ((q[:, 0] >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b)
                codes |= ((q[:, 1] >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b + 1)
            ref = np.argsort(codes, kind="stable")
            order = fm.morton_order(P, bits=bits, n_chunks=chunks)
            assert order.dtype == np.int64
            np.testing.assert_array_equal(order, ref)
            keys = np.empty(len(P), np.uint64)
            fm._morton_keys(P, lo[0], lo[1], scale, keys)
            np.testing.assert_array_equal(fm._sort_high_words_serial(keys.copy(), np.ones_like(keys), 1), ref)
    with pytest.raises(ValueError, match="bits"):
        fm.morton_order(clouds[0], bits=17)


def test_take_rows_and_the_result_never_holds_the_callers_snapshot_arrays():
    from fem_strain import Snapshot, compute_strain
    from fem_strain.spatial import take_rows

    P = np.random.default_rng(5).random((1001, 2))
    order = np.random.default_rng(6).permutation(1001)
    np.testing.assert_array_equal(take_rows(P, order), P[order])
    ref, cur = Snapshot(P), Snapshot(P * 1.01)
    res = compute_strain(ref, cur, fields=("J",), warn=False)
    assert not np.shares_memory(res.reference_positions, ref.positions)
    assert not np.shares_memory(res.current_positions, cur.positions)
    np.testing.assert_array_equal(res.reference_positions, ref.positions)


def test_empty_allocates_either_way_and_the_mesh_does_not_depend_on_it(monkeypatch):
    from fem_strain import spatial

    for shape, dtype in (((7, 3), np.int32), (5, np.uint64), ((4, 2, 2), np.float64), (0, np.int64)):
        for limit in (spatial._HEAP_BLOCK_MAX, 0):  # numpy's allocation, then numba's
            monkeypatch.setattr(spatial, "_HEAP_BLOCK_MAX", limit)
            a = spatial.empty(shape, dtype)
            assert a.shape == ((shape,) if isinstance(shape, int) else shape) and a.dtype == dtype
            assert a.flags.c_contiguous and a.flags.writeable
    monkeypatch.setattr(spatial, "_HEAP_BLOCK_MAX", 32 << 20)
    P = np.random.default_rng(8).random((3000, 2))
    want = fm.build_mesh(P)
    monkeypatch.setattr(spatial, "_HEAP_BLOCK_MAX", 0)  # every array of the mesh from numba's allocator
    got = fm.build_mesh(P)
    for name in ("points", "order", "triangles", "area", "spacing", "node_indptr", "node_tris", "has_element"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
