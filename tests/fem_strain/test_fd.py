"""method="fd": differences exact for quadratics (interior, edges, next to holes), IDW twin, masks, flags."""
import numpy as np
import pytest

from fem_strain.methods import fd
from fem_strain import InputError
from fem_strain.strain import compute_strain


def _lattice(nx=21, ny=16, h=0.05):
    gx, gy = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h)
    return np.column_stack([gx.ravel(), gy.ravel()])


def _quad(X):
    """A quadratic displacement field and its exact gradient."""
    a, b = X[:, 0], X[:, 1]
    u = np.column_stack([0.3 * a * a - 0.2 * a * b + 0.1 * b, 0.25 * b * b + 0.15 * a * b - 0.05 * a])
    H = np.empty((len(X), 2, 2))
    H[:, 0, 0] = 0.6 * a - 0.2 * b
    H[:, 0, 1] = -0.2 * a + 0.1
    H[:, 1, 0] = 0.15 * b - 0.05
    H[:, 1, 1] = 0.5 * b + 0.15 * a
    return u, H


def test_second_order_differences_exact_for_quadratics_including_edges():
    # particles on the grid nodes: IDW hits them exactly, and central and
    # one-sided 2nd-order differences are both exact for a quadratic field
    X = _lattice()
    u, H = _quad(X)
    out = fd.compute(X, X + u, fields=("E11",), grid_shape=(21, 16))
    assert not out.flags["outside_grid"].any()
    np.testing.assert_allclose(out.H, H, atol=1e-12)
    g = out.grid
    assert g["H"].shape == (16, 21, 2, 2) and g["valid"].all() and (g["order"] == 2).all()
    np.testing.assert_allclose(g["x"], np.arange(21) * 0.05, atol=1e-15)


def test_one_sided_next_to_a_masked_hole():
    X = _lattice(41, 41, 0.025)
    hole = np.hypot(X[:, 0] - 0.5, X[:, 1] - 0.5) < 0.2
    X = X[~hole]
    u, H = _quad(X)
    out = fd.compute(X, X + u, fields=(), grid_shape=(41, 41), mask_distance=0.9)
    assert out.grid["mask"].sum() > 100  # the hole is masked, not filled
    assert not out.flags["outside_grid"].any()
    np.testing.assert_allclose(out.H, H, atol=1e-11)


def test_first_order_when_only_two_nodes_in_a_direction():
    # a 2-row strip: the y derivative is first order, exact for u linear in y
    X = _lattice(11, 2, 0.1)
    u = np.column_stack([0.2 * X[:, 0] ** 2 + 0.3 * X[:, 1], -0.4 * X[:, 1]])
    # IDW: particles on the nodes are hit exactly, so only the differences are tested
    out = fd.compute(X, X + u, fields=(), grid_shape=(11, 2), interpolation="idw")
    assert (out.grid["order"] == 1).all()
    np.testing.assert_allclose(out.H[:, 0, 0], 0.4 * X[:, 0], atol=1e-12)
    np.testing.assert_allclose(out.H[:, 0, 1], 0.3, atol=1e-12)
    np.testing.assert_allclose(out.H[:, 1, 1], -0.4, atol=1e-12)


def _idw_twin(X, u, nodes, k, power):
    d = np.hypot(nodes[:, None, 0] - X[None, :, 0], nodes[:, None, 1] - X[None, :, 1])
    idx = np.argsort(d, axis=1)[:, :k]
    dk = np.take_along_axis(d, idx, axis=1)
    w = 1.0 / dk ** power
    return np.einsum("mk,mkc->mc", w, u[idx]) / w.sum(axis=1)[:, None], dk[:, 0]


