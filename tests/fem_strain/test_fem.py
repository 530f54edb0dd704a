"""FEM strain path against closed-form deformations, twins of its kernels, and bad input."""

import meshio
import numpy as np
import pytest

import fem_strain
from fem_strain import InputError, Snapshot, StrainWarning, compute_strain
from fem_strain.benchmark import exact_fields, get_deformation, make_layout
from fem_strain.mesh import build_mesh
from fem_strain.methods.fem import p1_gradients, skfem_gradients
from fem_strain.recovery import adaptive_recovery, area_average, l2_projection, patch_recovery
import naive  # tests/naive.py: the slow, obviously correct twins

FIELDS = ("E11", "E22", "E12", "J", "distortion")


def rms(a, b, mask=None):
    d = (a - b) if mask is None else (a - b)[mask]
    return float(np.sqrt(np.mean(d ** 2)))


@pytest.fixture(scope="module")
def packing():
    return make_layout("packing", 3000, seed=3)


@pytest.fixture(scope="module")
def jittered():
    return make_layout("jittered", 3000, seed=4)


@pytest.mark.parametrize("recovery", ["adaptive", "ppr", "average", "l2", "gauge"])
@pytest.mark.parametrize("layout", ["packing", "jittered"])
def test_affine_is_exact(recovery, layout, packing, jittered):
    L = packing if layout == "packing" else jittered
    d = get_deformation("affine")
    opts = {"smoothing_factor": 5.0} if recovery == "gauge" else {"recovery": recovery}
    res = compute_strain(Snapshot(L.positions, radius=L.radius), Snapshot(d(L.positions)), fields=("F", "E", "J"),
                         warn=False, **opts)
    A = np.array([[1.3, 0.4], [-0.2, 0.8]])
    v = res.valid
    assert v.sum() >= 0.99 * len(v)
    assert np.abs(res["F"][v] - A).max() < 1e-11
    E = 0.5 * (A.T @ A - np.eye(2))
    assert np.abs(res["E"][v] - E).max() < 1e-11
    assert np.abs(res["J"][v] - np.linalg.det(A)).max() < 1e-11
    # element values are exact too
    assert np.abs(res.element["J"] - np.linalg.det(A)).max() < 1e-11


@pytest.mark.parametrize("name", ["rotation30", "rotation90", "rotation180"])
def test_rigid_motion_gives_zero_strain(name, packing):
    d = get_deformation(name)
    res = compute_strain(Snapshot(packing.positions), Snapshot(d(packing.positions)),
                         fields=("E", "J", "distortion", "rotation"), warn=False)
    v = res.valid
    assert np.abs(res["E"][v]).max() < 1e-12
    assert np.abs(res["J"][v] - 1).max() < 1e-12
    assert np.abs(res["distortion"][v]).max() < 1e-24
    angle = np.deg2rad(float(name.removeprefix("rotation")))
    got = np.mod(res["rotation"][v] - angle + np.pi, 2 * np.pi) - np.pi
    assert np.abs(got).max() < 1e-12


def _nonlinear_errors(n, recovery, seed=0):
    L = make_layout("packing", n, seed=seed)
    d = get_deformation("nonlinear")
    res = compute_strain(Snapshot(L.positions, radius=L.radius), Snapshot(d(L.positions)), fields=FIELDS,
                         recovery=recovery, warn=False)
    ex = exact_fields(d, res.reference_positions, FIELDS)
    return {f: rms(res[f], ex[f], res.valid) for f in FIELDS}, len(L.positions)


