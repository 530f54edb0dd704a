"""Parallel recovery kernels against their serial twins and naive references.

The recoveries split the nodes into contiguous chunks, one per thread, each with its own work
arrays: the result must not depend on the chunk count. ``scatter_rows`` puts the sorted nodes back
in the caller's order.
"""
import numpy as np
import pytest

from fem_strain import recovery as rc
from fem_strain.mesh import build_mesh


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(11)
    g = np.stack(np.meshgrid(np.arange(36), np.arange(28)), -1).reshape(-1, 2).astype(float)
    X = g + rng.uniform(-0.3, 0.3, g.shape)
    X = X[~((X[:, 0] > 12) & (X[:, 0] < 20) & (X[:, 1] > 14))]  # a notch: boundary fans
    X = X[rng.permutation(len(X))]
    x = X + 0.02 * np.c_[np.sin(X[:, 1] / 5), X[:, 0] ** 2 / 400] + 0.01 * np.tanh((X[:, 0] - 18) / 1.5)[:, None]
    mesh = build_mesh(X)
    xs = x[mesh.order]
    from fem_strain.methods.fem import p1_gradients

    He, _ = p1_gradients(mesh.points, xs, mesh.triangles)
    return mesh, xs, He


def _lattice_with_duplicates_mesh():
    """Co-circular points (an exact lattice: the Delaunay choice among ties is arbitrary) with exact
    duplicates (nodes in no triangle) and a hole (boundary fans inside the cloud)."""
    g = np.stack(np.meshgrid(np.arange(30), np.arange(24)), -1).reshape(-1, 2).astype(float)
    g = g[~((abs(g[:, 0] - 15) < 4) & (abs(g[:, 1] - 12) < 3))]
    X = np.vstack([g, g[::7]])
    return build_mesh(X[np.random.default_rng(5).permutation(len(X))])


@pytest.mark.parametrize("which", ["notch", "lattice"])
def test_node_neighbours_match_serial_twin_and_sets(scene, which):
    mesh = scene[0] if which == "notch" else _lattice_with_duplicates_mesh()
    if which == "lattice":
        assert (~mesh.has_element).sum() >= len(np.arange(0, 30 * 24, 7)) - 20  # the duplicates' second copies
    ptr, idx = rc.node_neighbours(mesh.triangles, mesh.node_indptr, mesh.node_tris, 2)
    for chunks in (1, 3):
        ptr_s, idx_s = rc.node_neighbours_serial(mesh.triangles, mesh.node_indptr, mesh.node_tris, chunks)
        np.testing.assert_array_equal(ptr, ptr_s)
        np.testing.assert_array_equal(idx, idx_s)
    for chunks in (1, 5, 64):  # chunk ranges of one node, empty ones past a few nodes' worth
        ptr_p, idx_p = rc.node_neighbours(mesh.triangles, mesh.node_indptr, mesh.node_tris, chunks)
        np.testing.assert_array_equal(ptr, ptr_p)
        np.testing.assert_array_equal(idx, idx_p)
    assert ptr[0] == 0 and ptr[-1] == idx.shape[0] and (np.diff(ptr) >= 0).all()
    assert idx.dtype == mesh.triangles.dtype
    nbrs = [set() for _ in range(mesh.n_points)]
    for a, b, c in mesh.triangles.tolist():
        nbrs[a] |= {b, c}
        nbrs[b] |= {a, c}
        nbrs[c] |= {a, b}
    for i in range(mesh.n_points):
        got = idx[ptr[i]:ptr[i + 1]].tolist()
        assert len(got) == len(set(got)) and set(got) == nbrs[i]
        # the order the patch sums depend on: the next vertex (CCW) of each of the node's triangles in
        # their CSR order, then the previous vertices that are no next vertex, in the same order
        fan = [mesh.triangles[t].tolist() for t in mesh.node_tris[mesh.node_indptr[i]:mesh.node_indptr[i + 1]]]
        nxt = [r[(r.index(i) + 1) % 3] for r in fan]
        prv = [r[(r.index(i) + 2) % 3] for r in fan]
        assert got == nxt + [v for v in prv if v not in nxt]


