"""Snapshot file formats: round trips, real-layout samples, malformed input, fuzzing."""
import gzip
import io
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fem_strain.errors import InputError, ReadError
from fem_strain.io import _FORMATS, formats, read_snapshot, register_format, write_snapshot
from fem_strain.io import lammps_dump
from fem_strain.snapshot import Snapshot

DATA = Path(__file__).parents[1] / "data"
EXTS = [".dump", ".dump.gz", ".lammpstrj", ".csv", ".csv.gz", ".npz", ".vtu", ".vtk"]


def _awkward_snapshot(n=40, seed=0):
    """Values that break sloppy float formatting: subnormals, -0.0, huge, tiny, many digits."""
    rng = np.random.default_rng(seed)
    pos = rng.standard_normal((n, 2)) * 10.0 ** rng.integers(-8, 8, (n, 2))
    pos[:4, 0] = [5e-324, -0.0, 1e300, np.pi]
    radius = rng.uniform(3e-4, 6e-4, n)
    radius[0] = 2.2250738585072014e-308
    attrs = {
        "type": rng.integers(1, 4, n),
        "layer": np.arange(n) % 7,
        "vx": rng.standard_normal(n) * 1e-3,
        "omega": np.zeros(n),  # integral-valued float column stays float
    }
    return Snapshot(pos, ids=rng.permutation(n) * 3 + 1, radius=radius, attrs=attrs, step=12345,
                    time=0.1 + 0.2, box=[[-1e301, 1e301], [-1e9, 1e9]])


def _bits(a):
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def _assert_same(r, s, meta=True):
    np.testing.assert_array_equal(_bits(r.positions), _bits(s.positions))  # bit-exact, -0.0 included
    np.testing.assert_array_equal(r.ids, s.ids)
    np.testing.assert_array_equal(_bits(r.radius), _bits(s.radius))
    assert set(r.attrs) == set(s.attrs)
    for k, v in s.attrs.items():
        assert r.attrs[k].dtype == v.dtype, k
        np.testing.assert_array_equal(r.attrs[k], v)
    if meta:
        assert r.step == s.step and r.time == s.time
        np.testing.assert_array_equal(r.box, s.box)


# ---------------------------------------------------------------- registry
def test_formats_listing():
    f = {d["name"]: d for d in formats()}
    assert set(f) >= {"lammps-dump", "csv", "npz", "vtu"}
    assert ".liggghts.gz" in f["lammps-dump"]["extensions"] and ".csv.gz" in f["csv"]["extensions"]
    assert all(d["can_read"] and d["can_write"] and d["description"] for d in f.values())


def test_unknown_extension_and_format_list_known_formats(tmp_path):
    with pytest.raises(InputError, match="lammps-dump.*csv.*npz.*vtu"):
        read_snapshot(tmp_path / "a.pdb")
    with pytest.raises(InputError, match="unknown format 'pdb'.*npz"):
        read_snapshot(tmp_path / "a.csv", format="pdb")
    with pytest.raises(InputError, match="known formats"):
        write_snapshot(Snapshot(np.zeros((1, 2))), tmp_path / "a.gz")


def test_missing_file_is_read_error(tmp_path):
    with pytest.raises(ReadError, match="nope.dump"):
        read_snapshot(tmp_path / "nope.dump")


@pytest.mark.parametrize("ext", EXTS)
def test_round_trip_bit_exact(tmp_path, ext):
    s = _awkward_snapshot()
    p = tmp_path / ("snap" + ext)
    write_snapshot(s, p)
    r = read_snapshot(p)
    # .vtu keeps step and time as field data, not the box; legacy .vtk (meshio writes no field data) none.
    _assert_same(r, s, meta=ext not in (".vtu", ".vtk"))
    if ext == ".vtu":
        assert r.box is None and r.step == s.step and r.time == s.time
    if ext == ".vtk":
        assert r.box is None and r.step is None and r.time is None
    assert [q.name for q in tmp_path.iterdir()] == [p.name]  # atomic write left no temporary


