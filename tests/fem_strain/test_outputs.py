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


def test_csv_reads_back_to_the_bit(tmp_path, translated):
    """Every column of the CSV reads back to the same float64 / int64 (the shortest round-trip
    text of each float; integers exact, also past 2**53), in all three ways of writing it."""
    import io

    r, _ = translated
    arrays = r.point_arrays()
    path_text = r.to_csv(tmp_path / "r.csv").read_bytes()
    text = io.StringIO()
    r.to_csv(text)
    assert path_text == r.to_bytes("csv") == text.getvalue().encode("ascii")
    header, *rows = path_text.decode("ascii").splitlines()
    assert header.split(",") == list(arrays) and len(rows) == r.n_particles
    table = [row.split(",") for row in rows]
    for k, (name, a) in enumerate(arrays.items()):
        col = [row[k] for row in table]
        if a.dtype.kind in "biu":
            assert [int(v) for v in col] == a.astype(np.int64).tolist(), name
        else:
            back = np.array([float(v) for v in col])
            assert np.array_equal(back.view(np.int64), a.astype(np.float64).view(np.int64)), name


def test_text_rows_round_trip_every_float_and_integer():
    from fem_strain.io._text import format_rows

    rng = np.random.default_rng(7)
    bits = rng.integers(0, 2**63, 5000, dtype=np.uint64) | (rng.integers(0, 2, 5000, dtype=np.uint64) << 63)
    f = bits.view(np.float64).copy()
    f[:12] = [0.0, -0.0, 5e-324, 1.7976931348623157e308, -2.2250738585072014e-308, 1e-7, 1e16, 0.1,
              np.nan, np.inf, -np.inf, 1 / 3]  # the non-finite ones as repr writes them: nan, inf, -inf
    ids = rng.integers(-2**63, 2**63 - 1, 5000, dtype=np.int64)
    g = rng.random(5000)
    flags = rng.random(5000) > 0.5
    for cols in ([ids, f, flags.astype(np.int8), g], [f], [ids], [g, ids, flags]):
        for sep in (",", " "):
            lines = format_rows(cols, sep).decode("ascii").split("\n")
            assert lines[-1] == "" and len(lines) == 5001
            table = [line.split(sep) for line in lines[:-1]]
            for k, c in enumerate(cols):
                col = [row[k] for row in table]
                if c.dtype.kind in "biu":
                    assert [int(v) for v in col] == c.astype(np.int64).tolist()
                else:
                    back = np.array([float(v) for v in col])
                    same = back.view(np.int64) == c.view(np.int64)
                    assert (same | (np.isnan(back) & np.isnan(c))).all()
                    assert {col[8], col[9], col[10]} == {"nan", "inf", "-inf"} or c is not f
    assert format_rows([np.zeros(0), np.zeros(0, np.int64)], ",") == b""
    assert format_rows([np.array([2.5]), np.array([3])], " ") == b"2.5 3\n"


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


# ---- maps ----------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sheared():
    """Simple shear gamma = 0.2 plus a few particles pushed far out, so the automatic scale clips."""
    L = make_layout("packing", 1500, seed=5)
    X = L.positions
    x = X + np.column_stack([0.2 * X[:, 1], np.zeros(len(X))])
    x[:5] += 0.02  # outliers
    # recovery="ppr": its quadratic fit smears the outliers over two rings; the adaptive default
    # gives their own particles the (more extreme, two-sided) area average
    return compute_strain(Snapshot(X, radius=L.radius), Snapshot(x, radius=L.radius),
                          fields=("E12", "J", "distortion", "shear_max", "E"), recovery="ppr", warn=False)


def test_color_scale_percentiles_symmetry_and_extend(sheared):
    from fem_strain.plot import color_scale

    v = sheared["E12"][sheared.valid]
    s = color_scale(sheared, "E12")
    lo, hi = np.percentile(v, [1, 99])
    assert s.vmax == pytest.approx(max(abs(lo), abs(hi))) and s.vmin == -s.vmax
    assert "1st-99th percentile" in s.label and s.extend in ("min", "max", "both")
    s95 = color_scale(sheared, "E12", percentile=95)
    assert "5th-95th percentile" in s95.label and s95.vmax <= s.vmax
    # J is centred on 1; magnitudes are anchored at their natural zero
    sj = color_scale(sheared, "J")
    assert sj.vmin + sj.vmax == pytest.approx(2.0)
    sd = color_scale(sheared, "distortion")
    assert sd.vmax == 0.0 and sd.extend in ("neither", "min") and sd.cmap == "viridis"
    assert color_scale(sheared, "shear_max").vmin == 0.0
    # explicit limits: fixed, and the arrows say which end clips
    f = color_scale(sheared, "E12", vmin=-1.0, vmax=1.0)
    assert (f.vmin, f.vmax, f.extend) == (-1.0, 1.0, "neither") and "fixed" in f.label
    g = color_scale(sheared, "E12", vmax=0.05)  # one bound of a signed field is mirrored
    assert (g.vmin, g.vmax) == (-0.05, 0.05) and g.extend == "max"