def test_node_neighbours_of_pinched_and_open_fans():
    """A vertex where two fans meet at a point (two boundary neighbours missing from the next
    vertices), an open fan, a closed one: serial and parallel twins against sets, any chunk count."""
    from fem_strain.mesh import node_triangles

    P = np.array([[0, 0], [1, 0], [0.5, 1], [-1, 0], [-0.5, -1], [2, 1], [1.5, 2], [2.5, 2]], float)
    tri = np.array([[0, 1, 2], [0, 3, 4], [1, 5, 2], [5, 7, 6], [2, 5, 6]], np.int32)  # CCW
    assert all((P[b] - P[a])[0] * (P[c] - P[a])[1] - (P[b] - P[a])[1] * (P[c] - P[a])[0] > 0 for a, b, c in tri)
    indptr, node_tris = node_triangles(tri, len(P), 1)
    runs = [rc.node_neighbours(tri, indptr, node_tris, c) for c in (1, 2, 3)]
    runs += [rc.node_neighbours_serial(tri, indptr, node_tris, c) for c in (1, 4)]
    for ptr, idx in runs[1:]:
        np.testing.assert_array_equal(ptr, runs[0][0])
        np.testing.assert_array_equal(idx, runs[0][1])
    ptr, idx = runs[0]
    assert idx[ptr[0]:ptr[1]].tolist() == [1, 3, 2, 4]  # pinched at 0: next 1, 3; previous 2, 4
    assert sorted(idx[ptr[2]:ptr[3]].tolist()) == [0, 1, 5, 6]
    assert sorted(idx[ptr[5]:ptr[6]].tolist()) == [1, 2, 6, 7]


@pytest.mark.parametrize("name", ["adaptive", "ppr", "average"])
def test_recoveries_independent_of_chunks_and_scatter(scene, name):
    mesh, xs, He = scene
    nb_ptr, nb_idx = rc.mesh_neighbours(mesh)
    args = (mesh.points, xs, nb_ptr, nb_idx, mesh.node_indptr, mesh.node_tris, mesh.triangles, mesh.area)
    if name == "adaptive":
        def out():
            return np.empty((mesh.n_points, 2, 2))

        runs = [rc._adaptive(*args, 16, 0.15, rc._stamps(c, mesh.n_points), True, out()) for c in (1, 2, 5)]
        # the kernel fills its stamps and outputs itself: stamp rows full of node numbers (every patch
        # would look grown already if they were kept) and an output full of numbers give the same bits
        junk = np.tile(np.arange(mesh.n_points, dtype=np.int32), (2, 1))
        runs.append(rc._adaptive(*args, 16, 0.15, junk, True, np.ones((mesh.n_points, 2, 2))))
        # without the indicator (the default path): the same H and levels, and no indicator array
        for c in (1, 2):
            H, level, ind = rc._adaptive(*args, 16, 0.15, rc._stamps(c, mesh.n_points), False, out())
            np.testing.assert_array_equal(H, runs[0][0])
            np.testing.assert_array_equal(level, runs[0][1])
            assert ind.shape == (0,)
        assert rc.adaptive_recovery(mesh, xs, indicator=False)[2] is None
    elif name == "ppr":
        runs = [rc._ppr(*args, 9, c) for c in (1, 2, 5)]
    else:
        runs = [(rc._area_average(He, mesh.area, mesh.node_indptr, mesh.node_tris),)]
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            np.testing.assert_array_equal(a, b)
    H_sorted, _ = rc.recover(name, mesh, xs, He)
    np.testing.assert_array_equal(H_sorted, runs[0][0])
    assert np.isfinite(H_sorted).all()
    H = rc.scatter_rows(H_sorted, mesh.order)
    want = np.empty_like(H_sorted)
    want[mesh.order] = H_sorted
    np.testing.assert_array_equal(H, want)


def _adaptive_twin(mesh, U, He, threshold=0.15, min_patch=16, tol=1e-10):
    """The adaptive recovery written plainly: ring patches from Python sets, the scaled cubic Vandermonde
    matrix, its normal equations and a nested Cholesky of the leading 3 / 6 / 10 terms with the same pivot rule."""
    n = mesh.n_points
    nbrs = [set() for _ in range(n)]
    for a, b, c in mesh.triangles.tolist():
        nbrs[a] |= {b, c}
        nbrs[b] |= {a, c}
        nbrs[c] |= {a, b}
    avg = rc._area_average(He, mesh.area, mesh.node_indptr, mesh.node_tris)
    H = np.full((n, 2, 2), np.nan)
    level = np.zeros(n, dtype=np.int8)
    indicator = np.full(n, np.nan)
    X = mesh.points
    for i in range(n):
        if mesh.node_indptr[i + 1] == mesh.node_indptr[i]:
            continue
        patch, front = {i}, {i}
        for ring in range(3):
            if ring >= 2 and len(patch) >= min_patch:
                break
            front = set().union(*(nbrs[j] for j in front)) - patch
            patch |= front
        idx = np.array(sorted(patch))
        d = X[idx] - X[i]
        h = np.sqrt((d ** 2).sum(1).max())
        k = 10 if len(idx) >= 13 else (6 if len(idx) >= 7 else 3)
        ok = 0
        if h > 0 and len(idx) >= 3:
            x, y = (d / h).T
            B = np.stack([x ** 0, x, y, x * x, x * y, y * y, x ** 3, x * x * y, x * y * y, y ** 3], 1)[:, :k]
            u = U[idx] - U[i]
            G, r = B.T @ B, B.T @ u
            Lc = np.zeros((k, k))
            for j in range(k):  # Cholesky column by column, stopped at the first small pivot
                s = G[j, j] - Lc[j, :j] @ Lc[j, :j]
                if not s > tol * G.diagonal().max():
                    break
                Lc[j, j] = np.sqrt(s)
                Lc[j + 1:, j] = (G[j + 1:, j] - Lc[j + 1:, :j] @ Lc[j, :j]) / Lc[j, j]
                ok = j + 1
        deg = 3 if ok >= 10 else (2 if ok >= 6 else (1 if ok >= 3 else 0))
        if deg == 0:
            H[i], level[i] = avg[i], 3
            continue
        res = {}
        for dd in range(1, deg + 1):  # residual sum of squares of the degree-dd least-squares fit
            kd = (1, 3, 6, 10)[dd]
            coef = np.linalg.solve(G[:kd, :kd], r[:kd])
            res[dd] = ((u - B[:, :kd] @ coef) ** 2).sum()
        total = (u ** 2).sum()
        rho = np.sqrt(res[deg] / res[1]) if deg > 1 and res[1] > 1e-12 * total else 0.0
        indicator[i] = rho
        if rho > threshold:
            H[i], level[i] = avg[i], 4
            continue
        H[i] = coef[1:3].T / h
        level[i] = 3 - deg
    return H, level, indicator


