"""All three methods on the stiff and extreme cases: rigid rotations, scaled coordinates,
strong stretch and shortening, a near-degenerate strip, a sandbox free surface, bad options."""
import numpy as np
import pytest

from fem_strain.benchmark import get_deformation, make_layout
from fem_strain.benchmark.deformations import affine
from fem_strain.errors import InputError
from fem_strain.snapshot import Snapshot
from fem_strain.strain import compute_strain
from naive import green_lagrange

METHODS = ("fem", "fd", "lsq")


@pytest.fixture(scope="module")
def cloud():
    L = make_layout("packing", 2000, seed=3)
    return L, Snapshot(L.positions, radius=L.radius)


def _norm(E):
    return np.sqrt(np.sum(E ** 2, axis=(1, 2)))


# FD with interpolation="idw" (the paper's procedure: power 2, k = 8, h = spacing) is not
# exact for a linear displacement field: IDW flattens the field near each particle, so a
# large |H| leaks into E. Measured RMS |E| on this cloud: 0.068 (30 deg), 0.18 (90), 0.24
# (180); asserted with a margin, and that it is not zero (the IDW error is real). The
# default MLS interpolation is exact for affine maps, like FEM and LSQ.
FD_IDW_ROTATION_RMS = {30: 0.068, 90: 0.18, 180: 0.24}


@pytest.mark.parametrize("angle", [30, 90, 180])
@pytest.mark.parametrize("method", METHODS + ("fd-idw",))
def test_rigid_rotation(cloud, method, angle):
    L, ref = cloud
    d = get_deformation(f"rotation{angle}")
    opts = {"interpolation": "idw"} if method == "fd-idw" else {}
    r = compute_strain(ref, Snapshot(d(L.positions)), method=method.removesuffix("-idw"),
                       fields=("E", "J", "rotation"), warn=False, **opts)
    ok = r.valid
    assert ok.sum() >= 1990
    n = _norm(r["E"][ok])
    if method == "fd-idw":
        rms = np.sqrt(np.mean(n ** 2))
        assert 0.5 * FD_IDW_ROTATION_RMS[angle] < rms < 1.5 * FD_IDW_ROTATION_RMS[angle]
    else:
        tol = 1e-10 if method == "fd" else 1e-12  # FD: differences of fitted node values over h
        assert n.max() < tol
        assert np.abs(r["J"][ok] - 1.0).max() < tol
        ang = np.deg2rad(angle)
        dr = np.angle(np.exp(1j * (r["rotation"][ok] - ang)))
        assert np.abs(dr).max() < tol


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("scale", [1e-6, 1e6])
def test_scaled_coordinates_same_strain(cloud, method, scale):
    L, ref = cloud
    X = L.positions
    x = get_deformation("nonlinear")(X)
    base = compute_strain(ref, Snapshot(x), method=method, fields=("E",), warn=False)
    # a far offset too: coordinates of order 1e6 x scale with the same spacing ratio
    off = np.array([3.0, -7.0]) * scale
    r = compute_strain(Snapshot(X * scale + off, radius=L.radius * scale), Snapshot(x * scale + off),
                       method=method, fields=("E",), warn=False)
    np.testing.assert_array_equal(r.valid, base.valid)
    ok = base.valid
    rel = np.abs(r["E"][ok] - base["E"][ok]).max() / np.abs(base["E"][ok]).max()
    assert rel < 1e-9


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("stretch", [10.0, 0.1])
def test_strong_stretch_and_shortening(cloud, method, stretch):
    L, ref = cloud
    A = [[stretch, 0.0], [0.0, 1.0]]
    r = compute_strain(ref, Snapshot(affine(A, (0.0, 0.0))(L.positions)), method=method,
                       fields=("E11", "E22", "J"), warn=False)
    ok = r.valid
    ex = 0.5 * (stretch ** 2 - 1.0)
    rel = (r["E11"][ok] - ex) / abs(ex)
    # FD (MLS, default): differences of fitted node values; FEM's default cubic patch fit is a
    # little less well conditioned than a linear one (measured worst 1.5e-12 relative)
    tol = {"fd": 1e-10, "fem": 1e-11}.get(method, 1e-12)
    assert np.abs(rel).max() < tol
    np.testing.assert_allclose(r["J"][ok], stretch, rtol=tol)
    assert np.abs(r["E22"][ok]).max() < tol
    if method == "fd":
        # interpolation="idw" (the paper's): IDW error as for rotations; measured relative RMS 0.17 (x10), 0.05 (x0.1)
        r = compute_strain(ref, Snapshot(affine(A, (0.0, 0.0))(L.positions)), method="fd", interpolation="idw",
                           fields=("E11",), warn=False)
        rel = (r["E11"][r.valid] - ex) / abs(ex)
        assert np.sqrt(np.mean(rel ** 2)) < {10.0: 0.25, 0.1: 0.08}[stretch]