def test_shared_scale_over_two_stages(sheared):
    from matplotlib.figure import Figure

    from fem_strain.plot import color_scale, draw_field

    X = sheared.reference_positions
    half = compute_strain(X, X + np.column_stack([0.1 * X[:, 1], np.zeros(len(X))]), fields=("E12",), warn=False)
    both = color_scale([half, sheared], "E12")
    v = np.concatenate([half["E12"], sheared["E12"][sheared.valid]])
    assert both.vmax == pytest.approx(np.max(np.abs(np.percentile(v, [1, 99]))))
    assert "2 maps" in both.label
    limits = []
    for r in (half, sheared):
        fig = Figure()
        art = draw_field(fig.add_subplot(), r, "E12", scale=both)
        limits.append((art.norm.vmin, art.norm.vmax))
        cbar = fig.axes[-1]
        assert cbar.get_ylabel().replace("\n(", " (") == both.label
    assert limits[0] == limits[1] == (both.vmin, both.vmax)


def test_plot_several_fields_and_options(tmp_path, sheared):
    import matplotlib.image

    from fem_strain.plot import plot_field, plot_fields

    p = plot_fields(sheared, ("E12", "J", "distortion"), tmp_path / "m.png", vmin={"E12": -0.3},
                    vmax={"E12": 0.3}, cmap={"J": "coolwarm"}, configuration="reference")
    img = matplotlib.image.imread(p)
    assert img.shape[0] > 300 and img.shape[1] > 600
    one = plot_field(sheared, "E12", tmp_path / "one.png", vmin=-0.2, vmax=0.2, cmap="PuOr")
    assert matplotlib.image.imread(one).shape[1] > 300
    with pytest.raises(fem_strain.InputError, match="did you mean 'RdBu'"):
        plot_field(sheared, "E12", tmp_path / "x.png", cmap="rdbu")
    with pytest.raises(fem_strain.InputError, match="vmin must be below vmax"):
        plot_field(sheared, "E12", tmp_path / "x.png", vmin=1.0, vmax=0.0)
    with pytest.raises(fem_strain.InputError, match="tensor"):
        plot_field(sheared, "E", tmp_path / "x.png")
    with pytest.raises(fem_strain.InputError, match="not computed.*did you mean 'E12'"):
        plot_field(sheared, "e12", tmp_path / "x.png")
    with pytest.raises(fem_strain.InputError, match="not plotted: E11"):
        plot_fields(sheared, ("E12",), tmp_path / "x.png", vmin={"E11": 0.0})
    assert not (tmp_path / "x.png").exists()


def test_render_frame_has_a_fixed_size(sheared):
    from fem_strain.plot import color_scale, common_extent, render_frame

    X = sheared.reference_positions
    frames = [sheared, compute_strain(X, X * 1.05, fields=("E12",), warn=False)]
    scale = color_scale(frames, "E12")
    extent = common_extent(frames)
    a, b = (render_frame(r, "E12", scale=scale, extent=extent, figsize=(6, 4), dpi=50) for r in frames)
    assert a.shape == b.shape == (200, 300, 3) and a.dtype == np.uint8
    assert np.abs(a.astype(int) - b).sum() > 0


# ---- the analyze command -------------------------------------------------------------------------------------

def _analyze(*argv):
    from fem_strain.cli import main

    return main(["analyze", *map(str, argv)])