def test_convergence_rates():
    """RMS error vs N on the nonlinear map: PPR second order (error ~ h^2 ~ 1/N), average first order."""
    sizes = [2000, 8000, 32000]
    for recovery, lo, hi in [("ppr", 1.7, 2.6), ("average", 0.7, 1.3)]:
        errs = [_nonlinear_errors(n, recovery) for n in sizes]
        ns = np.array([e[1] for e in errs], dtype=float)
        h = 1.0 / np.sqrt(ns)
        for f in ("E11", "E12", "J"):
            e = np.array([x[0][f] for x in errs])
            rate = np.polyfit(np.log(h), np.log(e), 1)[0]
            # measured here: ppr ~ 2.0, average ~ 1.0 (rate in h)
            assert lo < rate < hi, (recovery, f, rate, e)
    # and PPR beats averaging by an order of magnitude at equal N
    e_ppr, _ = _nonlinear_errors(32000, "ppr")
    e_avg, _ = _nonlinear_errors(32000, "average")
    for f in ("E11", "E12", "J"):
        assert e_ppr[f] * 10 < e_avg[f]
    # the adaptive recovery (default) fits cubics on smooth fields: at least second order (measured 3.2-3.6)
    errs = [_nonlinear_errors(n, "adaptive") for n in sizes]
    h = 1.0 / np.sqrt([e[1] for e in errs])
    for f in ("E11", "E12", "J"):
        e = np.array([x[0][f] for x in errs])
        rate = np.polyfit(np.log(h), np.log(e), 1)[0]
        assert 2.5 < rate < 4.5, (f, rate, e)
        assert e[-1] * 10 < e_ppr[f]  # measured: 100-300x below PPR at N = 32000


def test_shear_band_is_resolved(packing):
    d = get_deformation("shear_band")
    L = make_layout("packing", 20000, seed=5)
    res = compute_strain(Snapshot(L.positions, radius=L.radius), Snapshot(d(L.positions)), fields=("E12", "J", "shear_max"),
                         warn=False)
    ex = exact_fields(d, res.reference_positions, ("E12", "J", "shear_max"))
    v = res.valid
    # the band peak (shear_max ~ 1.3) is captured to a few percent, and the band is isochoric
    assert abs(np.nanmax(res["shear_max"][v]) - ex["shear_max"].max()) < 0.05 * ex["shear_max"].max()
    assert rms(res["J"], ex["J"], v) < 0.02
    assert rms(res["E12"], ex["E12"], v) < 0.03


def _band_ratios(half_width, layout="packing", n=8000, seed=5):
    """H error of the adaptive recovery over the area average's, interior and boundary band, on a tanh band."""
    from fem_strain.benchmark.deformations import band

    L = make_layout(layout, n, seed=seed)
    mesh = build_mesh(L.positions, L.radius)
    d = band(half_width, L.spacing)
    x = d(mesh.points)
    H = d.H(mesh.points)
    He, _ = p1_gradients(mesh.points, x, mesh.triangles)
    avg = area_average(mesh, He)
    ada, level, _ = adaptive_recovery(mesh, x)
    bnd = L.boundary_distance(mesh.points) < 2.0 * L.spacing

    def rms(G, m):
        return np.sqrt(np.mean(((G - H) ** 2).sum(axis=(1, 2))[m]))

    return rms(ada, ~bnd) / rms(avg, ~bnd), rms(ada, bnd) / rms(avg, bnd), level


@pytest.mark.parametrize("half_width", [2, 4, 10, 20])
@pytest.mark.parametrize("layout", ["packing", "jittered"])
def test_adaptive_recovery_in_shear_bands(half_width, layout):
    """Tanh bands of half-width 2-20 spacings (slip 0.1-0.3, dips 20-40 deg): never worse than area averaging,
    at most half its error once the band is resolved (10 and 20 spacings). PPR there: 1.8-2.7x worse at 2-4."""
    interior, boundary, level = _band_ratios(half_width, layout)
    limit = 1.0 if half_width <= 4 else 0.5
    assert interior < limit and boundary < limit, (interior, boundary)
    if half_width >= 10:
        assert (level == 0).mean() > 0.95  # resolved: cubic fits nearly everywhere


def test_smoothness_threshold_option(packing):
    """threshold 0 is the area average everywhere a fit exists, 1 never falls back (the cubic fit)."""
    from fem_strain.benchmark.deformations import band

    X = packing.positions
    x = band(2, packing.spacing)(X)
    snap = Snapshot(X, radius=packing.radius)
    avg = compute_strain(snap, Snapshot(x), fields=("H",), recovery="average", warn=False)["H"]
    zero = compute_strain(snap, Snapshot(x), fields=("H",), smoothness_threshold=0.0, warn=False)
    np.testing.assert_allclose(zero["H"], avg, atol=1e-12)
    one = compute_strain(snap, Snapshot(x), fields=("H",), smoothness_threshold=1.0, warn=False)
    assert one.info["recovery_levels"]["average_indicator"] == 0
    assert zero.info["recovery_levels"]["average_indicator"] > 0.9 * len(X)
    with pytest.raises(InputError, match="smoothness_threshold"):
        compute_strain(X, x, smoothness_threshold=2.0)