@pytest.mark.parametrize("ext", EXTS)
def test_round_trip_minimal_and_empty(tmp_path, ext):
    for s in (Snapshot([[0.5, 0.25]]), Snapshot(np.empty((0, 2)))):
        p = tmp_path / ("m" + ext)
        if len(s) == 0 and ext in (".vtu", ".vtk"):
            with pytest.raises(InputError, match="at least one particle"):
                write_snapshot(s, p)
            continue
        write_snapshot(s, p)
        r = read_snapshot(p)
        np.testing.assert_array_equal(r.positions, s.positions)
        np.testing.assert_array_equal(r.ids, s.ids)
        assert r.radius is None


@pytest.mark.parametrize("ext", EXTS)
def test_read_from_stream_needs_format_or_name(tmp_path, ext):
    s = _awkward_snapshot(10)
    p = tmp_path / ("s" + ext)
    write_snapshot(s, p)
    raw = p.read_bytes()
    name = next(d["name"] for d in formats() if ext in d["extensions"])
    _assert_same(read_snapshot(io.BytesIO(raw), format=name), s, meta=False)
    with pytest.raises(InputError, match="format="):
        read_snapshot(io.BytesIO(raw))
    named = io.BytesIO(raw)
    named.name = "upload" + ext.upper()  # extension matching is case-insensitive
    _assert_same(read_snapshot(named), s, meta=False)


def test_explicit_format_overrides_extension(tmp_path):
    s = _awkward_snapshot(5)
    p = tmp_path / "data.txt"
    write_snapshot(s, p, format="csv")
    assert p.read_bytes().startswith(b"# fem_strain:")
    _assert_same(read_snapshot(p, format="csv"), s)
    q = tmp_path / "weird.bin"
    write_snapshot(s, q, format="npz")  # np.savez must not append ".npz" to the temporary
    _assert_same(read_snapshot(q, format="npz"), s)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["data.txt", "weird.bin"]


def test_register_custom_format_and_clash(tmp_path):
    def reader(stream, source, frame):
        v = np.frombuffer(stream.read(), dtype="<f8")
        return Snapshot(v.reshape(-1, 2))

    def writer(snap, path):
        Path(path).write_bytes(snap.positions.astype("<f8").tobytes())

    try:
        register_format("rawxy", [".RAWXY"], reader, writer, "raw little-endian x,y pairs")
        p = tmp_path / "a.rawxy"
        write_snapshot(Snapshot([[1.0, 2.0], [3.0, 4.0]]), p)
        assert read_snapshot(p).positions.tolist() == [[1, 2], [3, 4]]
        assert any(d["name"] == "rawxy" for d in formats())
        with pytest.raises(InputError, match="already belong"):
            register_format("other", [".rawxy"], reader, None)
    finally:
        _FORMATS.pop("rawxy", None)


def test_failed_write_keeps_old_file(tmp_path):
    def writer(snap, path):
        Path(path).write_text("partial")
        raise RuntimeError("disk full")

    try:
        register_format("broken", [".broken"], None, writer)
        p = tmp_path / "a.broken"
        p.write_text("old")
        with pytest.raises(RuntimeError):
            write_snapshot(Snapshot([[0.0, 0.0]]), p)
        assert p.read_text() == "old" and len(list(tmp_path.iterdir())) == 1
        with pytest.raises(InputError, match="cannot be read"):
            read_snapshot(p)
    finally:
        _FORMATS.pop("broken", None)


# ---------------------------------------------------------------- LAMMPS / LIGGGHTS
def test_lammps_custom_sample():
    s = read_snapshot(DATA / "lammps_custom.dump")
    assert s.step == 1000 and s.ids.tolist() == [3, 1, 5, 2, 4]
    np.testing.assert_array_equal(s.positions[:, 0], [0.0123, 0.0456, 0.0789, 0.0912, 0.0333])
    np.testing.assert_array_equal(s.radius, [0.0005, 0.0004, 0.0003, 0.0006, 0.00035])
    np.testing.assert_array_equal(s.box, [[0.0, 0.1], [0.0, 0.05]])
    assert set(s.attrs) == {"type", "vx", "vy", "c_ke", "v_layer", "c_stress_1"}  # z dropped, [1] sanitised
    assert s.attrs["type"].dtype == np.int64 and s.attrs["type"].tolist() == [1, 2, 1, 1, 2]
    assert s.attrs["c_stress_1"].tolist() == [-12.5, 3.25, 0.0, 100.0, -0.5]