def test_adaptive_matches_plain_twin(scene):
    """The lane-batched kernel (gathered patches, vectorised moment sums, eight Cholesky factorisations at once)
    gives the plain least-squares fit's gradient, fit degree and fallback decision at every node."""
    mesh, xs, He = scene
    H, level, indicator = rc.adaptive_recovery(mesh, xs)
    H_t, level_t, ind_t = _adaptive_twin(mesh, xs - mesh.points, He)
    counts = np.bincount(level, minlength=5)
    assert counts[0] > 0.5 * mesh.n_points and counts[4] > 0, counts  # cubic fits and indicator fallbacks both occur
    np.testing.assert_array_equal(level, level_t)
    np.testing.assert_allclose(H, H_t, rtol=0, atol=1e-10 * np.abs(H_t[np.isfinite(H_t)]).max())
    fit = np.isfinite(ind_t)
    np.testing.assert_array_equal(np.isfinite(indicator), fit)
    np.testing.assert_allclose(indicator[fit], ind_t[fit], rtol=1e-6, atol=1e-9)


def test_grow_patch_branch_free_matches_capped_loop():
    """The branch-free ring growth gives the same patch, in the same order, as the plain capped loop, also when
    the cap truncates a patch (a fan node of degree 40)."""
    import numba

    @numba.njit
    def plain(i, nb_ptr, nb_idx, min_rings, max_rings, min_patch, cap, stamp, patch):
        n_patch = 1
        patch[0] = i
        stamp[i] = i
        lo, hi = 0, 1
        for ring in range(max_rings):
            if ring >= min_rings and n_patch >= min_patch:
                break
            for q in range(lo, hi):
                jq = patch[q]
                for p in range(nb_ptr[jq], nb_ptr[jq + 1]):
                    j = nb_idx[p]
                    if stamp[j] != i and n_patch < cap:
                        stamp[j] = i
                        patch[n_patch] = j
                        n_patch += 1
            lo, hi = hi, n_patch
        return n_patch

    rng = np.random.default_rng(5)
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    X = np.r_[[[0.0, 0.0]], np.c_[np.cos(t), np.sin(t)], rng.uniform(-3, 3, (300, 2))]
    mesh = build_mesh(X, alpha=1e9)
    nb_ptr, nb_idx = rc.node_neighbours(mesh.triangles, mesh.node_indptr, mesh.node_tris, 2)
    deg = int(np.diff(nb_ptr).max())
    for cap in (192, 30, 12):
        s1 = np.full(mesh.n_points, -1, dtype=np.int32)
        s2 = np.full(mesh.n_points, -1, dtype=np.int64)
        p1 = np.empty(cap + deg, dtype=np.int64)
        p2 = np.empty(cap + deg, dtype=np.int64)
        for i in range(mesh.n_points):
            n1 = rc._grow_patch(i, nb_ptr, nb_idx, 2, 3, 16, cap, s1, p1)
            n2 = plain(i, nb_ptr, nb_idx, 2, 3, 16, cap, s2, p2)
            assert n1 == n2 and (p1[:n1] == p2[:n2]).all()


