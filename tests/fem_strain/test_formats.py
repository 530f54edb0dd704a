"""Column names people actually have, whitespace tables (Yade/PFC style) and (extended) XYZ from OVITO/ASE."""
import numpy as np
import pytest

from fem_strain import InputError, ReadError, Snapshot, compute_strain, read_snapshot, write_snapshot


def _cloud(n=30, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 1, (n, 2)), rng.uniform(0.01, 0.02, n)


def _rows(*cols):
    return "".join(" ".join(repr(float(v)) if isinstance(v, float) else str(v) for v in row) + "\n"
                   for row in zip(*cols))


def test_csv_ID_X_Y_RAD_reads_the_radius(tmp_path):
    X, r = _cloud()
    ids = np.arange(10, 40)
    p = tmp_path / "pfc.csv"
    p.write_text("ID,X,Y,RAD\n" + _rows(ids, X[:, 0].tolist(), X[:, 1].tolist(), r.tolist()).replace(" ", ","))
    s = read_snapshot(p)
    np.testing.assert_array_equal(s.radius, r)  # RAD was silently an attribute before
    np.testing.assert_array_equal(s.ids, ids)
    np.testing.assert_array_equal(s.positions, X)
    assert s.attrs == {}
    # the radius drives the FEM mesh filter: the result is the one of a file that says "radius"
    q = tmp_path / "std.csv"
    write_snapshot(Snapshot(X, ids=ids, radius=r), q)
    cur = Snapshot(X * 1.02, ids=ids, radius=r)
    a = compute_strain(s, cur, fields=("E11",), warn=False)
    b = compute_strain(read_snapshot(q), cur, fields=("E11",), warn=False)
    np.testing.assert_array_equal(a["E11"], b["E11"])


def test_csv_aliases_diameter_and_velocities(tmp_path):
    X, r = _cloud(5)
    p = tmp_path / "a.csv"
    p.write_text("Id,pos_x,POS_Y,diam,vel_x,vel_y,Colour\n"
                 + _rows(range(5), X[:, 0].tolist(), X[:, 1].tolist(), (2 * r).tolist(), [0.5] * 5, [-1.0] * 5,
                         [3] * 5).replace(" ", ","))
    s = read_snapshot(p)
    np.testing.assert_array_equal(s.positions, X)
    np.testing.assert_allclose(s.radius, r, rtol=1e-15)
    assert s.attrs["vx"].tolist() == [0.5] * 5 and s.attrs["vy"].tolist() == [-1.0] * 5
    assert s.attrs["colour"].tolist() == [3] * 5


def test_explicit_columns_mapping(tmp_path):
    X, r = _cloud(4)
    p = tmp_path / "m.csv"
    p.write_text("east,north,size,particle\n"
                 + _rows(X[:, 0].tolist(), X[:, 1].tolist(), r.tolist(), [7, 8, 9, 10]).replace(" ", ","))
    with pytest.raises(ReadError, match=r"line 1: header row must name columns 'x' and 'y'.*columns="):
        read_snapshot(p)
    for columns in ({"x": "east", "y": "North", "radius": "size", "id": "particle"},
                    "x=east, y=north, radius=SIZE, id=particle"):
        s = read_snapshot(p, columns=columns)
        np.testing.assert_array_equal(s.positions, X)
        np.testing.assert_array_equal(s.radius, r)
        assert s.ids.tolist() == [7, 8, 9, 10]
    with pytest.raises(InputError, match=r"unknown role\(s\) 'xx'; valid roles: id, x, y, z, radius"):
        read_snapshot(p, columns={"xx": "east"})
    with pytest.raises(InputError, match=r"no such column; available columns: east, north, size, particle"):
        read_snapshot(p, columns={"x": "pos_x", "y": "north"})
    with pytest.raises(InputError, match="role=column"):
        read_snapshot(p, columns="x:east")
    with pytest.raises(InputError, match="columns= applies to text tables"):
        write_snapshot(Snapshot(X), tmp_path / "a.npz")
        read_snapshot(tmp_path / "a.npz", columns={"x": "x"})


def test_lammps_dump_columns_mapping(tmp_path):
    p = tmp_path / "c.dump"
    p.write_text("ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\n3\nITEM: ATOMS id c_p[1] c_p[2] c_r\n"
                 "1 0.0 0.0 0.1\n2 1.0 0.0 0.1\n3 0.0 1.0 0.2\n")
    with pytest.raises(ReadError, match="no position columns"):
        read_snapshot(p)
    s = read_snapshot(p, columns={"x": "c_p[1]", "y": "c_p[2]", "radius": "c_r"})
    assert s.positions.tolist() == [[0, 0], [1, 0], [0, 1]] and s.radius.tolist() == [0.1, 0.1, 0.2]