def test_liggghts_duplicated_type_column_merged():
    s = read_snapshot(DATA / "liggghts.liggghts")
    assert s.step == 35000 and len(s) == 4
    assert s.attrs["type"].tolist() == [1, 1, 2, 1]
    assert {"ix", "vx", "fy", "omegaz"} <= set(s.attrs) and "type_2" not in s.attrs
    assert s.attrs["iy"].tolist() == [0, 0, -1, 0] and s.attrs["iy"].dtype == np.int64
    np.testing.assert_array_equal(s.radius, [0.0015, 0.0015, 0.002, 0.0015])


def test_duplicated_column_with_different_values_is_ambiguous(tmp_path):
    text = (DATA / "liggghts.liggghts").read_text().replace("\n3 2 2 ", "\n3 2 7 ")
    p = tmp_path / "dup.liggghts"
    p.write_text(text)
    with pytest.raises(ReadError, match=r"dup.liggghts, line 9: column 'type' appears more than once"):
        read_snapshot(p)


def test_scaled_triclinic_unscaled_with_tilt():
    s = read_snapshot(DATA / "atom_scaled_triclinic.atom")
    # cell xlo=0 lx=4, ylo=0 ly=2, xy=-1: x = 4 xs - ys, y = 2 ys
    np.testing.assert_allclose(s.positions, [[0, 0], [1.5, 1.0], [3.0, 2.0]], atol=1e-15)
    np.testing.assert_array_equal(s.box, [[0, 4], [0, 2]])


def test_general_triclinic_abc_origin(tmp_path):
    p = tmp_path / "g.dump"
    p.write_text("ITEM: TIMESTEP\n1\nITEM: NUMBER OF ATOMS\n2\nITEM: BOX BOUNDS abc origin pp pp pp\n"
                 "2 0 0 -1\n0 3 0 5\n0 0 1 -0.5\nITEM: ATOMS id xs ys\n1 0.5 0.5\n2 1 0\n")
    s = read_snapshot(p)
    np.testing.assert_array_equal(s.positions, [[0, 6.5], [1, 5]])
    np.testing.assert_array_equal(s.box, [[-1, 1], [5, 8]])


def test_multiframe_selection(tmp_path):
    p = DATA / "multiframe.lammpstrj"
    steps = [read_snapshot(p, frame=k).step for k in (0, 1, 2, -1, -2, -3)]
    assert steps == [0, 100, 200, 200, 100, 0]
    s = read_snapshot(p, frame=1)
    assert s.ids.tolist() == [2, 1, 3] and s.positions[0].tolist() == [2.5, 1.0]
    for bad in (3, -4):
        with pytest.raises(ReadError, match=r"frame .* requested, but the file holds 3 frame\(s\)"):
            read_snapshot(p, frame=bad)
    assert lammps_dump.count_frames(p) == 3
    assert [f.step for f in lammps_dump.iter_frames(p)] == [0, 100, 200]
    # gzip, detected from the content (and from the .gz extension)
    gz = tmp_path / "multi.lammpstrj.gz"
    gz.write_bytes(gzip.compress(p.read_bytes()))
    np.testing.assert_array_equal(read_snapshot(gz, frame=-1).positions, read_snapshot(p, frame=2).positions)
    assert read_snapshot(io.BytesIO(gz.read_bytes()), format="lammps-dump", frame=1).step == 100


def test_write_frames_and_append(tmp_path):
    frames = [_awkward_snapshot(7, seed=k) for k in range(3)]
    p = tmp_path / "traj.dump.gz"
    lammps_dump.write_frames(frames, p)
    for k, s in enumerate(frames):
        _assert_same(read_snapshot(p, frame=k), s, meta=False)
    with open(tmp_path / "b.dump", "wb") as fh:
        for s in frames:
            lammps_dump.append_frame(s, fh)
    assert lammps_dump.count_frames(tmp_path / "b.dump") == 3


def test_shuffled_column_order_and_extra_items(tmp_path):
    s = _awkward_snapshot(12)
    p = tmp_path / "a.dump"
    write_snapshot(s, p)
    lines = p.read_text().splitlines()
    i = next(k for k, l in enumerate(lines) if l.startswith("ITEM: ATOMS"))
    names = lines[i].split()[2:]
    perm = np.random.default_rng(3).permutation(len(names))
    head = lines[:i] + ["ITEM: UNITS", "si", "ITEM: ATOMS " + " ".join(names[j] for j in perm)]
    body = [" ".join(np.array(l.split())[perm]) for l in lines[i + 1:]]
    q = tmp_path / "b.dump"
    q.write_text("\n".join(head + body) + "\n")
    _assert_same(read_snapshot(q), s)