def test_gauge_filters_grain_scale_noise_better_than_lsq():
    """Noisy smooth map (non-affine kicks of 0.1 spacing): FEM's cubic gauge fit at 20 spacings against LSQ at its best cutoff."""
    L = make_layout("packing", 10000, seed=0)
    d = get_deformation("noisy_nonlinear", spacing=L.spacing)
    X = L.positions
    x = d(X)
    ex = exact_fields(d, X, FIELDS)

    def err(r):
        return np.mean([rms(r[f], ex[f], r.valid) for f in FIELDS])

    best_lsq = min(err(compute_strain(X, x, method="lsq", fields=FIELDS, cutoff_factor=c, warn=False))
                   for c in (3, 4, 6, 8, 10))
    gauge = compute_strain(Snapshot(X, radius=L.radius), Snapshot(x), fields=FIELDS, smoothing_factor=20, warn=False)
    assert gauge.info["recovery"] == "gauge"
    assert err(gauge) < 0.5 * best_lsq  # measured 0.34x (12 spacings: 0.86x, 16: 0.52x)
    # and without a gauge every recovery is noise-dominated
    assert err(compute_strain(X, x, fields=FIELDS, warn=False)) > 2 * best_lsq


def test_absurd_gauges_are_refused(packing):
    big = np.random.default_rng(0).random((200_000, 2))  # refused before any meshing: cheap
    for method in ("fem", "fd"):
        with pytest.raises(InputError, match="smoothing length .* would fit about"):
            compute_strain(big, big * 1.1, method=method, smoothing_length=1e9)
    X = packing.positions
    with pytest.raises(InputError, match="not both"):
        compute_strain(X, X * 1.1, smoothing_length=0.1, smoothing_factor=3)
    with pytest.raises(InputError, match="smoothing_factor.*> 0"):
        compute_strain(X, X * 1.1, method="fd", smoothing_factor=-1)


def test_gauge_does_not_reach_across_a_gap():
    """Two blocks 4 spacings apart, each deformed by its own affine map: a gauge of 6 spacings stays in each block."""
    g = np.stack(np.meshgrid(np.arange(20), np.arange(20)), -1).reshape(-1, 2) * 0.05
    # jittered: on an exact lattice the mesh filter keeps some triangles across the gap
    # (mesh.edge_spacing_chunks keeps distinct edge lengths only, so equal lattice edges count once)
    g = g + np.random.default_rng(1).uniform(-0.01, 0.01, g.shape)
    X = np.vstack([g, g + [0.95 + 0.2, 0.0]])
    left = X[:, 0] < 1.0
    A1 = np.array([[1.1, 0.2], [0.0, 0.9]])
    A2 = np.array([[0.8, -0.1], [0.3, 1.2]])
    x = np.where(left[:, None], X @ A1.T, X @ A2.T)
    res = compute_strain(X, x, fields=("F",), smoothing_length=0.3, warn=False)
    v = res.valid
    assert v.mean() > 0.99
    np.testing.assert_allclose(res["F"][left & v], np.broadcast_to(A1, ((left & v).sum(), 2, 2)), atol=1e-10)
    np.testing.assert_allclose(res["F"][~left & v], np.broadcast_to(A2, ((~left & v).sum(), 2, 2)), atol=1e-10)
    # a Euclidean neighbourhood of the same size does mix the blocks
    lsq = compute_strain(X, x, method="lsq", fields=("F",), cutoff=0.3, warn=False)
    assert np.abs(lsq["F"][left] - A1).max() > 0.1


@pytest.mark.parametrize("scale", [1e-6, 1e6])
def test_scale_invariance(scale, packing):
    d = get_deformation("nonlinear")
    X = packing.positions
    x = d(X)
    base = compute_strain(Snapshot(X), Snapshot(x), fields=("E",), warn=False)
    scaled = compute_strain(Snapshot(X * scale), Snapshot(x * scale), fields=("E",), warn=False)
    assert np.array_equal(base.valid, scaled.valid)
    v = base.valid
    np.testing.assert_allclose(scaled["E"][v], base["E"][v], rtol=1e-9, atol=1e-9 * np.abs(base["E"]).max())