# ---------------------------------------------------------------- whitespace tables
def test_yade_export_text_format(tmp_path):
    # yade.export.text(): '#format x_y_z_r' then 'x y z r' per sphere (Yade's documented layout)
    X, r = _cloud(6)
    p = tmp_path / "spheres.txt"
    p.write_text("#format x_y_z_r\n" + _rows(X[:, 0].tolist(), X[:, 1].tolist(), [0.0] * 6, r.tolist()))
    s = read_snapshot(p)
    np.testing.assert_array_equal(s.positions, X)
    np.testing.assert_array_equal(s.radius, r)
    assert s.ids.tolist() == list(range(6))


@pytest.mark.parametrize("header", ["# ID X Y RAD", "; id x y rad", "ID\tX\tY\tRAD", "%  id  x  y  r"])
def test_table_header_lines(tmp_path, header):
    X, r = _cloud(5)
    p = tmp_path / "pfc.dat"
    body = _rows(range(1, 6), X[:, 0].tolist(), X[:, 1].tolist(), r.tolist()).replace(" ", "\t")
    p.write_text("; exported by a FISH function\n; units: m\n" + header + "\n" + body[:60] + "\n# mid\n"
                 + body[60:] + "\n\n")
    s = read_snapshot(p)
    assert s.ids.tolist() == [1, 2, 3, 4, 5]
    np.testing.assert_array_equal(s.positions, X)
    np.testing.assert_array_equal(s.radius, r)


def test_table_errors_and_round_trip(tmp_path):
    p = tmp_path / "t.table"
    p.write_text("1 2 3\n4 5 6\n")
    with pytest.raises(ReadError, match=r"t\.table, line 1: no header line naming the 3 columns"):
        read_snapshot(p)
    p.write_text("# x y\n1 2 3\n")
    with pytest.raises(ReadError, match=r"line 2: no header line naming the 3 columns .*line 1 has 2 words"):
        read_snapshot(p)
    p.write_text("x y id\n1 2 3\n4 oops 5\n")
    with pytest.raises(ReadError, match=r"line 3: column 2: expected a number, got 'oops'"):
        read_snapshot(p)
    X, r = _cloud(7)
    s = Snapshot(X, ids=np.arange(7) * 3, radius=r, attrs={"layer": np.arange(7)}, step=5, time=0.25,
                 box=[[0, 1], [0, 1]], periodic=(True, False))
    write_snapshot(s, tmp_path / "rt.txt.gz")
    t = read_snapshot(tmp_path / "rt.txt.gz")
    np.testing.assert_array_equal(t.positions, s.positions)
    np.testing.assert_array_equal(t.radius, s.radius)
    np.testing.assert_array_equal(t.ids, s.ids)
    assert t.attrs["layer"].tolist() == list(range(7)) and t.step == 5 and t.time == 0.25
    assert t.periodic == (True, False)


# ---------------------------------------------------------------- XYZ
def _ovito():
    return pytest.importorskip("ovito.io")


def test_ovito_written_extended_xyz(tmp_path):
    oio = _ovito()
    X, r = _cloud(20, seed=2)
    s = Snapshot(X, ids=np.arange(1, 21) * 2, radius=r, box=[[-0.1, 1.1], [-0.2, 1.2]], periodic=(True, True),
                 attrs={"type": np.arange(20) % 2 + 1, "vx": np.linspace(0, 1, 20)})
    write_snapshot(s, tmp_path / "ours.dump")
    out = tmp_path / "ovito.xyz"
    oio.export_file(oio.import_file(str(tmp_path / "ours.dump")), str(out), "xyz",
                    columns=["Particle Identifier", "Particle Type", "Position.X", "Position.Y", "Position.Z",
                             "Radius", "Velocity.X"])
    head = out.read_text().splitlines()[1]
    assert "Properties=" in head and "Lattice=" in head and 'pbc="T T T"' in head
    t = read_snapshot(out)
    np.testing.assert_array_equal(t.ids, s.ids)
    np.testing.assert_allclose(t.positions, s.positions, rtol=0, atol=1e-9)  # OVITO writes 10 digits
    np.testing.assert_allclose(t.radius, s.radius, rtol=1e-6)
    np.testing.assert_array_equal(t.attrs["type"], s.attrs["type"])
    np.testing.assert_allclose(t.attrs["vx"], s.attrs["vx"], atol=1e-9)
    np.testing.assert_allclose(t.box, s.box, atol=1e-9)
    assert t.periodic == (True, True) and t.tilt == 0.0


