"""method="lsq": least-squares F against a slow twin, closed forms, flags, and OVITO's AtomicStrainModifier."""
import numpy as np
import pytest

from fem_strain.methods import lsq
from fem_strain.strain import compute_strain
from naive import lsq_gradients  # tests/naive.py: the slow, obviously correct twins


def _cloud(n=400, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.0, 1.0, (n, 2))


def _deform(X, seed=1):
    rng = np.random.default_rng(seed)
    x = X + 0.1 * np.column_stack([X[:, 0] ** 2, np.sin(3.0 * X[:, 1])])
    return x + 0.003 * rng.normal(size=X.shape)


def test_matches_slow_twin_cutoff_and_knn():
    X = _cloud()
    x = _deform(X)
    H0, d0 = lsq_gradients(X, x, cutoff=0.12)
    out = lsq.compute(X, x, fields=("d2min",), cutoff=0.12)
    ok = np.isfinite(d0)
    assert ok.sum() > 390
    np.testing.assert_array_equal(ok, ~(out.flags["too_few_neighbours"] | out.flags["collinear"]))
    np.testing.assert_allclose(out.H[ok], H0[ok], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.extra["d2min"][ok], d0[ok], rtol=1e-9, atol=1e-18)
    H1, d1 = lsq_gradients(X, x, k=7)
    outk = lsq.compute(X, x, fields=("d2min",), k=7)
    np.testing.assert_allclose(outk.H, H1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(outk.extra["d2min"], d1, rtol=1e-9, atol=1e-18)


def test_affine_is_exact_and_d2min_zero():
    X = _cloud(2000, seed=3)
    A = np.array([[1.3, 0.4], [-0.2, 0.8]])
    r = compute_strain(X, X @ A.T + [5.0, -2.0], method="lsq", fields=("F", "E11", "d2min"), warn=False)
    ok = r.valid
    assert ok.sum() >= 1990  # a uniform random cloud has a few isolated points
    np.testing.assert_allclose(r["F"][ok], np.broadcast_to(A, (ok.sum(), 2, 2)), atol=1e-12)
    assert np.max(r["d2min"][ok]) < 1e-24
    # non-affine noise shows up in D2min, of the order of (neighbours) x noise^2
    rng = np.random.default_rng(0)
    r2 = compute_strain(X, X @ A.T + 1e-3 * rng.normal(size=X.shape), method="lsq", fields=("d2min",), warn=False)
    assert 1e-7 < np.nanmedian(r2["d2min"]) < 1e-4


def test_flags_too_few_and_collinear():
    X = _cloud(500, seed=4)
    X = np.vstack([X, [[5.0, 5.0]], [[5.0 + 1e-3 * t, 8.0] for t in range(6)]])  # isolated, and a collinear row
    x = X * 1.1
    r = compute_strain(X, x, method="lsq", fields=("E11",), cutoff=0.15, warn=False)
    assert r.flags["too_few_neighbours"][500]
    assert r.flags["collinear"][501:].all()
    assert np.isnan(r["E11"][500:]).all()
    assert r.valid[:500].sum() >= 495
    np.testing.assert_allclose(r["E11"][r.valid], 0.5 * (1.1 ** 2 - 1.0), atol=1e-12)


def test_spatial_order_does_not_matter():
    X = _cloud(3000, seed=5)
    x = _deform(X)
    p = np.random.default_rng(1).permutation(3000)
    a = lsq.compute(X, x, fields=(), cutoff_factor=2.5).H
    b = lsq.compute(X[p], x[p], fields=(), cutoff_factor=2.5).H
    np.testing.assert_allclose(a[p], b, atol=1e-13)


def _ovito_strain(X, x, cutoff):
    from fem_strain.benchmark.ovito_reference import ovito_atomic_strain

    F, d2, _, _ = ovito_atomic_strain(X, x, cutoff, d2min=True)
    return F, d2


def test_matches_ovito_atomic_strain():
    pytest.importorskip("ovito")
    X = _cloud(5000, seed=7)
    x = _deform(X, seed=8)
    cutoff = 0.03
    F_ov, d2_ov = _ovito_strain(X, x, cutoff)
    r = compute_strain(X, x, method="lsq", fields=("F", "d2min"), cutoff=cutoff, warn=False)
    ok = r.valid
    assert ok.sum() > 4900
    np.testing.assert_allclose(r["F"][ok], F_ov[ok], rtol=0, atol=1e-10)
    # D2min: the plain sum over neighbours (not divided by their number), as OVITO outputs it
    np.testing.assert_allclose(r["d2min"][ok], d2_ov[ok], rtol=1e-8, atol=1e-20)


def test_neighbours_at_exactly_the_cutoff_count_as_in_ovito():
    # a perfect lattice has neighbours at exactly 2 spacings: OVITO includes them (distance <= cutoff)
    pytest.importorskip("ovito")
    g = np.arange(20.0)
    X = np.column_stack([np.tile(g, 20), np.repeat(g, 20)])
    x = X + 0.05 * np.random.default_rng(0).normal(size=X.shape)
    F_ov, d2_ov = _ovito_strain(X, x, 2.0)
    out = lsq.compute(X, x, fields=("d2min",), cutoff=2.0)
    np.testing.assert_allclose(out.H + np.eye(2), F_ov, atol=1e-12)
    np.testing.assert_allclose(out.extra["d2min"], d2_ov, rtol=1e-10, atol=1e-15)