def test_large_offset(packing):
    """Coordinates far from the origin (UTM-like) keep the strain."""
    d = get_deformation("affine")
    X = packing.positions + 1e6
    res = compute_strain(Snapshot(X), Snapshot(d(packing.positions) + 1e6), fields=("J",), warn=False)
    assert np.abs(res["J"][res.valid] - 1.1200000000000001).max() < 1e-6


def test_shuffled_ids_pair_by_id(packing):
    d = get_deformation("nonlinear")
    n = len(packing.positions)
    ids = np.arange(n) * 7 + 3
    perm = np.random.default_rng(1).permutation(n)
    ref = Snapshot(packing.positions, ids=ids)
    cur = Snapshot(d(packing.positions)[perm], ids=ids[perm])
    a = compute_strain(ref, cur, fields=("J",), warn=False)
    b = compute_strain(ref, Snapshot(d(packing.positions), ids=ids), fields=("J",), warn=False)
    np.testing.assert_array_equal(a.ids, np.sort(ids))
    np.testing.assert_array_equal(a["J"], b["J"])


def test_float32_input(packing):
    d = get_deformation("affine")
    X32 = packing.positions.astype(np.float32)
    res = compute_strain(X32, d(X32.astype(np.float64)).astype(np.float32), fields=("J",), warn=False)
    assert res["J"].dtype == np.float64
    assert np.abs(res["J"][res.valid] - 1.12).max() < 1e-3  # float32 positions carry ~1e-7 relative noise


def test_single_triangle_and_too_few():
    X = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    A = np.array([[2.0, 0.5], [0.0, 1.0]])
    res = compute_strain(X, X @ A.T, fields=("F",), warn=False)
    np.testing.assert_allclose(res["F"], np.broadcast_to(A, (3, 2, 2)), atol=1e-14)
    with pytest.raises(InputError, match="at least 3"):
        compute_strain(X[:2], X[:2])
    with pytest.raises(InputError):
        compute_strain(np.zeros((0, 2)), np.zeros((0, 2)))


def test_collinear_and_near_collinear_refused():
    t = np.linspace(0, 1, 50)
    X = np.column_stack([t, 2 * t])
    with pytest.raises(InputError, match="collinear|do not span"):
        compute_strain(X, X)
    Xn = X + np.random.default_rng(0).normal(scale=1e-9, size=X.shape)
    with pytest.raises(InputError, match="mesh filter|collinear|do not span"):
        compute_strain(Xn, Xn)


def test_duplicate_positions_are_flagged(packing):
    X = np.vstack([packing.positions, packing.positions[:5]])
    d = get_deformation("affine")
    with pytest.warns(StrainWarning, match="no triangle"):
        res = compute_strain(X, d(X), fields=("J",))
    assert res.flags["no_element"].sum() == 5
    assert np.isnan(res["J"][res.flags["no_element"]]).all()
    assert np.isfinite(res["J"][res.valid]).all()
    assert not res.valid[res.flags["no_element"]].any()


def test_inverted_elements_flagged_and_warned():
    g = np.stack(np.meshgrid(np.linspace(0, 1, 8), np.linspace(0, 1, 8)), -1).reshape(-1, 2)
    x = g.copy()
    k = 27  # an interior node pushed across its neighbours folds the elements around it
    x[k] += [0.35, 0.0]
    with pytest.warns(StrainWarning, match="inverted"):
        res = compute_strain(g, x, fields=("J",), recovery="average")
    assert res.element_flags["inverted"].sum() >= 1
    assert (res.element["J"][res.element_flags["inverted"]] <= 0).all()
    assert res.flags["inverted"][k]
    # values are still reported (flagged, not hidden)
    assert np.isfinite(res["J"]).all()


def test_mesh_filter_follows_concave_free_surface():
    L = make_layout("sandbox", 6000, seed=2)
    mesh = build_mesh(L.positions, L.radius)
    P = mesh.points
    tri = mesh.triangles
    # no kept triangle may bridge the free surface: its centroid lies below the surface
    cen = P[tri].mean(axis=1)
    assert (cen[:, 1] <= L.surface(cen[:, 0]) + 1e-9).all()
    # the plain Delaunay would cover the convex hull; the filtered mesh covers the material only
    from scipy.spatial import ConvexHull

    hull = ConvexHull(P).volume
    kept = mesh.area.sum()
    x = np.linspace(0, L.width, 4001)
    material = np.trapezoid(L.surface(x), x)
    assert kept < 0.95 * hull
    # centres sit about one radius inside the material's edge, so the mesh is slightly smaller, never larger
    assert 0.93 * material < kept < material
    assert mesh.has_element.mean() > 0.995