def test_ase_style_extxyz_with_species_names_and_pbc(tmp_path):
    # the extended XYZ layout as ASE documents it: species names, pos, a Lattice and pbc
    p = tmp_path / "ase.extxyz"
    frame = ('4\nLattice="2.0 0.0 0.0 0.5 3.0 0.0 0.0 0.0 1.0" Properties=species:S:1:pos:R:3:velo:R:3 '
             'pbc="T T F" Time=1.5\n'
             "Si 0.1 0.2 0.0 1 0 0\nO 1.1 0.2 0.0 0 1 0\nSi 0.6 2.2 0.0 0 0 0\nO 1.5 1.5 0.0 0 0 0\n")
    p.write_text(frame + frame.replace("Time=1.5", "Time=2.5").replace("0.1 0.2", "0.15 0.2"))
    s = read_snapshot(p)
    assert s.periodic == (True, True) and s.tilt == 0.5 and s.time == 1.5
    np.testing.assert_array_equal(s.box, [[0, 2], [0, 3]])
    assert s.attrs["type"].tolist() == [1, 2, 1, 2] and s.attrs["vx"].tolist() == [1, 0, 0, 0]
    last = read_snapshot(p, frame=-1)
    assert last.time == 2.5 and last.positions[0].tolist() == [0.15, 0.2]
    with pytest.raises(ReadError, match=r"frame 2 requested, but the file holds 2 frame"):
        read_snapshot(p, frame=2)
    # plain XYZ: species x y z
    q = tmp_path / "plain.xyz"
    q.write_text("2\nmade by hand\nC 0 0 0\nC 1 0 0\n")
    assert read_snapshot(q).positions.tolist() == [[0, 0], [1, 0]]
    q.write_text("2\nx\nC 0 0\nC 1 0 0\n")
    with pytest.raises(ReadError, match=r"line 3: expected 4 columns"):
        read_snapshot(q)


def test_xyz_round_trip_and_ovito_reads_ours(tmp_path):
    X, r = _cloud(9)
    s = Snapshot(X, ids=np.arange(9) + 100, radius=r, attrs={"layer": np.arange(9) % 3}, step=7,
                 box=[[0, 1], [0, 1]], periodic=(True, False), tilt=0.1)
    write_snapshot(s, tmp_path / "ours.xyz")
    t = read_snapshot(tmp_path / "ours.xyz")
    np.testing.assert_array_equal(t.positions, s.positions)
    np.testing.assert_array_equal(t.ids, s.ids)
    np.testing.assert_array_equal(t.radius, s.radius)
    assert t.periodic == (True, False) and t.tilt == 0.1 and t.step == 7
    np.testing.assert_array_equal(t.attrs["layer"], s.attrs["layer"])
    oio = _ovito()
    data = oio.import_file(str(tmp_path / "ours.xyz")).compute()
    np.testing.assert_array_equal(np.asarray(data.particles.identifiers), s.ids)
    np.testing.assert_allclose(np.asarray(data.particles.positions)[:, :2], s.positions, rtol=1e-15)
    assert tuple(data.cell.pbc) == (True, False, False)


# ---------------------------------------------------------------- CLI and service
def _pfc_pair(tmp_path):
    X, r = _cloud(60, seed=4)
    A = np.array([[1.05, 0.02], [0.0, 0.98]])
    paths = []
    for name, P in (("ref.csv", X), ("cur.csv", X @ A.T)):
        p = tmp_path / name
        p.write_text("ID,EAST,NORTH,SIZE\n" + _rows(range(60), P[:, 0].tolist(), P[:, 1].tolist(),
                                                     r.tolist()).replace(" ", ","))
        paths.append(p)
    return paths, 0.5 * (A.T @ A - np.eye(2))


def test_cli_columns(tmp_path, capsys):
    from fem_strain.cli import main

    (ref, cur), E = _pfc_pair(tmp_path)
    assert main(["analyze", str(ref), str(cur)]) == 2
    assert "header row must name columns 'x' and 'y'" in capsys.readouterr().err
    out = tmp_path / "r.npz"
    assert main(["analyze", str(ref), str(cur), "--method", "lsq", "--fields", "E11",
                 "--columns", "x=EAST,y=NORTH,radius=SIZE", "--out", str(out)]) == 0
    z = np.load(out)
    np.testing.assert_allclose(z["E11"][np.isfinite(z["E11"])], E[0, 0], atol=1e-12)
    assert main(["analyze", str(ref), str(cur), "--columns", "x=EAST,bogus=NORTH"]) == 2
    assert "unknown role(s) 'bogus'" in capsys.readouterr().err


def test_service_columns_field(tmp_path):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.config import Settings

    (ref, cur), E = _pfc_pair(tmp_path)
    files = {"reference": ("ref.csv", ref.read_bytes()), "current": ("cur.csv", cur.read_bytes())}
    with TestClient(create_app(Settings(max_jobs=1)), raise_server_exceptions=False) as c:
        r = c.post("/v1/strain", files=files, data={"method": "lsq", "fields": "E11"})
        assert r.status_code == 422 and "header row must name columns" in r.json()["error"]["message"]
        r = c.post("/v1/strain", files=files,
                   data={"method": "lsq", "fields": "E11", "columns": "x=EAST,y=NORTH,radius=SIZE", "output": "npz"})
        assert r.status_code == 200, r.text
        import io

        z = np.load(io.BytesIO(r.content))
        np.testing.assert_allclose(z["E11"][np.isfinite(z["E11"])], E[0, 0], atol=1e-12)
        r = c.post("/v1/strain", files=files, data={"columns": "x=EAST,nope=1"})
        err = r.json()["error"]
        assert r.status_code == 422 and err["code"] == "invalid_input" and "unknown role(s) 'nope'" in err["message"]