@pytest.mark.parametrize("argv, words", [
    (("--out", "strain.xlsx"), ["--out must end in one of .vtu, .npz, .csv", "strain.xlsx"]),
    (("--out", "no/such/folder/s.vtu"), ["folder", "does not exist"]),
    (("--plot", "map.jpg"), ["--plot must end in one of .png"]),
    (("--plot-fields", "E12"), ["--plot-fields only apply to a map: add --plot"]),
    (("--plot-field", "J", "--vmin", "0"), ["--plot-field, --vmin only apply to a map"]),
    (("--fields", "E13,Jj,shearmax"), ["unknown fields 'E13' (did you mean", "'Jj' (did you mean 'J'?)",
                                       "'shearmax' (did you mean 'shear_max'?)"]),
    (("--plot", "m.png", "--plot-fields", "E12,F"), ["cannot map tensor field(s) F"]),
    (("--plot", "m.png", "--cmap", "virdis"), ["unknown colour map 'virdis' (did you mean 'viridis'"]),
    (("--plot", "m.png", "--vmin", "1", "--vmax", "-1"), ["vmin must be below vmax"]),
])
def test_analyze_refuses_bad_flags_before_reading_anything(tmp_path, capsys, monkeypatch, argv, words):
    monkeypatch.chdir(tmp_path)
    # the input files do not exist: a check that ran after reading would report them instead
    assert _analyze("missing_ref.dump", "missing_cur.dump", *argv) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, (w, err)
    assert "missing_ref" not in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_analyze_counts_plot_fields_and_configuration(tmp_path, capsys):
    g = np.arange(10.0)
    X = np.column_stack([np.tile(g, 10), np.repeat(g, 10)]) + 0.01 * np.random.default_rng(1).normal(size=(100, 2))
    X = np.vstack([X, [[40.0, 40.0]]])  # in no triangle
    x = X + np.column_stack([0.1 * X[:, 1], np.zeros(len(X))])
    x[44] += [1.7, 0.0]  # folds the triangles around it
    fem_strain.write_snapshot(Snapshot(X, attrs={"layer": np.arange(101) % 3}), tmp_path / "ref.dump")
    fem_strain.write_snapshot(Snapshot(x, attrs={"layer": np.arange(101) % 3}), tmp_path / "cur.dump")
    r = compute_strain(Snapshot(X), Snapshot(x), fields=("J",), warn=False)
    n_inv = int(r.flags["inverted"].sum())
    assert n_inv > 0
    assert _analyze(tmp_path / "ref.dump", tmp_path / "cur.dump", "--fields", "E12", "--out", tmp_path / "s.vtu",
                    "--plot", tmp_path / "m.png", "--plot-fields", "E12,J,distortion", "--vmin", "-0.5",
                    "--vmax", "0.5", "--cmap", "PuOr", "--configuration", "reference") == 0
    cap = capsys.readouterr()
    head = cap.out.splitlines()[0]
    # one consistent account: 100 with values, 1 without, the inverted ones kept and flagged
    assert f"valid (with values) 100 of 101; flagged {1 + n_inv}: no_element 1 (NaN), inverted {n_inv} " \
           "(values kept)" in head, head
    assert f"touching {n_inv} particle(s)" in cap.err
    m = meshio.read(tmp_path / "s.vtu")
    np.testing.assert_allclose(m.points[:, :2], r.reference_positions)  # --configuration reaches the VTU
    assert {"E12", "J", "distortion", "layer"} <= set(m.point_data)  # mapped fields were computed too
    assert (tmp_path / "m.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "E12, J, distortion on the reference configuration" in cap.out
    # particle attributes can be mapped too; a name that is neither is refused before computing
    assert _analyze(tmp_path / "ref.dump", tmp_path / "cur.dump", "--plot", tmp_path / "l.png",
                    "--plot-fields", "E12,layer") == 0
    assert (tmp_path / "l.png").exists()
    assert _analyze(tmp_path / "ref.dump", tmp_path / "cur.dump", "--plot", tmp_path / "x.png",
                    "--plot-fields", "E12,vonmises,layr") == 2
    err = capsys.readouterr().err
    assert "'vonmises' (did you mean 'von_mises'?)" in err and "'layr' (did you mean 'layer'?)" in err
    assert "attributes in these files: type, layer\n" in err and not (tmp_path / "x.png").exists()


def test_periodic_box_outputs_hold_only_the_real_particles(tmp_path):
    """Ghost particles across a periodic seam never reach the attributes, radius or any writer."""
    g = np.arange(20.0) + 0.5
    X = np.column_stack([np.tile(g, 10), np.repeat(g[:10], 20)]) * 1e-3
    n = len(X)
    box = [[0.0, 0.02], [0.0, 0.01]]
    layer = np.arange(n) % 5
    ref = Snapshot(X, radius=np.full(n, 4e-4), attrs={"layer": layer}, box=box, periodic=(True, False))
    x = X + [3e-4, 0.0]
    wrapped = x.copy()
    wrapped[:, 0] %= 0.02  # wrapped into the box across the seam, as LAMMPS writes it
    cur = Snapshot(wrapped, radius=np.full(n, 4e-4), attrs={"layer": layer}, box=box, periodic=(True, False))
    r = compute_strain(ref, cur, fields=("E11", "J"), warn=False)
    assert r.n_particles == n and r.radius.shape == (n,) and r.attrs["layer"].shape == (n,)
    np.testing.assert_allclose(r.displacement, np.broadcast_to([3e-4, 0.0], (n, 2)), atol=1e-15)
    arrays = r.point_arrays()
    assert {a.shape[0] for a in arrays.values()} == {n}
    z = np.load(r.to_npz(tmp_path / "p.npz"))
    np.testing.assert_array_equal(z["layer"], layer)


def test_wide_domain_gets_horizontal_colour_bars_with_the_label():
    from matplotlib.figure import Figure

    from fem_strain.plot import color_scale, draw_field

    L = make_layout("jittered", 400, seed=3)
    X = L.positions * [1.0, 0.1]  # a sandbox-like strip, 10:1
    r = compute_strain(X, X + np.column_stack([0.05 * X[:, 1], np.zeros(len(X))]), fields=("E12",), warn=False)
    fig = Figure()
    draw_field(fig.add_subplot(), r, "E12")
    bar = fig.axes[-1]
    assert bar.get_xlabel() == color_scale(r, "E12").label and bar.get_ylabel() == ""


@pytest.mark.parametrize("method", ["lsq", "fd"])
def test_every_method_flags_inverted_particles_and_keeps_their_values(method):
    g = np.arange(12.0)
    X = np.column_stack([np.tile(g, 12), np.repeat(g, 12)]) + 0.01 * np.random.default_rng(2).normal(size=(144, 2))
    x = X.copy()
    centre = np.array([5.5, 5.5])
    near = np.linalg.norm(X - centre, axis=1) < 2.5
    x[near] = centre - (X[near] - centre)  # a point reflection of a patch: det F = +1 there...
    x[near, 0] = 2 * centre[0] - x[near, 0]  # ...then a mirror: det F = -1, a fold
    r = compute_strain(X, x, method=method, fields=("J",), warn=False)
    inv = r.flags["inverted"]
    assert inv.any()
    np.testing.assert_array_equal(inv, r.valid & (r["J"] <= 0))
    assert np.isfinite(r["J"][inv]).all() and "inverted" in r.flag_counts()["kept_flags"]
    assert any("inverted" in w for w in r.warnings)
    clean = compute_strain(X, X * 1.1, method=method, fields=("J",), warn=False)
    assert not clean.flags["inverted"].any() and not clean.warnings


def test_vtu_and_csv_writers_give_the_same_bytes_to_every_kind_of_destination(tmp_path):
    # a path, a text stream, a binary stream (written in pieces) and to_bytes: one document, readable by
    # meshio with the values to the bit; 9,000 particles span three CSV pieces of 4096 rows
    import io

    from fem_strain.io._text import ROWS_PER_PIECE

    L = make_layout("jittered", 9000, seed=3)
    res = compute_strain(Snapshot(L.positions), Snapshot(L.positions @ np.array([[1.1, 0.2], [0.0, 0.95]]).T),
                         fields="E12,J", warn=False)
    assert res.n_particles > 2 * ROWS_PER_PIECE

    class Pieces(io.RawIOBase):
        def __init__(self):
            self.pieces = []

        def writable(self):
            return True

        def write(self, b):
            self.pieces.append(bytes(b))
            return len(b)

    for fmt, write in (("vtu", lambda dest: res.to_vtu(dest, element=True)), ("csv", res.to_csv)):
        whole = res.to_bytes(fmt)
        write(tmp_path / f"r.{fmt}")
        text, binary = io.StringIO(), Pieces()
        write(text)
        write(binary)
        assert (tmp_path / f"r.{fmt}").read_bytes() == whole == text.getvalue().encode("ascii") == b"".join(binary.pieces)
        assert len(binary.pieces) > 3  # handed over in pieces, not as one joined buffer
    m = meshio.read(tmp_path / "r.vtu")
    assert np.array_equal(m.point_data["J"], res["J"]) and np.array_equal(m.cells_dict["triangle"], res.mesh.triangles)
