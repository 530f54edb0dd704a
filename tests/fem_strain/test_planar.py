"""3D dumps: refused unless projected on purpose with plane=; monolayers with negligible z stay silent."""
import numpy as np
import pytest

from fem_strain import InputError, Snapshot, compute_strain, read_snapshot


def _dump(path, P3, ids, radius, box3):
    lines = ["ITEM: TIMESTEP", "0", "ITEM: NUMBER OF ATOMS", str(len(P3)), "ITEM: BOX BOUNDS ff ff ff"]
    lines += [f"{lo!r} {hi!r}" for lo, hi in box3]
    lines.append("ITEM: ATOMS id type x y z radius")
    lines += [f"{k} 1 {p[0]!r} {p[1]!r} {p[2]!r} {r!r}" for k, p, r in zip(ids.tolist(), P3.tolist(), radius.tolist())]
    path.write_text("\n".join(lines) + "\n")


def _slab(n=14, seed=0):
    """A jittered lattice in x, a thin 3D layer: particles spread over y (the slab thickness) and z."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    x = (i.ravel() + 0.2 * rng.uniform(-1, 1, i.size)) * 1e-3
    z = (j.ravel() + 0.2 * rng.uniform(-1, 1, j.size)) * 1e-3
    y = rng.uniform(-0.2e-3, 0.2e-3, i.size)  # slab thickness 0.4 mm, radius 0.5 mm
    return np.column_stack([x, y, z]), np.full(i.size, 0.5e-3)


BOX3 = [[-1e-3, 15e-3], [-1e-3, 1e-3], [-1e-3, 15e-3]]


def test_3d_dump_refused_without_plane_and_projected_with_it(tmp_path):
    P3, r = _slab()
    ids = np.arange(1, len(P3) + 1)
    # a truly 3D motion: stretch along x, shear in the xz plane
    F = np.array([[1.1, 0.0, 0.2], [0.0, 1.0, 0.0], [0.0, 0.0, 0.95]])
    _dump(tmp_path / "ref.dump", P3, ids, r, BOX3)
    _dump(tmp_path / "cur.dump", P3 @ F.T, ids, r, BOX3)
    # z spans 13 mm: far beyond 0.1 radius
    with pytest.raises(InputError, match=r"z coordinates spread over .* this is 3D data.*plane='xy'"):
        read_snapshot(tmp_path / "ref.dump")
    # the x-z plane is where this motion happens; y (the slab thickness) is projected out
    ref = read_snapshot(tmp_path / "ref.dump", plane="xz")
    cur = read_snapshot(tmp_path / "cur.dump", plane="xz")
    assert ref.plane == "xz" and "offplane" in ref.attrs
    np.testing.assert_array_equal(ref.positions, P3[:, [0, 2]])
    np.testing.assert_array_equal(ref.box, [BOX3[0], BOX3[2]])
    res = compute_strain(ref, cur, method="lsq", fields=("F",), warn=False)
    assert res.info["plane"] == "xz"
    F2 = F[np.ix_([0, 2], [0, 2])]
    np.testing.assert_allclose(res["F"][res.valid], np.broadcast_to(F2, (res.valid.sum(), 2, 2)), atol=1e-10)


def test_monolayer_with_negligible_z_is_silent(tmp_path):
    P3, r = _slab()
    P3 = P3[:, [0, 2, 1]] * np.array([1, 1, 0.1])  # the slab in the xy plane, z noise +-0.02 mm = 0.04 r
    ids = np.arange(1, len(P3) + 1)
    _dump(tmp_path / "ref.dump", P3, ids, r, [BOX3[0], BOX3[2], BOX3[1]])
    s = read_snapshot(tmp_path / "ref.dump")
    assert s.plane is None
    np.testing.assert_array_equal(s.attrs["z"], P3[:, 2])  # kept for the pair check
    cur = Snapshot(s.positions * 1.01, ids=s.ids, radius=s.radius, attrs={"z": s.attrs["z"] + 0.3e-3})
    res = compute_strain(s, cur, method="lsq", fields=("E11",), warn=False)  # a rigid z shift is harmless
    assert "plane" not in res.info


def test_out_of_plane_motion_between_two_flat_snapshots_is_refused():
    rng = np.random.default_rng(1)
    X = rng.uniform(0, 10e-3, (200, 2))
    r = np.full(200, 0.5e-3)
    z0 = rng.uniform(-0.02e-3, 0.02e-3, 200)  # each snapshot's spread 0.08 r: flat enough alone
    ref = Snapshot(X, radius=r, attrs={"z": z0})
    cur = Snapshot(X, radius=r, attrs={"z": -z0})  # but the z displacements spread over 0.16 r
    with pytest.raises(InputError, match=r"move out of the plane.*plane='xy'"):
        compute_strain(ref, cur, warn=False)
    with pytest.raises(InputError, match="same plane="):
        compute_strain(Snapshot(X, plane="xy"), Snapshot(X, plane="xz"), warn=False)


def test_plane_option_on_csv_and_bad_values(tmp_path):
    p = tmp_path / "t.csv"
    P3, r = _slab(6)
    p.write_text("id,x,y,z\n" + "".join(f"{k},{a!r},{b!r},{c!r}\n" for k, (a, b, c) in enumerate(P3.tolist())))
    with pytest.raises(InputError, match="plane="):
        read_snapshot(p)
    s = read_snapshot(p, plane="xz")
    np.testing.assert_array_equal(s.positions, P3[:, [0, 2]])
    assert s.plane == "xz"
    with pytest.raises(InputError, match="plane: expected one of xy, xz, yz"):
        read_snapshot(p, plane="zz")


@pytest.mark.parametrize("ext", [".npz", ".vtu"])
def test_binary_formats_check_and_project_z_too(tmp_path, ext):
    from fem_strain import write_snapshot

    P3, r = _slab(5)
    s = Snapshot(P3[:, :2], radius=r, attrs={"z": P3[:, 2]})
    write_snapshot(s, tmp_path / ("s" + ext))
    with pytest.raises(InputError, match="this is 3D data"):
        read_snapshot(tmp_path / ("s" + ext))
    t = read_snapshot(tmp_path / ("s" + ext), plane="xz")
    np.testing.assert_array_equal(t.positions, P3[:, [0, 2]])
    np.testing.assert_array_equal(t.attrs["offplane"], P3[:, 1])
    assert t.plane == "xz"


@pytest.mark.parametrize("ext", [".npz", ".csv", ".txt"])
def test_plane_survives_our_round_trips(tmp_path, ext):
    from fem_strain import write_snapshot

    P3, r = _slab(4)
    s = Snapshot(P3[:, [0, 2]], radius=r, attrs={"offplane": P3[:, 1]}, plane="xz")
    write_snapshot(s, tmp_path / ("s" + ext))
    t = read_snapshot(tmp_path / ("s" + ext))
    assert t.plane == "xz"
    np.testing.assert_array_equal(t.positions, s.positions)
    np.testing.assert_array_equal(t.attrs["offplane"], s.attrs["offplane"])