@pytest.mark.parametrize("method", METHODS)
def test_near_degenerate_strip_is_flagged_not_garbage(method):
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(0.0, 1.0, 500), 1e-8 * rng.uniform(0.0, 1.0, 500)])
    try:
        r = compute_strain(X, X * [1.1, 1.3], method=method, fields=("E11", "E22"), warn=False)
    except InputError as e:
        # FEM may find no triangle at all passing its sliver filter: a clear error is fine too
        assert method == "fem" and "triangle" in str(e)
        return
    # a line of particles has no gradient across it: nearly everything is flagged,
    # and whatever is left valid must be right
    assert (~r.valid).sum() >= 490
    assert np.isnan(r["E22"][~r.valid]).all()
    if r.valid.any():
        np.testing.assert_allclose(r["E11"][r.valid], 0.105, atol=1e-6)
        np.testing.assert_allclose(r["E22"][r.valid], 0.345, atol=1e-6)
    assert r.warnings


@pytest.mark.parametrize("method", METHODS)
def test_sandbox_free_surface_flags_are_few(method):
    S = make_layout("sandbox", 3000, seed=2)
    X = S.positions
    d = get_deformation("nonlinear")
    r = compute_strain(Snapshot(X, radius=S.radius), Snapshot(d(X)), method=method, fields=("E11",), warn=False)
    n_flag = int((~r.valid).sum())
    # measured: 0 flagged of 2841 particles for all three methods here (1 of 4711 at n=5000)
    assert n_flag <= 0.005 * X.shape[0]
    assert np.isfinite(r["E11"][r.valid]).all()
    # the error stays bounded right at the irregular surface; measured RMS E11
    # error in the 2-spacing band: FEM 0.0016, LSQ 0.011, FD 0.37 (IDW extrapolates
    # into the unmasked air above the surface: the paper's boundary problem)
    exact = green_lagrange(d.F(X))[:, 0, 0]
    near = r.valid & (S.boundary_distance(X) < 2 * S.spacing)
    err = np.sqrt(np.mean((r["E11"][near] - exact[near]) ** 2))
    assert err < {"fem": 0.02, "lsq": 0.03, "fd": 0.5}[method]


@pytest.mark.parametrize(
    "method, options, words",
    [
        ("fd", {"grid_spacing": -1.0}, ["grid_spacing", "> 0"]),
        ("fd", {"k": 2}, ["'k'", ">= 3"]),
        ("lsq", {"k": 2}, ["'k'", ">= 3"]),
        ("lsq", {"cutoff": -0.1}, ["cutoff", "> 0"]),
        ("fd", {"grid_shape": (1, 5)}, ["grid_shape", ">= 2"]),
        ("fd", {"knn": "octree"}, ["cells", "kdtree"]),
        ("fem", {"recovery": "magic"}, ["ppr", "average", "l2"]),
        ("lsq", {"radius": 3}, ["unknown option", "cutoff_factor"]),
        ("voronoi", {}, ["unknown method", "fem", "fd", "lsq"]),
    ],
)
def test_invalid_options_list_the_valid_choices(method, options, words):
    X = make_layout("jittered", 100, seed=0).positions
    with pytest.raises(ValueError) as e:
        compute_strain(X, X, method=method, fields=("E11",), **options)
    for w in words:
        assert w in str(e.value)


def test_unknown_or_unavailable_field():
    X = make_layout("jittered", 100, seed=0).positions
    with pytest.raises(ValueError, match="valid fields: .*E11"):
        compute_strain(X, X, method="fd", fields=("E13",))
    with pytest.raises(ValueError, match="lsq"):
        compute_strain(X, X, method="fem", fields=("d2min",))