def test_unwrapped_and_diameter_columns(tmp_path):
    p = tmp_path / "u.dump"
    p.write_text("ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\n2\nITEM: ATOMS id xu yu diameter x\n"
                 "1 1.5 2.5 0.2 9\n2 3.5 4.5 0.4 9\n")
    s = read_snapshot(p)  # x without y does not count as positions
    assert s.positions.tolist() == [[1.5, 2.5], [3.5, 4.5]] and s.radius.tolist() == [0.1, 0.2]
    assert s.box is None and "x" not in s.attrs


_GOOD = ("ITEM: TIMESTEP\n5\nITEM: NUMBER OF ATOMS\n3\nITEM: BOX BOUNDS pp pp pp\n0 1\n0 1\n-0.5 0.5\n"
         "ITEM: ATOMS id type x y z\n1 1 0.1 0.1 0\n2 1 0.2 0.2 0\n3 1 0.3 0.3 0\n")


@pytest.mark.parametrize("text, pattern, frame", [
    (_GOOD.rsplit("3 1 0.3", 1)[0], r"line 12: file ends after 2 of the 3 atom lines .*line 4", 0),
    (_GOOD.replace("2 1 0.2 0.2 0", "2 1 0.2 0.2"), r"line 11: expected 5 columns \(id type x y z\), got 4", 0),
    (_GOOD.replace("2 1 0.2 0.2 0", "2 1 0.2 abc 0"), r"line 11: column 4: expected a number, got 'abc'", 0),
    (_GOOD.replace("ITEM: ATOMS id type x y z\n", ""), r"line 9: .*'ITEM: ATOMS <columns>' header must precede", 0),
    (_GOOD.split("ITEM: ATOMS")[0], r"line 9: unexpected end of file: expected 'ITEM: ATOMS", 0),
    (_GOOD.replace("ITEM: NUMBER OF ATOMS\n3\n", ""), r"line 7: 'ITEM: ATOMS' before 'ITEM: NUMBER OF ATOMS'", 0),
    (_GOOD.replace("ITEM: BOX BOUNDS pp pp pp", "ITEM: BOX BOUNDS xy xz yz pp pp pp"),
     r"line 6: expected 3 numbers \(xlo xhi tilt\)", 0),
    (_GOOD.replace("ITEM: NUMBER OF ATOMS\n3", "ITEM: NUMBER OF ATOMS\n2"),
     r"line 12: expected an 'ITEM: \.\.\.' line .*more atom lines than NUMBER OF ATOMS", 0),
    (_GOOD + _GOOD.replace("ITEM: NUMBER OF ATOMS\n3", "ITEM: NUMBER OF ATOMS\n4") + _GOOD,
     r"line 25: found 'ITEM: TIMESTEP' inside the atom block: NUMBER OF ATOMS is larger", 1),
    (_GOOD + _GOOD.replace("ITEM: NUMBER OF ATOMS\n3", "ITEM: NUMBER OF ATOMS\n4") + _GOOD,
     r"line 25: found an 'ITEM:' line inside the atom block: NUMBER OF ATOMS \(4, line 16\)", 2),
    (_GOOD + _GOOD.replace("ITEM: NUMBER OF ATOMS\n3", "ITEM: NUMBER OF ATOMS\n4"),
     r"line 25: file ends after 3 of the 4 atom lines", -1),
    (_GOOD.replace("\n3\nITEM: BOX", "\nthree\nITEM: BOX"), r"line 4: expected an integer \(number of atoms\)", 0),
    (_GOOD.replace("0 1\n0 1\n", "0 1\n0\n"), r"line 7: expected 2 numbers \(ylo yhi\)", 0),
    (_GOOD.replace("ITEM: ATOMS id type x y z", "ITEM: ATOMS id type a b c"), r"line 9: no position columns", 0),
    (_GOOD.replace("2 1 0.2 0.2 0", "1 1 0.2 0.2 0"), r"duplicated id", 0),
    (_GOOD.replace("2 1 0.2 0.2 0", "2 1 nan 0.2 0"), r"NaN/Inf coordinates, ids 2", 0),
    ("", r"line 1: no frame found", 0),
    ("ITEM: TIMESTEP\n", r"line 2: unexpected end of file: expected the timestep", 0),
])
def test_malformed_dump_names_the_line(tmp_path, text, pattern, frame):
    p = tmp_path / "bad.dump"
    p.write_text(text)
    with pytest.raises(ReadError, match=r"bad\.dump.*" + pattern):
        read_snapshot(p, frame=frame)


