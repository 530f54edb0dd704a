"""What the writers put in the files: displacement = x - X, attributes carried through, flag counts.

Every writer (VTU read back with meshio, NPZ, CSV) is checked on a known motion: a rigid translation
(displacement exactly the translation vector, with the sign of x - X) of a dem-like snapshot that has
``type``, ``layer``, ``vx``, ``vy`` read from a LAMMPS dump.
"""
import meshio
import numpy as np
import pytest

import fem_strain
from fem_strain import Snapshot, compute_strain
from fem_strain.benchmark import make_layout

SHIFT = np.array([0.0125, -0.003])


@pytest.fixture(scope="module")
def dem_pair(tmp_path_factory):
    """A dem-like reference/current pair written as LAMMPS dumps and read back (ids shuffled in the current)."""
    d = tmp_path_factory.mktemp("dem")
    L = make_layout("packing", 600, seed=2)
    n = L.positions.shape[0]
    rng = np.random.default_rng(0)
    ids = np.arange(1, n + 1) * 3  # not 0..N-1, so an index/id mix-up would show
    layer = (L.positions[:, 1] // (np.ptp(L.positions[:, 1]) / 5 + 1e-12)).astype(np.int64)
    typ = np.where(layer == 1, 2, 1)
    ref = Snapshot(L.positions, ids=ids, radius=L.radius,
                   attrs={"type": typ, "layer": layer, "vx": np.zeros(n), "vy": np.zeros(n)})
    v = rng.normal(size=(n, 2))
    perm = rng.permutation(n)
    cur = Snapshot((L.positions + SHIFT)[perm], ids=ids[perm], radius=L.radius[perm],
                   attrs={"type": typ[perm], "layer": layer[perm], "vx": v[perm, 0], "vy": v[perm, 1]})
    fem_strain.write_snapshot(ref, d / "reference.dump")
    fem_strain.write_snapshot(cur, d / "snapshot_0001.dump")
    ref = fem_strain.read_snapshot(d / "reference.dump")
    cur = fem_strain.read_snapshot(d / "snapshot_0001.dump")
    assert {"type", "layer", "vx", "vy"} <= set(cur.attrs)
    truth = {"ids": ids, "type": typ, "layer": layer, "vx": v[:, 0], "vy": v[:, 1], "radius": L.radius}
    return ref, cur, truth


@pytest.fixture(scope="module")
def translated(dem_pair):
    ref, cur, truth = dem_pair
    return compute_strain(ref, cur, fields=("E", "E12", "J"), warn=False), truth


def _check_attrs(get, truth):
    """get(name) -> (N,) array in result order (ascending id)."""
    np.testing.assert_array_equal(get("id"), truth["ids"])
    for name in ("type", "layer"):
        np.testing.assert_array_equal(get(name), truth[name])
    for name in ("vx", "vy", "radius"):
        np.testing.assert_allclose(get(name), truth[name], rtol=1e-15, atol=0)


def test_result_carries_attributes_from_the_current_snapshot(translated):
    r, truth = translated
    assert r.attr_sources == {"type": "current", "layer": "current", "vx": "current", "vy": "current",
                              "reference_vx": "reference", "reference_vy": "reference"}  # velocities changed
    np.testing.assert_array_equal(r.attrs["reference_vx"], 0.0)
    np.testing.assert_array_equal(r.attrs["layer"], truth["layer"])
    np.testing.assert_allclose(r.attrs["vx"], truth["vx"], rtol=1e-15)
    np.testing.assert_allclose(r.displacement, np.broadcast_to(SHIFT, r.displacement.shape), atol=1e-15)
    # a translation is strain-free
    assert np.nanmax(np.abs(r["E"])) < 1e-12


@pytest.mark.parametrize("configuration", ["current", "reference"])
def test_vtu_displacement_is_x_minus_X_and_attributes_are_point_data(tmp_path, translated, configuration):
    r, truth = translated
    m = meshio.read(r.to_vtu(tmp_path / "r.vtu", configuration=configuration))
    pd = m.point_data
    np.testing.assert_allclose(pd["displacement"][:, :2], np.broadcast_to(SHIFT, (r.n_particles, 2)), atol=1e-15)
    np.testing.assert_array_equal(pd["displacement"][:, 2], 0.0)
    base = r.current_positions if configuration == "current" else r.reference_positions
    np.testing.assert_allclose(m.points[:, :2], base, rtol=0, atol=0)
    if configuration == "current":
        # ParaView's Warp By Vector with warp_to_reference lands on the reference positions
        np.testing.assert_allclose(m.points[:, :2] + pd["warp_to_reference"][:, :2], r.reference_positions,
                                   atol=1e-15)
    else:
        assert "warp_to_reference" not in pd
        np.testing.assert_allclose(m.points[:, :2] + pd["displacement"][:, :2], r.current_positions, atol=1e-15)
    _check_attrs(lambda k: pd[k], truth)


def test_npz_displacement_and_attributes(tmp_path, translated):
    r, truth = translated
    z = np.load(r.to_npz(tmp_path / "r.npz"), allow_pickle=False)
    np.testing.assert_allclose(z["displacement"], np.broadcast_to(SHIFT, (r.n_particles, 2)), atol=1e-15)
    np.testing.assert_allclose(z["current_positions"] - z["reference_positions"], z["displacement"], atol=0)
    _check_attrs(lambda k: z["ids"] if k == "id" else z[k], truth)
    assert z["layer"].dtype.kind == "i"


def test_csv_displacement_and_attributes(tmp_path, translated):
    r, truth = translated
    c = np.genfromtxt(r.to_csv(tmp_path / "r.csv"), delimiter=",", names=True)
    np.testing.assert_allclose(c["displacement_x"], SHIFT[0], atol=1e-15)
    np.testing.assert_allclose(c["displacement_y"], SHIFT[1], atol=1e-15)
    np.testing.assert_allclose(c["x"] - c["X"], c["displacement_x"], atol=1e-15)
    _check_attrs(lambda k: c[k], truth)


def test_reference_only_changed_and_clashing_attributes():
    L = make_layout("jittered", 200, seed=1)
    n = L.positions.shape[0]
    layer = np.arange(n) % 4
    ref = Snapshot(L.positions, attrs={"layer": layer, "type": np.ones(n, int), "J": np.full(n, 7.0),
                                       "flag_mine": np.zeros(n), "valid": np.ones(n)})
    typ = np.where(np.arange(n) < 10, 2, 1)
    cur = Snapshot(L.positions * 1.01, attrs={"type": typ, "E11": np.full(n, -1.0)})
    r = compute_strain(ref, cur, fields=("E11", "J"), warn=False)
    # reference-only attribute under its own name, with the reference values
    assert r.attr_sources["layer"] == "reference"
    np.testing.assert_array_equal(r.attrs["layer"], layer)
    # changed between the snapshots: current values under the name, reference values beside them
    np.testing.assert_array_equal(r.attrs["type"], typ)
    np.testing.assert_array_equal(r.attrs["reference_type"], 1)
    assert r.attr_sources["type"] == "current" and r.attr_sources["reference_type"] == "reference"
    # names the writers use for fields and flags are prefixed, never shadowing a computed value
    for name in ("attr_E11", "attr_J", "attr_flag_mine", "attr_valid"):
        assert name in r.attrs
    arrays = r.point_arrays()
    np.testing.assert_allclose(arrays["E11"], 0.5 * (1.01 ** 2 - 1.0), atol=1e-12)
    np.testing.assert_allclose(arrays["J"], 1.01 ** 2, atol=1e-12)
    np.testing.assert_array_equal(arrays["attr_J"], 7.0)
    np.testing.assert_array_equal(arrays["attr_E11"], -1.0)
    assert arrays["valid"].dtype == np.int8 and arrays["valid"].all()


def test_flag_counts_separate_kept_inverted_from_missing_values():
    # a folded patch: one particle pushed across its neighbours inverts the triangles around it
    g = np.arange(8.0)
    X = np.column_stack([np.tile(g, 8), np.repeat(g, 8)]) + 0.01 * np.random.default_rng(0).normal(size=(64, 2))
    X = np.vstack([X, [[30.0, 30.0]]])  # far away: in no triangle
    x = X.copy()
    x[27] += [1.6, 0.0]
    r = compute_strain(X, x, fields=("J",), warn=False)
    c = r.flag_counts()
    assert c["by_flag"]["no_element"] == 1 and c["by_flag"]["inverted"] >= 1
    assert r.invalid_flags == ("no_element",) and c["kept_flags"] == ("inverted",)
    assert c["without_value"] == 1 and c["valid"] == c["n"] - 1
    assert c["flagged"] == 1 + c["by_flag"]["inverted"]
    inv = r.flags["inverted"]
    assert np.isfinite(r["J"][inv]).all()  # kept, and flagged
