"""Snapshot validation and pairing by id (against a slow dict-based twin)."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fem_strain.errors import InputError
from fem_strain.snapshot import Snapshot, pair_snapshots


def _snap(n=6, seed=0, **kw):
    rng = np.random.default_rng(seed)
    return Snapshot(rng.random((n, 2)), **kw)


# ---------------------------------------------------------------- construction
def test_conversion_and_copy():
    pos32 = np.arange(8, dtype=np.float32).reshape(4, 2)[::-1]  # float32, not C-contiguous
    ids32 = np.array([4, 3, 2, 1], dtype=np.int32)
    s = Snapshot(pos32, ids=ids32, radius=[1, 2, 3, 4], attrs={"type": [1, 1, 2, 2]})
    assert s.positions.dtype == np.float64 and s.positions.flags.c_contiguous
    assert s.ids.dtype == np.int64 and s.radius.dtype == np.float64
    np.testing.assert_array_equal(s.positions, pos32.astype(np.float64))
    pos = np.zeros((3, 2))
    ids = np.array([1, 2, 3])
    s = Snapshot(pos, ids=ids)
    pos[0, 0] = 9.0
    ids[0] = 7
    assert s.positions[0, 0] == 0.0 and s.ids[0] == 1  # not shared with the caller
    assert len(s) == s.n_particles == 3
    assert Snapshot([[0, 1], [2, 3]]).positions.tolist() == [[0.0, 1.0], [2.0, 3.0]]


def test_default_ids_and_integral_float_ids():
    np.testing.assert_array_equal(_snap(5).ids, np.arange(5))
    s = _snap(3, ids=[10.0, 20.0, 30.0])
    assert s.ids.dtype == np.int64 and s.ids.tolist() == [10, 20, 30]
    with pytest.raises(InputError, match=r"non-integral.*1\.5"):
        _snap(3, ids=[1.0, 1.5, 3.0])
    with pytest.raises(InputError, match="ids"):
        _snap(3, ids=[1.0, np.nan, 3.0])


def test_empty_snapshot_allowed():
    s = Snapshot(np.empty((0, 2)))
    assert len(s) == 0 and s.ids.shape == (0,)
    assert len(Snapshot([])) == 0


@pytest.mark.parametrize("shape", [(5, 3), (5,), (2, 5), (5, 2, 1)])
def test_wrong_position_shape_names_shapes(shape):
    with pytest.raises(InputError) as e:
        Snapshot(np.zeros(shape))
    assert str(shape) in str(e.value) and "(N, 2)" in str(e.value)


def test_nonfinite_positions_counted_with_ids():
    pos = np.zeros((6, 2))
    pos[1, 0] = np.nan
    pos[4, 1] = np.inf
    with pytest.raises(InputError) as e:
        Snapshot(pos, ids=[10, 11, 12, 13, 14, 15])
    msg = str(e.value)
    assert "2 particle" in msg and "11" in msg and "14" in msg and "NaN" in msg


def test_duplicate_ids():
    with pytest.raises(InputError) as e:
        _snap(6, ids=[5, 1, 5, 2, 1, 3])
    assert "2 duplicated" in str(e.value) and "1, 5" in str(e.value)


def test_wrong_lengths_name_the_array():
    with pytest.raises(InputError, match=r"attrs\['vx'\].*\(4,\).*\(3,\)"):
        _snap(4, attrs={"vx": [1.0, 2.0, 3.0]})
    with pytest.raises(InputError, match=r"radius.*\(4,\)"):
        _snap(4, radius=[1.0, 2.0])
    with pytest.raises(InputError, match=r"ids.*\(4,\)"):
        _snap(4, ids=[1, 2])


def test_radius_must_be_positive_and_finite():
    with pytest.raises(InputError) as e:
        _snap(4, ids=[7, 8, 9, 10], radius=[1.0, 0.0, -1.0, 2.0])
    assert "2 value" in str(e.value) and "8, 9" in str(e.value)
    with pytest.raises(InputError, match="radius"):
        _snap(2, radius=[1.0, np.nan])


@pytest.mark.parametrize("name", ["x", "radius", "id", "step", "bad name", "1a", ""])
def test_bad_attr_names(name):
    with pytest.raises(InputError, match="attribute name"):
        _snap(2, attrs={name: [1, 2]})


def test_non_numeric_attr_rejected():
    with pytest.raises(InputError, match="numeric"):
        _snap(2, attrs={"label": np.array(["a", "b"])})


def test_step_time_box():
    s = _snap(2, step=np.int32(5), time=np.float32(0.5), box=[[0, 1], [0, 2]])
    assert s.step == 5 and isinstance(s.step, int) and s.time == 0.5
    assert s.box.shape == (2, 2) and s.box.dtype == np.float64
    assert _snap(2, step=4.0).step == 4
    with pytest.raises(InputError, match="step"):
        _snap(2, step=4.5)
    with pytest.raises(InputError, match="time"):
        _snap(2, time=np.nan)
    with pytest.raises(InputError, match=r"box.*\(2, 3\)"):
        _snap(2, box=np.zeros((2, 3)))
    with pytest.raises(InputError, match="lo <= hi"):
        _snap(2, box=[[1, 0], [0, 1]])


def test_take_subsets_every_array():
    s = Snapshot(np.arange(10.0).reshape(5, 2), ids=[50, 40, 30, 20, 10], radius=[1, 2, 3, 4, 5],
                 attrs={"type": [1, 2, 1, 2, 1]}, step=3)
    t = s.take([4, 0, 2])
    assert t.ids.tolist() == [10, 50, 30]
    assert t.positions.tolist() == [[8, 9], [0, 1], [4, 5]]
    assert t.radius.tolist() == [5, 1, 3] and t.attrs["type"].tolist() == [1, 1, 1] and t.step == 3
    m = s.take(np.array([True, False, True, False, False]))
    assert m.ids.tolist() == [50, 30]
    with pytest.raises(InputError, match="duplicated"):
        s.take([0, 0])
    with pytest.raises(InputError, match="mask"):
        s.take(np.array([True, False]))
    with pytest.raises(InputError, match="out of range"):
        s.take([7])


def test_repr_is_short():
    s = _snap(1000, radius=np.ones(1000), attrs={"type": np.ones(1000)}, step=2)
    r = repr(s)
    assert "n=1000" in r and "type" in r and len(r) < 120


# ---------------------------------------------------------------- pairing
def _twin_pair(ref_ids, cur_ids):
    """Slow obvious twin: dictionaries id -> row."""
    r = {int(i): k for k, i in enumerate(ref_ids)}
    c = {int(i): k for k, i in enumerate(cur_ids)}
    common = sorted(set(r) & set(c))
    return (np.array(common, dtype=np.int64), np.array([r[i] for i in common], dtype=np.intp),
            np.array([c[i] for i in common], dtype=np.intp))


def test_pair_shuffled_both_sides():
    rng = np.random.default_rng(1)
    ids = rng.choice(10**9, size=500, replace=False)
    ref = Snapshot(rng.random((500, 2)), ids=ids)
    perm = rng.permutation(500)
    cur = Snapshot(ref.positions[perm] * 2.0, ids=ids[perm])
    got = pair_snapshots(ref, cur)
    want = _twin_pair(ref.ids, cur.ids)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    assert np.all(np.diff(got[0]) > 0)
    # The pairing puts matching particles side by side: current = 2 * reference, exactly.
    np.testing.assert_array_equal(cur.positions[got[2]], 2.0 * ref.positions[got[1]])


def test_pair_identical_order_fast_path():
    s = _snap(5, ids=[3, 1, 2, 9, 7])
    ids, ri, ci = pair_snapshots(s, s)
    assert ids.tolist() == [1, 2, 3, 7, 9] and ri.tolist() == ci.tolist() == [1, 2, 0, 4, 3]


def test_pair_missing_ids_message_and_common_only():
    ref = _snap(6, ids=[1, 2, 3, 4, 5, 6])
    cur = _snap(5, ids=[6, 5, 4, 3, 100], seed=1)
    with pytest.raises(InputError) as e:
        pair_snapshots(ref, cur)
    msg = str(e.value)
    assert "2 id(s) only in the reference" in msg and "1, 2" in msg
    assert "1 id(s) only in the current" in msg and "100" in msg
    assert "common_only=True" in msg
    ids, ri, ci = pair_snapshots(ref, cur, common_only=True)
    assert ids.tolist() == [3, 4, 5, 6]
    np.testing.assert_array_equal(ref.ids[ri], ids)
    np.testing.assert_array_equal(cur.ids[ci], ids)
    with pytest.raises(InputError, match="no particle id in common"):
        pair_snapshots(_snap(2, ids=[1, 2]), _snap(2, ids=[3, 4]), common_only=True)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-50, 50), unique=True, max_size=40),
       st.lists(st.integers(-50, 50), unique=True, max_size=40))
def test_pair_matches_twin(ref_ids, cur_ids):
    ref = Snapshot(np.zeros((len(ref_ids), 2)), ids=np.array(ref_ids, dtype=np.int64))
    cur = Snapshot(np.zeros((len(cur_ids), 2)), ids=np.array(cur_ids, dtype=np.int64))
    want = _twin_pair(ref_ids, cur_ids)
    same = set(ref_ids) == set(cur_ids)
    if same:
        got = pair_snapshots(ref, cur)
    elif want[0].size == 0:
        with pytest.raises(InputError):
            pair_snapshots(ref, cur, common_only=True)
        return
    else:
        with pytest.raises(InputError):
            pair_snapshots(ref, cur)
        got = pair_snapshots(ref, cur, common_only=True)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


def test_pair_indices_identity_and_orders_match_twin():
    """pair_indices: None for the identity (ids already increasing), else the same indices as
    the dictionary twin for dense shuffled ids (the O(N) scatter) and sparse ids (argsort)."""
    from fem_strain.snapshot import pair_indices

    rng = np.random.default_rng(4)
    s = _snap(50, ids=np.arange(10, 60))
    ids, ri, ci = pair_indices(s, s)
    assert ri is None and ci is None and ids.tolist() == list(range(10, 60))
    assert ids is not s.ids  # the result never aliases the snapshot's ids
    got = pair_snapshots(s, s)
    assert got[1].tolist() == got[2].tolist() == list(range(50))
    for ids_r in (rng.permutation(300) - 7, rng.choice(10**12, 300, replace=False)):
        ids_c = ids_r[rng.permutation(300)]
        ref, cur = _snap(300, ids=ids_r), _snap(300, ids=ids_c, seed=2)
        for g, w in zip(pair_snapshots(ref, cur), _twin_pair(ids_r, ids_c)):
            np.testing.assert_array_equal(g, w)
        ids, ri, ci = pair_indices(ref, ref)
        np.testing.assert_array_equal(ids, np.sort(ids_r))
        np.testing.assert_array_equal(ri, np.argsort(ids_r))


def test_compute_strain_independent_of_storage_order():
    """The same particles in id order, shuffled (dense ids), with sparse ids, or as bare arrays:
    identical fields, and the result never aliases the caller's arrays."""
    import fem_strain

    rng = np.random.default_rng(5)
    n = 400
    X = rng.random((n, 2))
    x = X @ np.array([[1.1, 0.2], [0.0, 0.9]]).T + 0.3 * X**2
    base = fem_strain.compute_strain(X, x, fields=("E11", "J"), warn=False)
    assert not np.shares_memory(base.reference_positions, X)
    for ids in (np.arange(n) + 1, rng.permutation(n) + 1, rng.choice(10**12, n, replace=False)):
        perm = rng.permutation(n)
        ref = Snapshot(X, ids=ids)
        cur = Snapshot(x[perm], ids=ids[perm])
        res = fem_strain.compute_strain(ref, cur, fields=("E11", "J"), warn=False)
        order = np.argsort(ids)
        np.testing.assert_array_equal(res.ids, ids[order])
        np.testing.assert_allclose(res["E11"], base["E11"][order], rtol=0, atol=1e-12)
        np.testing.assert_allclose(res["J"], base["J"][order], rtol=0, atol=1e-12)
        assert not np.shares_memory(res.reference_positions, ref.positions)
