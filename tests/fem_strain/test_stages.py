"""The ``on_stage`` hook of compute_strain / compute_strain_rate: every stage, in order, and a clean stop."""

import numpy as np
import pytest

from fem_strain import Snapshot, compute_strain, compute_strain_rate
from fem_strain.benchmark import make_layout
from fem_strain.methods import stages

A = np.array([[1.2, 0.3], [-0.1, 0.9]])  # x = A X: F = A everywhere
# (method, options, the stages it must report, written out here rather than read from the code)
CASES = [
    ("fem", {}, ["pairing", "mesh", "gradient", "recovery", "measures"]),
    ("fd", {}, ["pairing", "grid", "interpolation", "gradient", "to_particles", "grid_fields", "measures"]),
    ("fd", {"interpolation": "idw", "knn": "kdtree"},
     ["pairing", "grid", "interpolation", "gradient", "to_particles", "grid_fields", "measures"]),
    ("lsq", {}, ["pairing", "neighbours", "fit", "measures"]),
    ("lsq", {"k": 8}, ["pairing", "neighbours", "fit", "measures"]),
]


class Stop(Exception):
    pass


@pytest.fixture(scope="module")
def pair():
    L = make_layout("packing", 600, seed=11)
    return Snapshot(L.positions, radius=L.radius), Snapshot(L.positions @ A.T, radius=L.radius)


@pytest.mark.parametrize("method,options,expected", CASES)
def test_the_hook_sees_every_stage_in_order(pair, method, options, expected):
    seen = []
    res = compute_strain(*pair, method, ("F",), on_stage=seen.append, warn=False, **options)
    assert seen == expected == list(stages(method))
    plain = compute_strain(*pair, method, ("F",), warn=False, **options)
    assert np.array_equal(res["F"], plain["F"], equal_nan=True)  # the hook changes nothing in the result
    if options.get("interpolation") != "idw":  # (IDW is not exact for an affine map; the others are)
        assert np.allclose(res["F"][res.valid], A, atol=1e-9)


@pytest.mark.parametrize("method,options,expected", CASES)
def test_raising_in_the_hook_stops_the_call_and_propagates_unchanged(pair, method, options, expected):
    for stop_at in expected:
        seen = []
        boom = Stop(stop_at)

        def hook(stage, seen=seen, stop_at=stop_at, boom=boom):
            seen.append(stage)
            if stage == stop_at:
                raise boom

        with pytest.raises(Stop) as info:
            compute_strain(*pair, method, ("F",), on_stage=hook, warn=False, **options)
        assert info.value is boom and seen == expected[:expected.index(stop_at) + 1]


def test_a_call_stopped_after_the_mesh_leaves_a_usable_cache():
    L = make_layout("packing", 500, seed=12)  # positions no other test used: a cold mesh
    ref, cur = Snapshot(L.positions, radius=L.radius), Snapshot(L.positions @ A.T, radius=L.radius)

    def stop_after_mesh(stage):
        if stage == "mesh":
            raise Stop

    with pytest.raises(Stop):
        compute_strain(ref, cur, fields=("F",), on_stage=stop_after_mesh, warn=False)
    again = compute_strain(ref, cur, fields=("F", "J"), warn=False)
    assert again.info["mesh_cached"]  # the mesh built before the stop is whole and reused
    assert np.allclose(again["F"][again.valid], A, atol=1e-9)
    assert np.allclose(again["J"][again.valid], np.linalg.det(A), atol=1e-9)
    assert again.valid.mean() > 0.95


@pytest.mark.parametrize("method", ["fem", "fd", "lsq"])
def test_the_rate_reports_the_method_stages_then_measures(pair, method):
    ref, _ = pair
    v = (ref.positions - ref.positions.mean(axis=0)) @ (A - np.eye(2)).T  # L = A - I
    snap = Snapshot(ref.positions, radius=ref.radius, attrs={"vx": v[:, 0], "vy": v[:, 1]})
    seen = []
    res = compute_strain_rate(snap, method, ("L",), on_stage=seen.append, warn=False)
    assert seen == list(stages(method))[1:]
    assert np.allclose(res["L"][res.valid], A - np.eye(2), atol=1e-7)
    with pytest.raises(Stop):
        compute_strain_rate(snap, method, ("L",), on_stage=lambda s: (_ for _ in ()).throw(Stop()), warn=False)