def test_nan_positions_is_input_error_from_any_reader(tmp_path):
    s = Snapshot([[0.0, 0.0], [1.0, 1.0]])
    write_snapshot(s, tmp_path / "a.csv")
    text = (tmp_path / "a.csv").read_text().replace("1.0,1.0", "nan,1.0")
    (tmp_path / "a.csv").write_text(text)
    with pytest.raises(InputError, match="NaN"):
        read_snapshot(tmp_path / "a.csv")
    np.savez(tmp_path / "b.npz", positions=np.array([[0.0, np.inf]]))
    with pytest.raises(InputError, match=r"b\.npz.*NaN/Inf"):
        read_snapshot(tmp_path / "b.npz")


# ---------------------------------------------------------------- CSV
def test_csv_layout_case_comments_and_line_numbers(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("# exported by hand\n\n Y ,\"X\",Radius,Type\r\n2.5,1.5,0.1,3\r\n# mid comment\r\n\r\n4.5,3.5,0.2,4\r\n")
    s = read_snapshot(p)
    assert s.positions.tolist() == [[1.5, 2.5], [3.5, 4.5]] and s.ids.tolist() == [0, 1]
    assert s.radius.tolist() == [0.1, 0.2] and s.attrs["type"].tolist() == [3, 4]
    p.write_text("x,y,id\n# c\n1,2,7\n# c\n3,oops,8\n")
    with pytest.raises(ReadError, match=r"a\.csv, line 5: column 2: expected a number, got 'oops'"):
        read_snapshot(p)
    p.write_text("x,y,id\n1,2,7\n3,8\n")
    with pytest.raises(ReadError, match=r"a\.csv, line 3: expected 3 columns \(x,y,id\), got 2"):
        read_snapshot(p)
    p.write_text("# only a comment\n")
    with pytest.raises(ReadError, match=r"line 2: expected a header row"):
        read_snapshot(p)
    p.write_text("id,x,radius\n1,2,3\n")
    with pytest.raises(ReadError, match=r"line 1: header row must name columns 'x' and 'y'"):
        read_snapshot(p)
    p.write_text("x,y,x\n1,2,3\n")
    with pytest.raises(ReadError, match=r"line 1: .*more than once"):
        read_snapshot(p)


# ---------------------------------------------------------------- NPZ
def test_npz_float32_and_xy_keys(tmp_path):
    p = tmp_path / "a.npz"
    pos = np.random.default_rng(0).random((5, 2)).astype(np.float32)
    np.savez(p, x=pos[:, 0], y=pos[:, 1], id=np.arange(5, dtype=np.int32) + 1, step=np.int32(3),
             vel=np.ones((5, 2)), label=np.array(list("abcde")), mass=np.ones(5, dtype=np.float32))
    s = read_snapshot(p)
    assert s.positions.dtype == np.float64 and s.ids.dtype == np.int64 and s.step == 3
    np.testing.assert_array_equal(s.positions, pos.astype(np.float64))
    assert set(s.attrs) == {"mass"}  # (N,2) and string arrays skipped


def test_npz_object_array_never_unpickled(tmp_path):
    p = tmp_path / "evil.npz"
    np.savez(p, positions=np.zeros((2, 2)), radius=np.array([1.0, "x"], dtype=object))
    with pytest.raises(ReadError, match=r"evil\.npz.*'radius' holds Python objects"):
        read_snapshot(p)
    np.save(tmp_path / "single.npy", np.zeros((2, 2)))
    with pytest.raises(ReadError, match="npz"):
        read_snapshot(tmp_path / "single.npy", format="npz")
    np.savez(tmp_path / "nopos.npz", radius=np.ones(3))
    with pytest.raises(ReadError, match="no 'positions'"):
        read_snapshot(tmp_path / "nopos.npz")


# ---------------------------------------------------------------- VTU
def test_vtu_refuses_dtd_and_entities(tmp_path):
    s = Snapshot([[0.0, 1.0]])
    p = tmp_path / "a.vtu"
    write_snapshot(s, p)
    raw = p.read_bytes()
    evil = raw.replace(b"<VTKFile", b'<!DOCTYPE lol [<!ENTITY a "aaaa">]>\n<VTKFile', 1)
    p.write_bytes(evil)
    with pytest.raises(ReadError, match="DOCTYPE/ENTITY"):
        read_snapshot(p)


def test_vtu_stream_uses_removed_temporary_and_skips_vectors(tmp_path, monkeypatch):
    import meshio

    pts = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.0]])
    mesh = meshio.Mesh(pts, [("vertex", np.array([[0], [1]]))],
                       point_data={"ids": np.array([5, 6]), "velocity": np.ones((2, 3)), "rho": np.array([1.0, 2.0])})
    src = tmp_path / "m.vtu"
    mesh.write(src)
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    s = read_snapshot(io.BytesIO(src.read_bytes()), format="vtu")
    assert s.ids.tolist() == [5, 6] and s.positions.tolist() == [[0, 0], [1, 2]]
    assert set(s.attrs) == {"rho"}
    with pytest.raises(ReadError):
        read_snapshot(io.BytesIO(b"<VTKFile garbage"), format="vtu")
    assert list(scratch.iterdir()) == []


