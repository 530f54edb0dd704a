"""The FEM mesh cache is bounded by bytes: LRU eviction, byte accounting, bypass of oversized meshes."""
import numpy as np
import pytest

import fem_strain
from fem_strain import InputError
from fem_strain import mesh as fmesh

ARRAYS = ("points", "order", "triangles", "area", "spacing", "node_indptr", "node_tris", "has_element")


@pytest.fixture(autouse=True)
def fresh_cache(monkeypatch):
    monkeypatch.delenv(fmesh.MESH_CACHE_ENV, raising=False)
    previous = fmesh._cache_budget
    fmesh.clear_mesh_cache()
    yield
    fmesh._cache_budget = previous
    fmesh.clear_mesh_cache()


def cloud(n, seed):
    return np.random.default_rng(seed).uniform(0.0, 1.0, size=(n, 2))


def nbytes_of(mesh):
    """Independent count: the documented arrays of a ReferenceMesh, listed by name, and the
    neighbour CSR the recovery attaches to it."""
    extra = sum(a.nbytes for a in getattr(mesh, "_neighbours", ()))
    return sum(getattr(mesh, name).nbytes for name in ARRAYS) + extra


def test_byte_accounting_matches_the_mesh_arrays():
    meshes = [fmesh.cached_mesh(cloud(n, n), None)[0] for n in (60, 120, 240)]
    info = fem_strain.mesh_cache_info()
    assert info["entries"] == 3
    assert info["sizes"] == [nbytes_of(m) for m in meshes]  # oldest first
    assert info["bytes"] == sum(nbytes_of(m) for m in meshes)
    assert info["budget"] == fmesh.DEFAULT_MESH_CACHE_BYTES


def test_least_recently_used_is_evicted_first():
    A, B, C = cloud(100, 1), cloud(100, 2), cloud(100, 3)
    size = nbytes_of(fmesh.build_mesh(A))
    # room for two meshes of this size (the three clouds triangulate to about the same size)
    fem_strain.set_mesh_cache_bytes(int(2.2 * size))
    assert fmesh.cached_mesh(A)[1] is False
    assert fmesh.cached_mesh(B)[1] is False
    assert fmesh.cached_mesh(A)[1] is True  # A is now the most recently used
    assert fmesh.cached_mesh(C)[1] is False  # evicts B, not A
    assert fem_strain.mesh_cache_info()["entries"] == 2
    assert fmesh.cached_mesh(A)[1] is True
    assert fmesh.cached_mesh(C)[1] is True
    assert fmesh.cached_mesh(B)[1] is False  # B was gone; rebuilding it evicts A (least recent)
    assert fmesh.cached_mesh(C)[1] is True
    assert fmesh.cached_mesh(A)[1] is False
    assert fem_strain.mesh_cache_info()["bytes"] <= int(2.2 * size)


def test_a_mesh_larger_than_the_budget_is_not_cached_and_evicts_nothing():
    small, big = cloud(50, 4), cloud(2000, 5)
    m_small = fmesh.cached_mesh(small)[0]
    fem_strain.set_mesh_cache_bytes(nbytes_of(m_small) + 1000)
    m_big, was = fmesh.cached_mesh(big)
    assert was is False and nbytes_of(m_big) > fem_strain.mesh_cache_info()["budget"]
    assert fmesh.cached_mesh(big)[1] is False  # rebuilt: never stored
    info = fem_strain.mesh_cache_info()
    assert info["entries"] == 1 and info["bytes"] == nbytes_of(m_small)
    assert fmesh.cached_mesh(small)[1] is True


def test_shrinking_the_budget_evicts_and_zero_disables():
    for seed in range(3):
        fmesh.cached_mesh(cloud(80, 10 + seed))
    sizes = fem_strain.mesh_cache_info()["sizes"]
    previous = fem_strain.set_mesh_cache_bytes(sizes[-1])
    assert previous == fmesh.DEFAULT_MESH_CACHE_BYTES
    assert fem_strain.mesh_cache_info()["sizes"] == [sizes[-1]]  # only the newest fits
    fem_strain.set_mesh_cache_bytes(0)
    assert fem_strain.mesh_cache_info()["entries"] == 0
    P = cloud(80, 20)
    assert fmesh.cached_mesh(P)[1] is False and fmesh.cached_mesh(P)[1] is False
    fem_strain.set_mesh_cache_bytes(None)  # back to the default
    assert fem_strain.mesh_cache_info()["budget"] == fmesh.DEFAULT_MESH_CACHE_BYTES


@pytest.mark.parametrize("text, expected", [("0", 0), ("1234", 1234), ("2k", 2048), ("1.5M", 3 << 19),
                                            ("2G", 2 << 30), (" 512 MiB ", 512 << 20), ("3gb", 3 << 30)])
def test_environment_budget(monkeypatch, text, expected):
    monkeypatch.setenv(fmesh.MESH_CACHE_ENV, text)
    assert fem_strain.mesh_cache_info()["budget"] == expected


@pytest.mark.parametrize("text", ["lots", "-5", "1.2.3", "5 parsecs"])
def test_bad_environment_budget_is_an_input_error_naming_the_variable(monkeypatch, text):
    monkeypatch.setenv(fmesh.MESH_CACHE_ENV, text)
    X = cloud(30, 0)
    with pytest.raises(InputError, match=fmesh.MESH_CACHE_ENV):
        fem_strain.compute_strain(X, X * 1.01, warn=False)


@pytest.mark.parametrize("bad", [-1, "many", True])
def test_bad_budget_argument(bad):
    with pytest.raises(InputError, match="set_mesh_cache_bytes"):
        fem_strain.set_mesh_cache_bytes(bad)
    assert fem_strain.mesh_cache_info()["budget"] == fmesh.DEFAULT_MESH_CACHE_BYTES  # unchanged


def test_arrays_the_recovery_attaches_later_are_counted_and_evicted():
    X = cloud(400, 8)
    fem_strain.compute_strain(X, X * 1.01, fields=("J",), warn=False)  # adaptive recovery: neighbour CSR
    (mesh,) = fmesh._CACHE.values()
    assert len(mesh._neighbours) == 2
    grown = nbytes_of(mesh)
    assert grown > sum(getattr(mesh, name).nbytes for name in ARRAYS)
    assert fem_strain.mesh_cache_info()["bytes"] == grown
    # a budget just below the grown size (above the size it was stored with) evicts it
    fem_strain.set_mesh_cache_bytes(grown - 1)
    assert fem_strain.mesh_cache_info()["entries"] == 0


def test_compute_strain_reuses_the_mesh_only_within_the_budget():
    X = cloud(300, 7)
    x = X @ np.array([[1.0, 0.1], [0.0, 1.0]]).T
    first = fem_strain.compute_strain(X, x, fields=("E12",), warn=False)
    again = fem_strain.compute_strain(X, x, fields=("E12",), warn=False)
    assert (first.info["mesh_cached"], again.info["mesh_cached"]) == (False, True)
    np.testing.assert_array_equal(first["E12"], again["E12"])
    fem_strain.set_mesh_cache_bytes(0)
    off = fem_strain.compute_strain(X, x, fields=("E12",), warn=False)
    assert off.info["mesh_cached"] is False
    np.testing.assert_array_equal(first["E12"], off["E12"])
