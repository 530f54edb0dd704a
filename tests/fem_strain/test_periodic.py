"""Periodic boxes: image flags, unwrapped and wrapped-only dumps give the same (exact) strain, seams included."""
import numpy as np
import pytest

from fem_strain import InputError, Snapshot, compute_strain, read_snapshot
from fem_strain.periodic import wrap_positions
from naive import green_lagrange

F_TRUE = np.array([[1.08, 0.12], [0.0, 0.93]])  # a_c = F a_r stays along x: a LAMMPS deforming cell
SHIFT = np.array([0.05, -0.03])


def _cell(o, lx, ly, tilt):
    return np.asarray(o, float), np.array([lx, 0.0]), np.array([tilt, ly])


def _lattice(o, a, b, na=24, nb=18, seed=0):
    """Jittered lattice filling the cell (fractional coordinates), a column exactly on the seam."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
    fa = (i.ravel() + 0.5 + 0.25 * rng.uniform(-1, 1, i.size)) / na
    fb = (j.ravel() + 0.5 + 0.25 * rng.uniform(-1, 1, j.size)) / nb
    fa[: nb // 2] = 0.0  # particles exactly on the x seam
    fb[::na] = 0.0  # and on the y seam
    return o + fa[:, None] * a + fb[:, None] * b


def _dump(path, P, ids, box, tilt, radius, *, cols="wrapped+flags", periodic=(True, True)):
    """A LAMMPS 'dump custom' frame written as LAMMPS does (bounding box for tilted cells)."""
    box = np.asarray(box, float).tolist()
    o = [box[0][0], box[1][0]]
    tilt = float(tilt)
    wrapped, ix, iy = wrap_positions(P, box, tilt, periodic)
    wrapped, P, radius = wrapped.tolist(), P.tolist(), radius.tolist()
    flags = " ".join("pp" if p else "ff" for p in periodic) + " pp"
    lines = ["ITEM: TIMESTEP", "0", "ITEM: NUMBER OF ATOMS", str(len(P))]
    if tilt:
        lines += [f"ITEM: BOX BOUNDS xy xz yz {flags}",
                  f"{o[0] + min(0.0, tilt)!r} {box[0][1] + max(0.0, tilt)!r} {tilt!r}",
                  f"{box[1][0]!r} {box[1][1]!r} 0.0", "-0.5 0.5 0.0"]
    else:
        lines += [f"ITEM: BOX BOUNDS {flags}", f"{box[0][0]!r} {box[0][1]!r}", f"{box[1][0]!r} {box[1][1]!r}",
                  "-0.5 0.5"]
    if cols == "wrapped+flags":
        lines.append("ITEM: ATOMS id type x y z ix iy iz radius")
        rows = [f"{k} 1 {p[0]!r} {p[1]!r} 0 {a} {b} 0 {r!r}" for k, p, a, b, r in zip(ids, wrapped, ix, iy, radius)]
    elif cols == "wrapped":
        lines.append("ITEM: ATOMS id type x y z radius")
        rows = [f"{k} 1 {p[0]!r} {p[1]!r} 0 {r!r}" for k, p, r in zip(ids, wrapped, radius)]
    else:
        lines.append("ITEM: ATOMS id type xu yu zu radius")
        rows = [f"{k} 1 {p[0]!r} {p[1]!r} 0 {r!r}" for k, p, r in zip(ids, P, radius)]
    path.write_text("\n".join(lines + rows) + "\n")


def _pair(tmp_path, tilt, cols, seed=0, F=F_TRUE, shift=SHIFT, periodic=(True, True), noise=0.0):
    o, a, b = _cell((0.3, -0.2), 2.0, 1.5, tilt)
    Xcell = _lattice(o, a, b, seed=seed)
    rng = np.random.default_rng(seed + 1)
    n = len(Xcell)
    # the reference comes from a run: some particles already crossed the seams (image flags != 0)
    img = rng.integers(-1, 2, (n, 2)) * np.array(periodic)
    Xu = Xcell + img[:, :1] * a + img[:, 1:] * b
    xu = Xu @ F.T + shift + noise * rng.normal(size=Xu.shape)
    oc, ac, bc = o @ F.T + shift, F @ a, F @ b
    box_r = np.array([[o[0], o[0] + a[0]], [o[1], o[1] + b[1]]])
    box_c = np.array([[oc[0], oc[0] + ac[0]], [oc[1], oc[1] + bc[1]]])
    ids = rng.permutation(n) + 1
    radius = np.full(n, 0.04)
    pr, pc = tmp_path / f"ref_{cols}.dump", tmp_path / f"cur_{cols}.dump"
    _dump(pr, Xu, ids, box_r, tilt, radius, cols=cols, periodic=periodic)
    # the current rows in another order, as a parallel LAMMPS run writes them
    p = rng.permutation(n)
    _dump(pc, xu[p], ids[p], box_c, float(bc[0]), radius, cols=cols, periodic=periodic)
    return read_snapshot(pr), read_snapshot(pc), Xcell, ids


@pytest.mark.parametrize("tilt", [0.0, 0.3])
@pytest.mark.parametrize("method", ["fem", "lsq"])
def test_wrapped_flags_wrapped_only_and_unwrapped_agree_and_are_exact(tmp_path, tilt, method):
    results = {}
    for cols in ("wrapped+flags", "wrapped", "unwrapped"):
        ref, cur, _, _ = _pair(tmp_path, tilt, cols)
        assert ref.periodic == (True, True) and ref.tilt == tilt
        r = compute_strain(ref, cur, method=method, fields=("E", "F", "J"), warn=False)
        assert r.valid.all(), (cols, np.flatnonzero(~r.valid))  # seams included: ghosts complete every neighbourhood
        results[cols] = r
    E = green_lagrange(F_TRUE)
    for cols, r in results.items():
        np.testing.assert_allclose(r["E"], np.broadcast_to(E, r["E"].shape), rtol=0, atol=1e-10, err_msg=cols)
        np.testing.assert_allclose(r["J"], np.linalg.det(F_TRUE), rtol=0, atol=1e-10)
        assert r.info["periodic"]["ghosts"] > 0
    a, b, c = results.values()
    np.testing.assert_allclose(a["E"], b["E"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(a["E"], c["E"], rtol=0, atol=1e-10)
    assert results["wrapped"].info["periodic"]["unwrapped_by"] == {"x": "minimum image", "y": "minimum image"}
    assert results["wrapped+flags"].info["periodic"]["unwrapped_by"] == {"x": "image flags", "y": "image flags"}
    # the reported displacement is the true one (x - X of the same periodic image)
    r = results["wrapped+flags"]
    u = r.current_positions - r.reference_positions
    np.testing.assert_allclose(u, r.reference_positions @ (F_TRUE - np.eye(2)).T + SHIFT, atol=1e-12)


@pytest.mark.parametrize("tilt", [0.0, 0.3])
def test_fd_variants_agree(tmp_path, tilt):
    out = []
    for cols in ("wrapped+flags", "wrapped", "unwrapped"):
        ref, cur, _, _ = _pair(tmp_path, tilt, cols)
        out.append(compute_strain(ref, cur, method="fd", fields=("E",), warn=False))
    for r in out:
        assert r.valid.all()
        # FD interpolates to a grid, not exact for an affine map: measured max error 0.022 at the seams as in
        # the interior of a non-periodic cloud (0.019); without ghosts the cloud's edges reach 0.15
        assert np.abs(r["E"] - green_lagrange(F_TRUE)).max() < 0.03
    np.testing.assert_allclose(out[0]["E"], out[1]["E"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(out[0]["E"], out[2]["E"], rtol=0, atol=1e-10)


def test_periodic_in_x_only_walls_in_y(tmp_path):
    ref, cur, _, _ = _pair(tmp_path, 0.0, "wrapped+flags", periodic=(True, False))
    assert ref.periodic == (True, False)
    r = compute_strain(ref, cur, method="lsq", fields=("E",), warn=False)
    # along the walls the neighbourhood is one-sided but complete; an affine map stays exact everywhere
    np.testing.assert_allclose(r["E"][r.valid], np.broadcast_to(green_lagrange(F_TRUE), (r.valid.sum(), 2, 2)),
                               rtol=0, atol=1e-10)
    assert r.valid.mean() > 0.99


def test_without_image_flags_a_displacement_beyond_half_the_box_is_refused(tmp_path):
    # simple shear of 0.8 in a tilting cell: the top moves by 0.8 Ly ~ 0.6 Lx, more than half the box
    F = np.array([[1.0, 0.8], [0.0, 1.0]])
    ref, cur, _, _ = _pair(tmp_path, 0.0, "wrapped", F=F, shift=np.zeros(2))
    with pytest.raises(InputError, match=r"minimum image convention cannot tell.*ix iy.*xu yu"):
        compute_strain(ref, cur, method="lsq", warn=False)
    # the same motion with image flags is fine
    ref, cur, _, _ = _pair(tmp_path, 0.0, "wrapped+flags", F=F, shift=np.zeros(2))
    r = compute_strain(ref, cur, method="lsq", fields=("E",), warn=False)
    np.testing.assert_allclose(r["E"], np.broadcast_to(green_lagrange(F), r["E"].shape), atol=1e-10)


def test_snapshot_validation_and_take():
    box = [[0, 1], [0, 2]]
    s = Snapshot(np.zeros((3, 2)), box=box, periodic=(True, False), tilt=0.25)
    t = s.take([2, 0])
    assert t.periodic == (True, False) and t.tilt == 0.25 and t.plane is None
    with pytest.raises(InputError, match="periodic x axis needs the box"):
        Snapshot(np.zeros((3, 2)), periodic=(True, False))
    with pytest.raises(InputError, match="two booleans"):
        Snapshot(np.zeros((3, 2)), box=box, periodic=True)
    with pytest.raises(InputError, match="tilt"):
        Snapshot(np.zeros((3, 2)), tilt=0.1)
    with pytest.raises(InputError, match="periodic y axis needs yhi > ylo"):
        Snapshot(np.zeros((3, 2)), box=[[0, 1], [2, 2]], periodic=(False, True))
    with pytest.raises(InputError, match="plane"):
        Snapshot(np.zeros((3, 2)), plane="xx")


def test_mismatched_periodicity_is_refused():
    X = _lattice(*_cell((0, 0), 1.0, 1.0, 0.0), na=8, nb=8)
    a = Snapshot(X, box=[[0, 1], [0, 1]], periodic=(True, True))
    b = Snapshot(X, box=[[0, 1], [0, 1]])
    with pytest.raises(InputError, match="disagree on the periodic axes"):
        compute_strain(a, b, warn=False)


@pytest.mark.parametrize("ext", [".dump", ".npz", ".csv"])
def test_periodic_tilt_and_plane_round_trip(tmp_path, ext):
    from fem_strain import write_snapshot

    X = _lattice(*_cell((0.1, 0.2), 1.0, 1.0, 0.2), na=5, nb=5)
    s = Snapshot(X, box=[[0.1, 1.1], [0.2, 1.2]], periodic=(True, False), tilt=0.2,
                 attrs={"ix": np.arange(25) % 3 - 1})
    write_snapshot(s, tmp_path / ("s" + ext))
    r = read_snapshot(tmp_path / ("s" + ext))
    assert r.periodic == (True, False) and r.tilt == 0.2
    np.testing.assert_array_equal(r.box, s.box)
    np.testing.assert_array_equal(r.positions, s.positions)
    np.testing.assert_array_equal(r.attrs["ix"], s.attrs["ix"])


def test_writer_header_says_the_real_boundaries(tmp_path):
    from fem_strain import write_snapshot

    X = _lattice(*_cell((0.0, 0.0), 1.0, 1.0, 0.0), na=4, nb=4)
    write_snapshot(Snapshot(X, box=[[0, 1], [0, 1]]), tmp_path / "walls.dump")
    assert "ITEM: BOX BOUNDS ff ff pp\n" in (tmp_path / "walls.dump").read_text()
    assert read_snapshot(tmp_path / "walls.dump").periodic == (False, False)
    write_snapshot(Snapshot(X, box=[[0, 1], [0, 1]], periodic=(True, True), tilt=-0.25), tmp_path / "p.dump")
    text = (tmp_path / "p.dump").read_text()
    # LAMMPS's triclinic form: bounding box of the tilted cell, then the tilt factor
    assert "ITEM: BOX BOUNDS xy xz yz pp pp pp\n-0.25 1.0 -0.25\n0.0 1.0 0.0\n" in text


@pytest.mark.parametrize("tilt", [0.0, 0.3])
@pytest.mark.parametrize("cols", ["wrapped+flags", "wrapped"])
def test_matches_ovito_in_periodic_cells_at_the_seams_too(tmp_path, tilt, cols):
    pytest.importorskip("ovito")
    ref, cur, _, _ = _pair(tmp_path, tilt, cols, noise=2e-3)
    from fem_strain.benchmark.ovito_reference import ovito_atomic_strain_files

    F_ov, invalid, pbc = ovito_atomic_strain_files(tmp_path / f"cur_{cols}.dump", tmp_path / f"ref_{cols}.dump", 0.2)
    assert pbc == (True, True, True) and not invalid.any()
    r = compute_strain(ref, cur, method="lsq", fields=("F",), cutoff=0.2, warn=False)
    assert r.valid.all()
    assert np.abs(r["F"] - F_TRUE).max() > 1e-3  # non-affine: every particle's F is its own
    np.testing.assert_allclose(r["F"], F_ov, rtol=0, atol=1e-10)


def test_ovito_reads_our_walled_and_periodic_dumps_with_matching_strain(tmp_path):
    """Our writer's headers are honest: OVITO takes the walls as walls and the periodic cell as periodic."""
    pytest.importorskip("ovito")
    from fem_strain import write_snapshot
    from fem_strain.benchmark.ovito_reference import ovito_atomic_strain_files

    rng = np.random.default_rng(3)
    o, a, b = _cell((0.0, 0.0), 1.0, 1.0, 0.2)
    X = _lattice(o, a, b, na=16, nb=16)
    F = np.array([[1.04, 0.1], [0.0, 0.97]])
    x = X @ F.T + 1e-3 * rng.normal(size=X.shape)
    ids = np.arange(1, len(X) + 1)
    # walled: the box of the walls; OVITO once saw "pp pp pp" here and computed fake strain at the walls
    box_r, box_c = [[-0.1, 1.3], [-0.1, 1.1]], [[-0.1, 1.4], [-0.1, 1.1]]
    write_snapshot(Snapshot(X, ids=ids, box=box_r), tmp_path / "ref.dump")
    write_snapshot(Snapshot(x, ids=ids, box=box_c), tmp_path / "cur.dump")
    F_ov, invalid, pbc = ovito_atomic_strain_files(tmp_path / "cur.dump", tmp_path / "ref.dump", 0.15)
    assert pbc == (False, False, True)
    r = compute_strain(read_snapshot(tmp_path / "ref.dump"), read_snapshot(tmp_path / "cur.dump"),
                       method="lsq", fields=("F",), cutoff=0.15, warn=False)
    np.testing.assert_array_equal(invalid, ~r.valid)
    assert r.valid.all()
    np.testing.assert_allclose(r["F"], F_ov, rtol=0, atol=1e-10)
    # periodic and tilted, wrapped with image flags: the same through the seams
    box = [[0.0, 1.0], [0.0, 1.0]]
    W, ix, iy = wrap_positions(X, box, 0.2)
    Fc_a, Fc_b = F @ a, F @ b
    box_cur = [[0.0, Fc_a[0]], [0.0, Fc_b[1]]]
    w, jx, jy = wrap_positions(x, box_cur, Fc_b[0])
    write_snapshot(Snapshot(W, ids=ids, box=box, periodic=(True, True), tilt=0.2, attrs={"ix": ix, "iy": iy}),
                   tmp_path / "pref.dump")
    write_snapshot(Snapshot(w, ids=ids, box=box_cur, periodic=(True, True), tilt=Fc_b[0],
                            attrs={"ix": jx, "iy": jy}), tmp_path / "pcur.dump")
    F_ov, invalid, pbc = ovito_atomic_strain_files(tmp_path / "pcur.dump", tmp_path / "pref.dump", 0.15)
    assert pbc == (True, True, True) and not invalid.any()
    r = compute_strain(read_snapshot(tmp_path / "pref.dump"), read_snapshot(tmp_path / "pcur.dump"),
                       method="lsq", fields=("F",), cutoff=0.15, warn=False)
    assert r.valid.all()
    np.testing.assert_allclose(r["F"], F_ov, rtol=0, atol=1e-10)


