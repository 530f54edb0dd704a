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
    return mesh, xs - mesh.points, He


def test_node_neighbours_match_serial_twin_and_sets(scene):
    mesh = scene[0]
    ptr, idx = rc.node_neighbours(mesh.triangles, mesh.node_indptr, mesh.node_tris)
    ptr_s, idx_s = rc.node_neighbours_serial(mesh.triangles, mesh.node_indptr, mesh.node_tris)
    np.testing.assert_array_equal(ptr, ptr_s)
    np.testing.assert_array_equal(idx, idx_s)
    assert idx.dtype == mesh.triangles.dtype
    nbrs = [set() for _ in range(mesh.n_points)]
    for a, b, c in mesh.triangles.tolist():
        nbrs[a] |= {b, c}
        nbrs[b] |= {a, c}
        nbrs[c] |= {a, b}
    for i in range(mesh.n_points):
        got = idx[ptr[i]:ptr[i + 1]].tolist()
        assert len(got) == len(set(got)) and set(got) == nbrs[i]


@pytest.mark.parametrize("name", ["adaptive", "ppr", "average"])
def test_recoveries_independent_of_chunks_and_scatter(scene, name):
    mesh, U, He = scene
    nb_ptr, nb_idx = rc.mesh_neighbours(mesh)
    args = (mesh.points, U, nb_ptr, nb_idx, mesh.node_indptr, mesh.node_tris, He, mesh.area)
    if name == "adaptive":
        runs = [rc._adaptive(*args, 16, 0.15, c) for c in (1, 2, 5)]
    elif name == "ppr":
        runs = [rc._ppr(*args, 9, c) for c in (1, 2, 5)]
    else:
        runs = [(rc._area_average(He, mesh.area, mesh.node_indptr, mesh.node_tris),)]
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            np.testing.assert_array_equal(a, b)
    H_sorted, _ = rc.recover(name, mesh, U, He)
    np.testing.assert_array_equal(H_sorted, runs[0][0])
    assert np.isfinite(H_sorted).all()
    H = rc.scatter_rows(H_sorted, mesh.order)
    want = np.empty_like(H_sorted)
    want[mesh.order] = H_sorted
    np.testing.assert_array_equal(H, want)