# ---------------------------------------------------------------- OVITO interoperability
def _plain_snapshot(n, seed=0):
    rng = np.random.default_rng(seed)
    return Snapshot(rng.random((n, 2)) * 0.35, ids=rng.permutation(n) + 1, radius=rng.uniform(3e-4, 6e-4, n),
                    attrs={"type": rng.integers(1, 3, n), "layer": np.arange(n) % 7,
                           "vx": rng.standard_normal(n) * 1e-3}, step=4000)


def _ovito():
    try:
        import ovito.io
    except Exception:  # pragma: no cover - optional
        pytest.skip("ovito not available")
    import ovito.io
    return ovito.io


def test_ovito_reads_our_dump(tmp_path):
    oio = _ovito()
    s = _plain_snapshot(30)
    p = tmp_path / "ours.dump"
    write_snapshot(s, p)
    data = oio.import_file(str(p)).compute()
    P = data.particles
    np.testing.assert_array_equal(np.asarray(P.identifiers), s.ids)
    np.testing.assert_allclose(np.asarray(P.positions)[:, :2], s.positions, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(np.asarray(P["layer"]), s.attrs["layer"])
    np.testing.assert_allclose(np.asarray(P["Radius"]), s.radius, rtol=1e-6)  # OVITO keeps radii as float32
    assert data.attributes["Timestep"] == s.step


def test_we_read_ovito_export(tmp_path):
    oio = _ovito()
    s = _plain_snapshot(25)
    src = tmp_path / "ours.dump"
    write_snapshot(s, src)
    out = tmp_path / "ovito.dump"
    oio.export_file(oio.import_file(str(src)), str(out), "lammps/dump",
                    columns=["Particle Identifier", "Particle Type", "Position.X", "Position.Y", "Position.Z",
                             "Radius", "Velocity.X", "layer"])
    r = read_snapshot(out)  # OVITO writes 'BOX BOUNDS abc origin' and 10 decimal places
    np.testing.assert_array_equal(r.ids, s.ids)
    np.testing.assert_allclose(r.positions, s.positions, rtol=0, atol=5.01e-11)
    np.testing.assert_allclose(r.radius, s.radius, rtol=1e-6)
    np.testing.assert_allclose(r.attrs["vx"], s.attrs["vx"], rtol=0, atol=5.01e-11)
    np.testing.assert_array_equal(r.attrs["type"], s.attrs["type"])
    np.testing.assert_array_equal(r.attrs["layer"], s.attrs["layer"])
    assert r.step == s.step


# ---------------------------------------------------------------- fuzzing
def _valid_files():
    d = tempfile.mkdtemp()
    s = _awkward_snapshot(6)
    out = {}
    for ext in (".dump", ".dump.gz", ".csv", ".npz", ".vtu", ".vtk"):
        p = os.path.join(d, "f" + ext)
        write_snapshot(s, p)
        out[ext] = Path(p).read_bytes()
        os.unlink(p)
    os.rmdir(d)
    return out


_VALID = _valid_files()
_FORMAT_OF = {".dump": "lammps-dump", ".dump.gz": "lammps-dump", ".csv": "csv", ".npz": "npz",
              ".vtu": "vtu", ".vtk": "vtu"}


def _read_or_read_error(raw, fmt):
    try:
        s = read_snapshot(io.BytesIO(raw), format=fmt)
    except ReadError:
        return None
    assert isinstance(s, Snapshot)
    return s


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400), st.sampled_from(sorted(set(_FORMAT_OF.values()))))
def test_fuzz_random_bytes(raw, fmt):
    _read_or_read_error(raw, fmt)


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(_VALID)), st.data())
def test_fuzz_mutated_valid_files(ext, data):
    raw = bytearray(_VALID[ext])
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "insert", "delete", "truncate"]))
        i = data.draw(st.integers(0, max(len(raw) - 1, 0)))
        if op == "flip" and raw:
            raw[i] = data.draw(st.integers(0, 255))
        elif op == "insert":
            raw[i:i] = data.draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del raw[i:i + data.draw(st.integers(1, 16))]
        else:
            del raw[i:]
    _read_or_read_error(bytes(raw), _FORMAT_OF[ext])