def test_method_warnings_speak_of_real_particles_only():
    from fem_strain.methods import MethodOutput
    from fem_strain.periodic import drop_ghosts

    flags = {"too_few_neighbours": np.array([False, False, True, True]), "collinear": np.array([0, 1, 0, 0], bool)}
    out = MethodOutput(H=np.zeros((4, 2, 2)), flags=flags, warnings=[
        "2 particle(s) have fewer than 3 neighbours within the cutoff; see flags['too_few_neighbours']",
        "1 particle(s) have (nearly) collinear neighbours; see flags['collinear']",
        "5 inverted element(s) (J <= 0) touching 1 particle(s); see flags['collinear']", "something else"])
    drop_ghosts(out, 2)  # particles 2, 3 are ghosts
    assert out.warnings == [
        "1 particle(s) have (nearly) collinear neighbours; see flags['collinear']",
        "5 inverted element(s) (J <= 0) touching 1 particle(s); see flags['collinear'] "
        "(counts include the ghost copies across the periodic seams)", "something else"]


def test_flipped_tilt_of_a_sheared_cell(tmp_path):
    # simple shear 0.8 of a square cell: LAMMPS flips the tilt from 0.8 Lx to -0.2 Lx (same lattice);
    # with image flags the strain stays exact, seams included
    F = np.array([[1.0, 0.8], [0.0, 1.0]])
    o, a, b = _cell((0.0, 0.0), 1.5, 1.5, 0.0)
    X = _lattice(o, a, b, na=18, nb=18)
    x = X @ F.T
    n = len(X)
    ids = np.arange(1, n + 1)
    box = np.array([[0.0, 1.5], [0.0, 1.5]])
    flipped = float((F @ b)[0] - a[0])  # -0.3 = -0.2 Lx
    _dump(tmp_path / "ref.dump", X, ids, box, 0.0, np.full(n, 0.04))
    _dump(tmp_path / "cur.dump", x, ids, box, flipped, np.full(n, 0.04))
    assert f" {flipped!r}\n" in (tmp_path / "cur.dump").read_text()
    ref, cur = read_snapshot(tmp_path / "ref.dump"), read_snapshot(tmp_path / "cur.dump")
    for method in ("fem", "lsq"):
        r = compute_strain(ref, cur, method=method, fields=("E",), warn=False)
        assert r.valid.all()
        np.testing.assert_allclose(r["E"], np.broadcast_to(green_lagrange(F), r["E"].shape), rtol=0, atol=1e-10)


def test_periodic_fem_element_fields_evaluated_on_first_read_survive_pickling(tmp_path):
    """The default FEM path evaluates the element gradients on first read, also after the ghosts' triangles are
    dropped; the result pickles (Dask ships results) and its element fields are the real triangles' exact values."""
    import pickle

    ref, cur, _, _ = _pair(tmp_path, 0.3, "wrapped+flags")
    r = compute_strain(ref, cur, fields=("E12",), warn=False)
    assert callable(r.element._H)  # not evaluated yet
    back = pickle.loads(pickle.dumps(r))
    for res in (back, r):
        E = res.element["E"]
        assert E.shape == (res.mesh.triangles.shape[0], 2, 2)
        np.testing.assert_allclose(E, np.broadcast_to(green_lagrange(F_TRUE), E.shape), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(back.element["E12"], r.element["E12"])