@pytest.mark.parametrize("knn", ["cells", "kdtree"])
def test_idw_and_mask_against_brute_force(knn):
    rng = np.random.default_rng(2)
    X = rng.uniform(0, 1, (600, 2))
    X = X[X[:, 1] < 0.6 + 0.2 * np.sin(6 * X[:, 0])]  # an irregular free surface
    u = np.column_stack([np.sin(X[:, 0]), X[:, 0] * X[:, 1]])
    out = fd.compute(X, X + u, fields=(), k=5, power=1.5, knn=knn, interpolation="idw")
    g = out.grid
    gx, gy = np.meshgrid(g["x"], g["y"])
    nodes = np.column_stack([gx.ravel(), gy.ravel()])
    U, d0 = _idw_twin(X, u, nodes, 5, 1.5)
    masked = d0 > 1.5 * out.info["mean_spacing"]
    np.testing.assert_array_equal(g["mask"].ravel(), masked)
    assert masked.sum() > 50
    np.testing.assert_allclose(g["u"].reshape(-1, 2)[~masked], U[~masked], atol=1e-13)
    assert np.isnan(g["u"].reshape(-1, 2)[masked]).all()


def test_particle_in_a_cell_of_masked_nodes_is_flagged():
    # two blocks and one lone particle in the middle of a grid cell of the gap between them
    L = _lattice(11, 11, 0.1)
    X = np.vstack([L, L + [2.0, 0.0], [[1.55, 0.55]]])
    out = fd.compute(X, X * 1.01, fields=("E11",), grid_spacing=0.1, mask_distance=0.5)
    assert out.flags["outside_grid"][-1] and out.flags["outside_grid"].sum() == 1
    r = compute_strain(X, X * 1.01, method="fd", fields=("E11",), grid_spacing=0.1, mask_distance=0.5, warn=False)
    assert np.isnan(r["E11"][-1]) and np.isfinite(r["E11"][:-1]).all()
    assert r.grid["E11"].shape == r.grid["mask"].shape


def test_exact_hits_and_grid_fields():
    X = _lattice(5, 5, 0.25)
    x = X * [1.2, 0.9]
    r = compute_strain(X, x, method="fd", fields=("E11", "E22", "J"), grid_shape=(5, 5))
    np.testing.assert_allclose(r["E11"], 0.5 * (1.44 - 1), atol=1e-13)
    np.testing.assert_allclose(r.grid["J"], 1.08, atol=1e-13)
    np.testing.assert_allclose(r.grid["u"][..., 0], np.broadcast_to(0.2 * r.grid["x"], (5, 5)), atol=1e-15)


@pytest.mark.parametrize("opts", [{"grid_shape": "100000x100000"}, {"grid_spacing": 1e308}, {"grid_spacing": 1e9},
                                  {"grid_spacing": 1e-9}])
def test_absurd_grids_are_refused_cleanly(opts):
    """Found by the service's option fuzz: these used to raise MemoryError/OverflowError."""
    X = np.random.default_rng(0).random((300, 2))
    with pytest.raises(InputError, match="grid"):
        compute_strain(X, X * 1.1, method="fd", **opts)


# --- interpolation="mls" (the default): exact for affine maps, second order, and the paper's procedure as yardstick

from fem_strain.benchmark import get_deformation, make_layout  # noqa: E402
from fem_strain.benchmark.paper_fd import paper_fd_gradient  # noqa: E402


def _holed_sandbox(n=2500, seed=1):
    L = make_layout("sandbox", n, seed=seed)
    X = L.positions
    hole = np.hypot(X[:, 0] - 1.2, X[:, 1] - 0.25) < 0.08  # a pore: masked nodes inside the material
    return L, X[~hole]


def test_mls_is_exact_for_an_affine_map_at_free_surfaces_and_holes():
    _, X = _holed_sandbox()
    d = get_deformation("affine")
    out = fd.compute(X, d(X), fields=())
    A = np.array([[1.3, 0.4], [-0.2, 0.8]])
    ok = ~out.flags["outside_grid"]
    assert ok.mean() > 0.99 and out.grid["mask"].sum() > 50
    assert np.abs(out.H[ok] - (A - np.eye(2))).max() < 1e-10
    g = out.grid
    assert np.abs(g["H"][g["valid"]] - (A - np.eye(2))).max() < 1e-10
    # the paper's IDW is not exact even for a uniform strain
    H_idw = fd.compute(X, d(X), fields=(), interpolation="idw").H
    assert np.nanmax(np.abs(H_idw - (A - np.eye(2)))) > 1e-2