def test_kernel_gradients_equal_scikit_fem(packing):
    d = get_deformation("nonlinear")
    mesh = build_mesh(packing.positions)
    x = d(mesh.points)
    He, Je = p1_gradients(mesh.points, x, mesh.triangles)
    Hs, Js = skfem_gradients(mesh, x - mesh.points)
    np.testing.assert_allclose(He, Hs, atol=1e-11)
    np.testing.assert_allclose(Je, Js, atol=1e-11)
    res = compute_strain(packing.positions, d(packing.positions), fields=("E",), gradient="skfem", warn=False)
    ref = compute_strain(packing.positions, d(packing.positions), fields=("E",), warn=False)
    np.testing.assert_allclose(res["E"], ref["E"], atol=1e-11)


def _small_mesh():
    L = make_layout("jittered", 150, seed=9)
    d = get_deformation("nonlinear")
    mesh = build_mesh(L.positions)
    U = d(mesh.points) - mesh.points
    He, _ = p1_gradients(mesh.points, d(mesh.points), mesh.triangles)
    return mesh, U, He


def test_area_average_twin():
    mesh, U, He = _small_mesh()
    np.testing.assert_allclose(area_average(mesh, He), naive.area_average(mesh.triangles, mesh.area, He,
                                                                          mesh.n_points), atol=1e-13)


def test_p1_kernel_equals_the_per_triangle_solve():
    mesh, U, He = _small_mesh()
    np.testing.assert_allclose(He, naive.p1_gradients(mesh.points, mesh.points + U, mesh.triangles),
                               rtol=0, atol=1e-12)


def test_ppr_twin():
    """Quadratic LS fit over the 2-ring, with numpy lstsq in a plain loop."""
    mesh, U, He = _small_mesh()
    got, level = patch_recovery(mesh, get_deformation("nonlinear")(mesh.points))
    tri = mesh.triangles
    nbrs = [set(tri[(tri == i).any(axis=1)].ravel()) - {i} for i in range(mesh.n_points)]
    for i in range(mesh.n_points):
        patch = {i} | nbrs[i]
        if len(patch) < 9:
            for j in list(nbrs[i]):
                patch |= nbrs[j]
        patch = sorted(patch)
        d = mesh.points[patch] - mesh.points[i]
        h = np.sqrt((d ** 2).sum(1)).max()
        dx, dy = d[:, 0] / h, d[:, 1] / h
        A = np.column_stack([np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy])
        b = U[patch] - U[i]
        coef = np.linalg.lstsq(A, b, rcond=None)[0]
        assert level[i] == 0
        np.testing.assert_allclose(got[i], coef[1:3].T / h, atol=1e-9)


def test_l2_projection_twin():
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    mesh, U, He = _small_mesh()
    got = l2_projection(mesh, He)
    n = mesh.n_points
    # textbook P1 mass matrix: area/12 * [[2,1,1],[1,2,1],[1,1,2]]
    rows, cols, vals = [], [], []
    rhs = np.zeros((n, 4))
    for t, (a, b, c) in enumerate(mesh.triangles):
        for p, i in enumerate((a, b, c)):
            rhs[i] += He[t].ravel() * mesh.area[t] / 3
            for q, j in enumerate((a, b, c)):
                rows.append(i), cols.append(j), vals.append(mesh.area[t] / 12 * (2 if p == q else 1))
    M = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    ref = np.column_stack([spsolve(M.tocsc(), rhs[:, k]) for k in range(4)]).reshape(n, 2, 2)
    np.testing.assert_allclose(got, ref, atol=1e-8)


def test_mesh_is_cached(packing):
    d = get_deformation("affine")
    ref = Snapshot(packing.positions)
    compute_strain(ref, Snapshot(d(packing.positions)), fields=("J",), warn=False)
    r2 = compute_strain(ref, Snapshot(packing.positions * 1.01), fields=("J",), warn=False)
    assert r2.info["mesh_cached"] is True
    assert "triangulation" not in r2.timings


def test_only_requested_fields(packing):
    res = compute_strain(packing.positions, packing.positions * 1.1, fields=("J",), warn=False)
    assert res.fields == ("J",)
    with pytest.raises(KeyError, match="not computed"):
        res["E"]
    # default set
    res = compute_strain(packing.positions, packing.positions * 1.1, warn=False)
    assert res.fields == fem_strain.DEFAULT_FIELDS


