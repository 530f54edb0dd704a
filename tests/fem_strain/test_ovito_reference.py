"""The OVITO harness: each configuration in its own tight cell, and results independent of the cells."""
import numpy as np
import pytest

pytest.importorskip("ovito")

from fem_strain.benchmark.ovito_reference import ovito_atomic_strain, pipeline_factory


def _cloud(n=1500, seed=4):
    g = int(np.sqrt(n))
    X = np.stack(np.meshgrid(np.arange(g), np.arange(g)), -1).reshape(-1, 2).astype(float)
    X += 0.25 * np.random.default_rng(seed).uniform(-1.0, 1.0, X.shape)
    return X[np.random.default_rng(seed + 1).permutation(len(X))] * 1e-3  # random order, mm spacing


def _nonlinear(X):
    """Stretched, rotated, translated far away and bent: the two bounding boxes differ in size and place."""
    c, s = np.cos(0.6), np.sin(0.6)
    y = X @ np.array([[1.6, 0.3], [0.0, 0.7]]).T
    y = y @ np.array([[c, -s], [s, c]]).T
    y[:, 1] += 40.0 * y[:, 0] ** 2
    return y + [0.5, -0.2]


def test_tight_cells_fit_each_configuration():
    X = _cloud()
    x = _nonlinear(X)
    make = pipeline_factory(X, x, 2.0e-3)
    pipe = make()
    cur_cell = np.asarray(pipe.source.data.cell)
    ref_cell = np.asarray(pipe.modifiers[0].reference.data.cell)
    for P, cell in ((X, ref_cell), (x, cur_cell)):
        np.testing.assert_allclose(cell[:2, 3], P.min(axis=0), rtol=0, atol=1e-15)  # origin
        np.testing.assert_allclose(np.diag(cell)[:2], np.ptp(P, axis=0), rtol=1e-14)  # extent
        assert cell[0, 1] == cell[1, 0] == 0.0


def test_deformation_gradient_does_not_depend_on_the_cells():
    X = _cloud()
    x = _nonlinear(X)
    cutoff = 2.0e-3
    F_tight, d2_tight, inv_tight, _ = ovito_atomic_strain(X, x, cutoff, d2min=True)
    assert inv_tight.sum() < 10
    for cells, margin in (("shared", 1.0), ("shared", 50.0), ("tight", 30.0)):
        F, d2, invalid, _ = ovito_atomic_strain(X, x, cutoff, d2min=True, cells=cells, margin=margin)
        np.testing.assert_array_equal(invalid, inv_tight)
        np.testing.assert_allclose(F, F_tight, rtol=0, atol=1e-11)
        np.testing.assert_allclose(d2, d2_tight, rtol=1e-8, atol=1e-22)


def test_affine_map_is_recovered_exactly_with_tight_cells():
    X = _cloud(900, seed=9)
    A = np.array([[1.3, 0.4], [-0.2, 0.8]])
    x = X @ A.T + [3.0, -7.0]  # far from the reference: the cells do not overlap
    F, _, invalid, _ = ovito_atomic_strain(X, x, 2.5e-3)
    assert not invalid.any()
    np.testing.assert_allclose(F, np.broadcast_to(A, F.shape), rtol=0, atol=1e-9)


@pytest.mark.parametrize("kw", [{"cells": "loose"}, {"margin": -1.0}])
def test_bad_cell_options(kw):
    X = _cloud(100)
    with pytest.raises(ValueError):
        pipeline_factory(X, X, 2e-3, **kw)
