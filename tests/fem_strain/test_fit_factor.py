"""The adaptive recovery's fit factorisation kept on a cached mesh (a series against a fixed reference).

Built lazily (when a cached mesh is used again), counted in the mesh cache's byte budget, dropped when it
does not fit; results identical to the uncached path in every case.
"""
import numpy as np
import pytest

import fem_strain
import fem_strain.mesh as fmesh
from fem_strain.benchmark import get_deformation, make_layout


@pytest.fixture()
def frames():
    L = make_layout("packing", 1500, seed=4)
    X = L.positions
    f = get_deformation("nonlinear")
    return X, L.radius, [X + s * (f(X) - X) for s in (0.3, 0.6, 1.0)]


@pytest.fixture(autouse=True)
def _fresh_cache(monkeypatch):
    fem_strain.clear_mesh_cache()
    monkeypatch.setattr(fmesh, "_cache_budget", None)  # the default budget here, whatever it was before
    monkeypatch.delenv(fmesh.MESH_CACHE_ENV, raising=False)
    yield
    fem_strain.clear_mesh_cache()


def _run(X, radius, x, **options):
    ref = fem_strain.Snapshot(X, radius=radius)
    return fem_strain.compute_strain(ref, fem_strain.Snapshot(x, radius=radius), warn=False, fields=("F", "J"),
                                     **options)


def test_factor_built_on_second_use_and_reused(frames):
    X, radius, xs = frames
    off = [_run(X, radius, x, factor_reuse="off") for x in xs]
    fem_strain.clear_mesh_cache()
    got, how, sizes = [], [], []
    for x in xs:
        r = _run(X, radius, x)
        got.append(r)
        how.append(r.info["fit_factor"])
        sizes.append(fem_strain.mesh_cache_info()["bytes"])
    assert how == ["not built (first use of the mesh)", "built", "reused"]
    for a, b in zip(off, got):
        np.testing.assert_array_equal(a["F"], b["F"])
        np.testing.assert_array_equal(a["J"], b["J"])
    # the factor's bytes are counted in the cache: about 530 B per particle on top of the mesh
    n = X.shape[0]
    assert 450 * n < sizes[1] - sizes[0] < 700 * n and sizes[2] == sizes[1]


def test_always_builds_on_first_call_and_off_ignores_a_kept_factor(frames):
    X, radius, xs = frames
    assert _run(X, radius, xs[0], factor_reuse="always").info["fit_factor"] == "built"
    assert _run(X, radius, xs[1], factor_reuse="off").info["fit_factor"] == "off"
    assert _run(X, radius, xs[1]).info["fit_factor"] == "reused"


def test_factor_not_kept_when_the_budget_has_no_room(frames):
    X, radius, xs = frames
    _run(X, radius, xs[0])
    mesh_bytes = fem_strain.mesh_cache_info()["bytes"]
    fem_strain.set_mesh_cache_bytes(mesh_bytes + 1000)  # the mesh fits, its factor does not
    want = _run(X, radius, xs[1], factor_reuse="off")
    r = _run(X, radius, xs[1])
    assert r.info["fit_factor"] == "no room in the mesh cache"
    assert fem_strain.mesh_cache_info()["bytes"] == mesh_bytes
    np.testing.assert_array_equal(r["F"], want["F"])
    fem_strain.set_mesh_cache_bytes(0)  # no cache: never built
    assert _run(X, radius, xs[2]).info["fit_factor"] == "not built (first use of the mesh)"


def test_attached_factor_evicts_older_meshes_first(frames):
    X, radius, xs = frames
    other = X + 1.0  # a second reference mesh, used first (older)
    _run(other, radius, other)
    _run(X, radius, xs[0])
    info = fem_strain.mesh_cache_info()
    assert info["entries"] == 2
    fem_strain.set_mesh_cache_bytes(info["sizes"][1] + 600 * X.shape[0])  # both meshes, or one and its factor
    assert fem_strain.mesh_cache_info()["entries"] == 2
    r = _run(X, radius, xs[1])
    assert r.info["fit_factor"] == "built"
    info = fem_strain.mesh_cache_info()
    assert info["entries"] == 1 and info["bytes"] <= info["budget"]


def test_bad_factor_reuse_value(frames):
    X, radius, xs = frames
    with pytest.raises(fem_strain.InputError):
        _run(X, radius, xs[0], factor_reuse="sometimes")