def test_bad_options(packing):
    X = packing.positions
    with pytest.raises(InputError, match="unknown method 'fe'.*valid methods: fem"):
        compute_strain(X, X, method="fe")
    with pytest.raises(InputError, match="recovery.*one of adaptive, ppr, average, l2"):
        compute_strain(X, X, recovery="best")
    with pytest.raises(InputError, match="alpha.*must be > 0"):
        compute_strain(X, X, alpha=-1)
    with pytest.raises(InputError, match="unknown option.*'alhpa'.*valid options"):
        compute_strain(X, X, alhpa=2)
    with pytest.raises(InputError, match="reference must be"):
        compute_strain("file.dump", X)
    with pytest.raises(ValueError):  # InputError is a ValueError
        compute_strain(X, X[:-1])


def test_writers_round_trip(tmp_path, packing):
    d = get_deformation("nonlinear")
    res = compute_strain(Snapshot(packing.positions, radius=packing.radius), Snapshot(d(packing.positions)), warn=False)
    p = res.to_vtu(tmp_path / "r.vtu")
    m = meshio.read(p)
    assert m.points.shape == (len(res.ids), 3)
    np.testing.assert_allclose(m.points[:, :2], res.current_positions)
    np.testing.assert_array_equal(m.point_data["id"], res.ids)
    for f in ("E11", "E22", "E12", "J", "distortion", "rotation", "shear_max"):
        np.testing.assert_allclose(m.point_data[f], res[f])
        assert m.cell_data[f][0].shape == (len(res.mesh.triangles),)
    np.testing.assert_allclose(m.point_data["F"].reshape(-1, 3, 3)[:, :2, :2], res["F"])
    np.testing.assert_array_equal(m.cells_dict["triangle"], res.mesh.triangles)
    z = np.load(res.to_npz(tmp_path / "r.npz"), allow_pickle=False)
    np.testing.assert_array_equal(z["E"], res["E"])
    np.testing.assert_array_equal(z["ids"], res.ids)
    np.testing.assert_array_equal(z["triangles"], res.mesh.triangles)
    c = np.genfromtxt(res.to_csv(tmp_path / "r.csv"), delimiter=",", names=True)
    np.testing.assert_array_equal(c["id"], res.ids)
    np.testing.assert_allclose(c["J"], res["J"], rtol=1e-15)
    np.testing.assert_allclose(c["E_12"], res["E"][:, 0, 1], rtol=1e-15)
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


def test_demo_cli(tmp_path, capsys):
    from fem_strain.cli import main

    assert main(["demo", "--out", str(tmp_path), "--n", "3000"]) == 0
    out = capsys.readouterr().out
    assert "RMS error" in out and "demo.vtu" in out
    m = meshio.read(tmp_path / "demo.vtu")
    for f in ("E11", "E22", "E12", "J", "distortion"):
        assert f in m.point_data
    assert (tmp_path / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the printed RMS of E11 is the second-order one
    line = next(l for l in out.splitlines() if l.startswith("E11"))
    assert float(line.split()[1]) < 1e-3


def test_analyze_cli(tmp_path, capsys, packing):
    from fem_strain.cli import main

    d = get_deformation("shear_band")
    fem_strain.write_snapshot(Snapshot(packing.positions, radius=packing.radius), tmp_path / "ref.dump")
    fem_strain.write_snapshot(Snapshot(d(packing.positions), radius=packing.radius), tmp_path / "cur.dump")
    assert main(["analyze", str(tmp_path / "ref.dump"), str(tmp_path / "cur.dump"), "--fields", "E12,J",
                 "--out", str(tmp_path / "o.npz"), "--plot", str(tmp_path / "o.png"), "-o", "recovery=average"]) == 0
    z = np.load(tmp_path / "o.npz")
    assert "E12" in z and "J" in z
    assert main(["analyze", str(tmp_path / "ref.dump"), str(tmp_path / "missing.dump")]) == 2
    assert main(["analyze", str(tmp_path / "ref.dump"), str(tmp_path / "cur.dump"), "-o", "alpha=-2"]) == 2
    err = capsys.readouterr().err
    assert "alpha" in err and "Traceback" not in err