def _fd_rms(layout, n, dname, seed=0, **opts):
    L = make_layout(layout, n, seed=seed)
    X = L.positions
    d = get_deformation(dname)
    x = d(X)
    H = d.H(X)
    bnd = L.boundary_distance(X) < 2.0 * L.spacing
    Hm = compute_strain(X, x, method="fd", fields=("H",), warn=False, **opts)["H"]
    Hp = paper_fd_gradient(X, x)

    def rms(G, m):
        return float(np.sqrt(np.nanmean(((G - H) ** 2).sum(axis=(1, 2))[m])))

    return len(X), rms(Hm, ~bnd), rms(Hm, bnd), rms(Hp, bnd)


def test_mls_converges_at_second_order():
    """RMS error of H vs N on the smooth nonlinear map: rate 2 in the spacing (measured 1.9-2.1), IDW none."""
    sizes = (1000, 4000, 16000)
    for layout in ("jittered", "packing"):
        rows = [_fd_rms(layout, n, "nonlinear") for n in sizes]
        h = 1.0 / np.sqrt([r[0] for r in rows])
        for k in (1, 2):  # interior and boundary band
            rate = np.polyfit(np.log(h), np.log([r[k] for r in rows]), 1)[0]
            assert 1.7 < rate < 2.5, (layout, k, rate, rows)
        assert rows[-1][1] < 2e-4  # measured 0.9-1.0e-4 at N = 16000 (IDW: 4e-2)


@pytest.mark.parametrize("layout", ["jittered", "packing", "sandbox"])
def test_mls_boundary_band_beats_the_paper_procedure(layout):
    """Boundary-band RMS of H at most a third of the paper's FD (IDW of 4, central differences, copied edges)."""
    _, _, bnd, paper = _fd_rms(layout, 3000, "nonlinear", seed=2)
    assert bnd < paper / 3  # measured: about 1/100
    if layout != "sandbox":
        # the bench's shear band (half-width 0.03, about 3 spacings here); measured 0.24-0.25
        _, _, bnd, paper = _fd_rms(layout, 10000, "shear_band", seed=2)
        assert bnd < paper / 3


def test_paper_procedure_as_written():
    """Particles on the nodes (IDW hits them exactly): interior central differences exact for a quadratic, edges copied."""
    X = _lattice(11, 9, 0.1)
    u, H = _quad(X)
    Hp = paper_fd_gradient(X, X + u, grid_spacing=0.1)
    ij = np.round(X / 0.1).astype(int)
    inner = (ij[:, 0] > 0) & (ij[:, 0] < 10) & (ij[:, 1] > 0) & (ij[:, 1] < 8)
    np.testing.assert_allclose(Hp[inner], H[inner], atol=1e-12)
    # an edge particle carries the H of its inner neighbour (the corner: the diagonal one)
    for p in np.nonzero(~inner)[0]:
        q = np.nonzero((ij == np.clip(ij[p], [1, 1], [9, 7])).all(axis=1))[0][0]
        np.testing.assert_allclose(Hp[p], H[q], atol=1e-12)


def test_smoothing_length_sets_the_mls_support():
    L = make_layout("jittered", 2000, seed=3)
    X = L.positions
    x = get_deformation("nonlinear")(X)
    a = fd.compute(X, x, fields=(), smoothing_factor=5.0)
    b = fd.compute(X, x, fields=(), smoothing_length=5.0 * fd.mean_spacing(X))
    np.testing.assert_array_equal(a.H, b.H)
    assert a.info["mls_radius"] == pytest.approx(5.0 * fd.mean_spacing(X))
    c = fd.compute(X, x, fields=())
    assert c.info["mls_radius"] == pytest.approx(fd.MLS_RADIUS_FACTOR * fd.mean_spacing(X))
    assert np.abs(a.H - c.H).max() > 1e-6  # a different gauge is a different answer
    with pytest.raises(InputError, match="interpolation='mls'"):
        compute_strain(X, x, method="fd", interpolation="idw", smoothing_factor=4.0)
    with pytest.raises(InputError, match="not both"):
        compute_strain(X, x, method="fd", smoothing_factor=4.0, smoothing_length=0.1)