@pytest.mark.parametrize("ext", EXTS)
def test_attr_dtypes_survive_as_values(tmp_path, ext):
    n = 5
    attrs = {"flag": np.array([True, False, True, True, False]), "f32": np.linspace(0, 1, n, dtype=np.float32),
             "u8": np.arange(n, dtype=np.uint8), "half": np.ones(n, dtype=np.float16)}
    s = Snapshot(np.random.default_rng(0).random((n, 2)), attrs=attrs)
    assert s.attrs["half"].dtype == np.float64
    p = tmp_path / ("d" + ext)
    write_snapshot(s, p)
    r = read_snapshot(p)
    for k, v in s.attrs.items():
        np.testing.assert_array_equal(r.attrs[k].astype(np.float64), v.astype(np.float64))


def test_csv_whitespace_only_lines_are_blank(tmp_path):
    p = tmp_path / "w.csv"
    p.write_text("x,y\n1,2\n   \n3,4\n")
    assert read_snapshot(p).positions.tolist() == [[1, 2], [3, 4]]


def test_clashing_sanitised_names_get_suffixes_in_linear_time(tmp_path):
    p = tmp_path / "c.dump"
    p.write_text("ITEM: NUMBER OF ATOMS\n1\nITEM: ATOMS x y c_a[1] c_a_1 step radius_\n1 2 3 4 5 6\n")
    s = read_snapshot(p)
    assert {k: float(v[0]) for k, v in s.attrs.items()} == {"c_a_1": 3.0, "c_a_1_2": 4.0, "step_2": 5.0,
                                                           "radius_2": 6.0}
    # A hostile header with many clashing names and no atoms must not take quadratic time.
    import itertools

    raw = ["c" + "".join(t) + "0" for t in itertools.product("[({", repeat=10)]  # 59049 names -> all "c_0"
    p.write_text(f"ITEM: NUMBER OF ATOMS\n0\nITEM: ATOMS x y {' '.join(raw)}\n")
    s = read_snapshot(p)
    assert len(s) == 0 and len(s.attrs) == len(raw) and f"c_0_{len(raw)}" in s.attrs


def test_gunzip_limit(tmp_path):
    from fem_strain.io import ReadLimits

    p = tmp_path / "big.dump.gz"
    p.write_bytes(gzip.compress(_GOOD.encode() + b"\n" * 100000))
    assert len(read_snapshot(p)) == 3
    with pytest.raises(ReadError, match="decompresses to more than 50000 bytes"):
        read_snapshot(p, limits=ReadLimits(max_decompressed_bytes=50000))
    assert len(read_snapshot(p)) == 3  # a limit is per call, not a setting left behind


def test_huge_text_ids_refused(tmp_path):
    p = tmp_path / "h.csv"
    p.write_text("id,x,y\n9007199254740993,0,0\n")
    with pytest.raises(ReadError, match=r"line 1: ids of 2\*\*53"):
        read_snapshot(p)
    s = Snapshot([[0.0, 0.0]], ids=[2**62])
    write_snapshot(s, tmp_path / "h.npz")  # binary formats keep int64 ids exactly
    assert read_snapshot(tmp_path / "h.npz").ids.tolist() == [2**62]