def test_kept_factor_gives_identical_recovery(scene):
    """The factor kept for a fixed reference (patches, Cholesky factors, 1 / h) reproduces the cold kernel bit for
    bit, for any displacement field on that mesh and any chunk count."""
    mesh, xs, He = scene
    factor = rc.adaptive_factor(mesh, keep=False)
    assert factor.packed.shape == (mesh.n_points, 55) and factor.patch_ptr[-1] == factor.patch_idx.size
    rng = np.random.default_rng(3)
    U = xs - mesh.points
    for V in (xs, mesh.points + U * 3.0 + 0.01 * rng.standard_normal(U.shape)):
        cold = rc.adaptive_recovery(mesh, V)
        for c in (1, 3):
            warm = rc._adaptive_reuse(mesh.points, V, factor.patch_ptr, factor.patch_idx, factor.packed, factor.fit_ok,
                                      factor.inv_h, mesh.node_indptr, mesh.node_tris, mesh.triangles, mesh.area, 0.15,
                                      c, True, np.full((mesh.n_points, 2, 2), np.nan))
            for a, b in zip(cold, warm):
                np.testing.assert_array_equal(a, b)
            lean = rc.adaptive_recovery(mesh, V, factor=factor, indicator=False)
            np.testing.assert_array_equal(lean[0], cold[0])
            np.testing.assert_array_equal(lean[1], cold[1])
            assert lean[2] is None
    assert np.bincount(rc.adaptive_recovery(mesh, V, factor=factor)[1], minlength=5)[4] > 0  # noise: fallbacks
    with pytest.raises(ValueError):
        rc.adaptive_recovery(mesh, xs, factor=factor, min_patch=9)


def test_fallbacks_average_the_element_gradients_bit_for_bit(scene):
    """The fits' fallback evaluates the P1 gradients of a node's triangles itself (no (M, 2, 2) array on the default
    path): at every fallback node of the adaptive recovery, and of the gauge at every node, it is the area average
    of ``p1_gradients``' element gradients to the last bit (the same formula, the same order)."""
    mesh, xs, He = scene
    avg = rc.area_average(mesh, He)
    rng = np.random.default_rng(8)
    noisy = xs + 0.05 * rng.standard_normal(xs.shape)  # grain-scale noise: the indicator falls back nearly everywhere
    for x in (xs, noisy):
        H, level, _ = rc.adaptive_recovery(mesh, x)
        from fem_strain.methods.fem import p1_gradients

        want = rc.area_average(mesh, p1_gradients(mesh.points, x, mesh.triangles)[0])
        fb = level >= 3
        assert fb.sum() > (0.5 * mesh.n_points if x is noisy else 0)
        np.testing.assert_array_equal(H[fb], want[fb])
    # the gauge's fallback (a length too short for any neighbour: every node falls back)
    Hg, level_g, _ = rc.gauge_recovery(mesh, xs, 1e-3)
    assert (level_g[mesh.has_element] == 3).all()
    np.testing.assert_array_equal(Hg, avg)


def test_p1_jacobians_and_deferred_element_gradients_are_the_eager_bits(scene):
    """The default path evaluates J_e alone (p1_jacobians) and the element gradients only when an element field is
    read: both are p1_gradients' arrays bit for bit, and a result's element fields equal the eager path's."""
    from fem_strain import compute_strain
    from fem_strain.methods.fem import p1_gradients, p1_jacobians

    mesh, xs, He = scene
    H, Je = p1_gradients(mesh.points, xs, mesh.triangles)
    np.testing.assert_array_equal(p1_jacobians(mesh.points, xs, mesh.triangles), Je)
    X = mesh.points[np.argsort(mesh.order)]
    x = xs[np.argsort(mesh.order)]
    lazy = compute_strain(X, x, fields=("E12", "J"), warn=False)
    assert callable(lazy.element._H)  # nothing evaluated yet
    eager = compute_strain(X, x, fields=("E12", "J"), recovery="average", warn=False)  # reads He up front
    np.testing.assert_array_equal(lazy.mesh.triangles, eager.mesh.triangles)
    for name in ("E12", "J", "F"):
        np.testing.assert_array_equal(lazy.element[name], eager.element[name])
    np.testing.assert_array_equal(lazy.element_flags["inverted"], Je <= 0)
    # the default path's inverted flags without J_e: the same test on the same bits, folded elements included
    from fem_strain.methods import fem
    from fem_strain.methods.fem import p1_inverted

    fold = xs.copy()
    fold[::5] = fold[::5][::-1]  # scrambles a fifth of the current positions: many triangles turn over
    Je_fold = p1_jacobians(mesh.points, fold, mesh.triangles)
    inv = p1_inverted(mesh.points, fold, mesh.triangles)
    assert inv.dtype == np.bool_ and 0 < inv.sum() < inv.size
    np.testing.assert_array_equal(inv, Je_fold <= 0)
    out = fem.compute(X, fold[np.argsort(mesh.order)], fields=("J",))
    np.testing.assert_array_equal(out.element["flags"]["inverted"], inv)
    assert callable(out.element["J"])  # J_e itself on first use, the eager bits
    np.testing.assert_array_equal(out.element["J"](), Je_fold)
