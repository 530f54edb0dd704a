"""Whole runs: analyze_series, reference modes, accumulation, outputs, resume, Dask, strain rate, CLI."""
import os
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import fem_strain
from fem_strain import (
    InputError,
    Snapshot,
    analyze_series,
    compute_strain,
    compute_strain_rate,
)
from fem_strain.io import lammps_dump, read_snapshot, write_snapshot

N = 1500


def _layout(n=N, seed=0):
    rng = np.random.default_rng(seed)
    # jittered grid: every particle in a triangle, spacing known
    m = int(np.ceil(np.sqrt(n * 2)))
    g = np.stack(np.meshgrid(np.arange(m), np.arange(m // 2)), -1).reshape(-1, 2)[:n].astype(float)
    h = 1.0 / m
    X = (g + rng.uniform(-0.25, 0.25, g.shape)) * h
    return X, np.full(len(X), 0.45 * h)


def _affine(t):
    return np.array([[1 + 0.08 * t, 0.15 * t], [0.03 * t, 1 - 0.04 * t]])


def _frames(maps, X, r, seed=1, velocities=False):
    """Snapshots of positions maps[i](X), particle order shuffled differently in every frame."""
    rng = np.random.default_rng(seed)
    out = []
    for i, phi in enumerate(maps):
        x = phi(X)
        p = rng.permutation(len(X))
        attrs = {"layer": (np.arange(len(X)) % 3)[p]}
        if velocities:
            attrs.update(vx=x[p, 0] * 0.1, vy=-x[p, 1] * 0.2)
        out.append(Snapshot(x[p], ids=np.arange(len(X))[p] + 10, radius=r[p], attrs=attrs, step=1000 * i,
                            time=0.5 * i))
    return out


def _affine_frames(k=5, **kw):
    X, r = _layout()
    return _frames([lambda X, t=t: X @ _affine(t).T for t in range(k)], X, r, **kw)


def _write_run(folder, snaps):
    folder.mkdir(parents=True, exist_ok=True)
    write_snapshot(snaps[0], folder / "reference.dump")
    for i, s in enumerate(snaps[1:], start=1):
        write_snapshot(s, folder / f"snapshot_{i:04d}.dump")
    return folder


def test_first_equals_pairwise_compute_strain(tmp_path):
    snaps = _affine_frames()
    run = _write_run(tmp_path / "run", snaps)
    series = analyze_series(run, reference="first", fields=("F", "E12", "J"))
    assert series.names == ["reference"] + [f"snapshot_{i:04d}" for i in range(1, 5)]
    ref = read_snapshot(run / "reference.dump")
    for (name, res), path in zip(series, ["reference.dump"] + [f"snapshot_{i:04d}.dump" for i in range(1, 5)]):
        want = compute_strain(ref, read_snapshot(run / path), fields=("F", "E12", "J"), warn=False)
        assert np.array_equal(res.ids, want.ids)
        for f in ("F", "E12", "J"):
            assert np.array_equal(res[f], want[f], equal_nan=True)
    assert np.allclose(series["reference"]["E12"][series["reference"].valid], 0.0, atol=1e-15)


@pytest.mark.parametrize("reference, k", [("previous", 1), (2, 2)])
def test_previous_and_k_are_the_closed_form_increments(reference, k):
    snaps = _affine_frames(6)
    series = analyze_series(snaps, reference=reference, fields=("F",))
    assert series.names == [f"frame_{i:04d}" for i in range(k, 6)]
    for name, res in series:
        i = int(name[-4:])
        want = _affine(i) @ np.linalg.inv(_affine(i - k))  # F(t_i) F(t_{i-k})^-1
        got = res["F"][res.valid]
        assert res.valid.mean() > 0.98
        assert np.abs(got - want).max() < 1e-12


def _wavy(t):
    """Smooth nonlinear map with a closed-form gradient."""
    a = 0.05 * t

    def phi(X):
        x, y = X[:, 0], X[:, 1]
        return np.column_stack([x + a * np.sin(3 * y) + 0.1 * a * x * x, y + a * 0.5 * np.sin(2 * x)])

    def grad(X):
        x, y = X[:, 0], X[:, 1]
        F = np.empty((len(X), 2, 2))
        F[:, 0, 0] = 1 + 0.2 * a * x
        F[:, 0, 1] = 3 * a * np.cos(3 * y)
        F[:, 1, 0] = a * np.cos(2 * x)
        F[:, 1, 1] = 1
        return F
    return phi, grad


def test_accumulate_matches_closed_form_total_on_a_smooth_map():
    X, r = _layout(3000)
    maps = [_wavy(t) for t in range(8)]
    snaps = _frames([m[0] for m in maps], X, r)
    acc = analyze_series(snaps, reference="previous", accumulate=True, fields=("F", "J"))
    direct = analyze_series(snaps, reference="first", fields=("F",))
    order = np.argsort(np.arange(len(X)) + 10)
    for name, res in acc:
        i = int(name[-4:])
        want = maps[i][1](X[order])[np.searchsorted(np.arange(len(X)) + 10, res.ids)]
        ok = res.valid
        err = np.abs(res["F"][ok] - want[ok]).max(axis=(1, 2))
        d = direct[name]
        err_direct = np.abs(d["F"][d.valid] - maps[i][1](X)[d.ids[d.valid] - 10]).max(axis=(1, 2))
        # discretisation error of the same order as the direct total (increments add a little each)
        assert np.sqrt(np.mean(err**2)) <= 3 * np.sqrt(np.mean(err_direct**2)) + 1e-12
        assert np.median(err) < 2e-3
    assert acc.names[0] == "frame_0000" and np.allclose(acc["frame_0000"]["F"], np.eye(2))


def test_accumulate_stays_valid_where_the_direct_total_inverts():
    """A narrow shear band offset by many spacings: the frame-0 mesh tangles, the increments do not."""
    X, r = _layout(3000)
    h = 2 * r[0] / 0.9
    y0 = 0.5 * X[:, 1].max()

    def shear(t):
        return lambda P: np.column_stack([P[:, 0] + 1.0 * t * h * np.tanh((P[:, 1] - y0) / h), P[:, 1]])

    snaps = _frames([shear(t) for t in range(13)], X, r)
    direct = compute_strain(snaps[0], snaps[-1], fields=("J",), warn=False)
    assert direct.flags["inverted"].sum() > 0
    acc = analyze_series(snaps, reference="previous", accumulate=True, fields=("F", "J", "E12"))
    last = acc[acc.names[-1]]
    assert last.flags["inverted"].sum() == 0
    assert np.isfinite(last["J"][last.valid]).all() and (last["J"][last.valid] > 0).all()
    # the map preserves area: the accumulated J stays near 1 away from the band
    far = np.abs(last.reference_positions[:, 1] - y0) > 4 * h
    assert np.abs(last["J"][last.valid & far] - 1).max() < 0.05


def test_corrupt_frame_is_reported_and_the_rest_written(tmp_path):
    snaps = _affine_frames()
    run = _write_run(tmp_path / "run", snaps)
    bad = run / "snapshot_0002.dump"
    text = bad.read_text().splitlines()
    bad.write_text("\n".join(text[:-40]) + "\n")  # truncated mid-frame
    series = analyze_series(run, reference="first", out=tmp_path / "out", format="npz", fields="E12,J")
    assert list(series.failed) == ["snapshot_0002"]
    assert "truncated" in series.failed["snapshot_0002"] and "snapshot_0002.dump" in series.failed["snapshot_0002"]
    files = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert files == ["reference.npz", "series.json", "snapshot_0001.npz", "snapshot_0003.npz", "snapshot_0004.npz",
                     "summary.csv"]
    rows = (tmp_path / "out" / "summary.csv").read_text().splitlines()
    assert len(rows) == 6 and "failed" in rows[3] and "E12_p99" in rows[0]


def test_failed_write_behind_fails_only_its_frame(tmp_path, monkeypatch):
    """Outputs are written while the next frame is computed: a write that fails is that frame's
    failure (in order, with its message, nothing left under its name), every other frame is written
    with the same values as a series written in line."""
    import fem_strain.series as series_mod

    snaps = _affine_frames()
    run = _write_run(tmp_path / "run", snaps)
    write = series_mod._write
    threads = set()

    def failing_write(result, path, fmt, element_fields=()):
        import threading

        threads.add(threading.current_thread().name)
        if path.name == "snapshot_0002.npz":
            raise OSError(28, "No space left on device")
        return write(result, path, fmt, element_fields)

    monkeypatch.setattr(series_mod, "_write", failing_write)
    series = analyze_series(run, reference="first", out=tmp_path / "out", fields="E12,J")
    assert all(t.startswith("fem-strain-write") for t in threads)  # the writes ran behind the computation
    assert list(series.failed) == ["snapshot_0002"] and "No space left" in series.failed["snapshot_0002"]
    assert [r["frame"] for r in series.summary] == ["reference"] + [f"snapshot_{i:04d}" for i in range(1, 5)]
    assert not (tmp_path / "out" / "snapshot_0002.npz").exists()
    monkeypatch.setattr(series_mod, "_write_behind", lambda *a: None)
    inline = analyze_series(run, reference="first", out=tmp_path / "inline", fields="E12,J")
    rows = {r["frame"]: r for r in series.summary}
    rows_inline = {r["frame"]: r for r in inline.summary}
    for name in ("reference", "snapshot_0001", "snapshot_0003", "snapshot_0004"):
        assert np.array_equal(series[name]["E12"], inline[name]["E12"], equal_nan=True)
        assert rows[name]["J_p99"] == rows_inline[name]["J_p99"] and rows[name]["status"] == "ok"


def _duplicate_first_id(path):
    """The first atom line of a dump gets the id of the second one (a file no Snapshot can hold)."""
    lines = path.read_text().splitlines()
    k = next(i for i, t in enumerate(lines) if t.startswith("ITEM: ATOMS")) + 1
    lines[k] = " ".join([lines[k + 1].split()[0]] + lines[k].split()[1:])
    path.write_text("\n".join(lines) + "\n")


def test_frames_read_ahead_pair_by_id_like_compute_strain(tmp_path, monkeypatch):
    """The next frame is read (and put in id order) on a thread of its own while one is computed:
    every frame still equals compute_strain of the two files as written (shuffled ids), a frame with a
    duplicated id or a missing particle fails with the reader's / the pairing's own message, and the
    series is the same array for array as one that reads every frame in line."""
    import threading

    import fem_strain.series as series_mod

    snaps = _affine_frames(6)
    snaps[3] = snaps[3].take(np.arange(1, snaps[3].n_particles))  # one particle missing
    run = _write_run(tmp_path / "run", snaps)
    _duplicate_first_id(run / "snapshot_0002.dump")
    threads = set()
    read = series_mod._ReadAhead._read

    def spy(self, idx):
        threads.add(threading.current_thread().name)
        return read(self, idx)

    monkeypatch.setattr(series_mod._ReadAhead, "_read", spy)
    fields = ("F", "E12", "J")
    series = analyze_series(run, reference="first", out=tmp_path / "out", fields=fields)
    assert any(t.startswith("fem-strain-read") for t in threads)
    assert list(series.failed) == ["snapshot_0002", "snapshot_0003"]
    assert "duplicated id" in series.failed["snapshot_0002"]
    assert "1 id(s) only in the reference" in series.failed["snapshot_0003"]
    ref = read_snapshot(run / "reference.dump")
    for name in ("reference", "snapshot_0001", "snapshot_0004", "snapshot_0005"):
        path = run / ("reference.dump" if name == "reference" else f"{name}.dump")
        want = compute_strain(ref, read_snapshot(path), fields=fields, warn=False)
        got = series[name]
        assert np.array_equal(got.ids, want.ids) and np.array_equal(got.current_positions, want.current_positions)
        for f in fields:
            assert np.array_equal(got[f], want[f], equal_nan=True)
    # the common subset on request, as compute_strain gives it
    common = analyze_series(run, reference="first", fields=fields, common_only=True)
    want = compute_strain(ref, read_snapshot(run / "snapshot_0003.dump"), fields=fields, common_only=True, warn=False)
    assert np.array_equal(common["snapshot_0003"].ids, want.ids) and want.ids.size == snaps[0].n_particles - 1
    assert np.array_equal(common["snapshot_0003"]["F"], want["F"], equal_nan=True)
    # read in line (no read-ahead): the same files, array for array
    previous = analyze_series(run, reference="previous", out=tmp_path / "ahead_previous", fields=fields)
    monkeypatch.setattr(series_mod._ReadAhead, "start", lambda self, indices: None)
    for ahead, folder in ((series, "out"), (previous, "ahead_previous")):
        reference = "first" if ahead is series else "previous"
        inline = analyze_series(run, reference=reference, out=tmp_path / f"inline_{reference}", fields=fields)
        assert ahead.names == inline.names and list(ahead.failed) == list(inline.failed)
        for name in ahead.names:
            a = np.load(tmp_path / folder / f"{name}.npz")
            b = np.load(tmp_path / f"inline_{reference}" / f"{name}.npz")
            assert sorted(a.files) == sorted(b.files)
            for key in a.files:
                assert np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), (name, key)


def test_resume_skips_completed_frames_and_refuses_other_settings(tmp_path):
    snaps = _affine_frames()
    run = _write_run(tmp_path / "run", snaps)
    out = tmp_path / "out"
    first = analyze_series(run, reference="first", out=out, fields="E12")
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz")}
    (out / "snapshot_0003.npz").unlink()
    again = analyze_series(run, reference="first", out=out, fields="E12")
    status = {r["frame"]: r["status"] for r in again.summary}
    assert status == {"reference": "skipped", "snapshot_0001": "skipped", "snapshot_0002": "skipped",
                      "snapshot_0003": "ok", "snapshot_0004": "skipped"}
    for name, t in stamps.items():
        if name != "snapshot_0003.npz":
            assert (out / name).stat().st_mtime_ns == t
    assert np.array_equal(again["snapshot_0003"]["E12"], first["snapshot_0003"]["E12"], equal_nan=True)
    assert again.summary[1]["E12_mean"] == first.summary[1]["E12_mean"]
    with pytest.raises(InputError, match="other settings.*fields"):
        analyze_series(run, reference="first", out=out, fields="E11")
    redo = analyze_series(run, reference="first", out=out, fields="E11", overwrite=True)
    assert all(r["status"] == "ok" for r in redo.summary)


def test_vtu_series_pvd_lists_readable_vtus(tmp_path):
    import meshio

    snaps = _affine_frames(4)
    path = tmp_path / "multi.lammpstrj"
    lammps_dump.write_frames(snaps, path)
    series = analyze_series(path, reference="first", out=tmp_path / "out", format="vtu", fields="E12,J")
    root = ET.parse(tmp_path / "out" / "series.pvd").getroot()
    sets = root.findall("./Collection/DataSet")
    assert [d.get("file") for d in sets] == [f"frame_{i:04d}.vtu" for i in range(4)]
    assert [float(d.get("timestep")) for d in sets] == [0.0, 0.5, 1.0, 1.5]
    for d in sets:
        m = meshio.read(tmp_path / "out" / d.get("file"))
        assert m.points.shape[0] == snaps[0].n_particles and "E12" in m.point_data
    # iterating a written series reads the outputs back
    name, res = list(series)[2]
    assert name == "frame_0002" and np.allclose(res["J"][res.valid], np.linalg.det(_affine(2)), atol=1e-12)


def test_multiframe_index_seeks_to_every_frame(tmp_path):
    import gzip

    snaps = _affine_frames(4)
    path = tmp_path / "multi.dump"
    lammps_dump.write_frames(snaps, path)
    index = lammps_dump.frame_index(path)
    assert len(index) == 4 and index[0] == (0, 0)
    for k, (off, line) in enumerate(index):
        s = lammps_dump.read_frame_at(path, off, line)
        t = read_snapshot(path, frame=k)
        assert np.array_equal(s.positions, t.positions) and s.step == t.step
    # an error in a sought frame names its real line
    text = path.read_bytes().splitlines(keepends=True)
    line = index[2][1] + 12
    text[line - 1] = b"1 2 x 4 5 6 7\n"
    path.write_bytes(b"".join(text))
    with pytest.raises(fem_strain.ReadError, match=f"line {line}:"):
        lammps_dump.read_frame_at(path, *index[2])
    gz = tmp_path / "multi.dump.gz"
    with gzip.open(gz, "wb") as fh:
        lammps_dump.write_frames(snaps, tmp_path / "m2.dump")
        fh.write((tmp_path / "m2.dump").read_bytes())
    series = analyze_series(gz, reference="previous", fields="J")
    assert series.names == ["frame_0001", "frame_0002", "frame_0003"]


def test_strain_rate_exact_for_affine_and_rigid_rotation():
    X, r = _layout(2000)
    X = X + [3.0, 1.0]
    L = np.array([[0.3, -1.2], [0.7, -0.4]])
    v = X @ L.T + [0.5, -2.0]
    s = Snapshot(X, radius=r, attrs={"vx": v[:, 0], "vy": v[:, 1]})
    for method in ("fem", "lsq"):
        res = compute_strain_rate(s, method=method, warn=False)
        ok = res.valid
        assert ok.mean() > 0.98
        assert np.abs(res["L"][ok] - L).max() < 1e-8
        assert np.allclose(res["D12"][ok], 0.5 * (L[0, 1] + L[1, 0]), atol=1e-8)
        assert np.allclose(res["dilatation_rate"][ok], L[0, 0] + L[1, 1], atol=1e-8)
    w = 0.37
    v = np.column_stack([-w * X[:, 1], w * X[:, 0]])
    res = compute_strain_rate(Snapshot(X, radius=r, attrs={"vx": v[:, 0], "vy": v[:, 1]}), warn=False)
    ok = res.valid
    assert np.abs(res["D"][ok]).max() < 1e-8 and np.abs(res["shear_rate_max"][ok]).max() < 1e-8
    assert np.allclose(res["vorticity"][ok], 2 * w, atol=1e-8)
    assert np.allclose(res["W"][ok], [[0, -w], [w, 0]], atol=1e-8)
    with pytest.raises(InputError, match="vx and vy"):
        compute_strain_rate(Snapshot(X, radius=r))


def test_series_rate_adds_the_rate_fields():
    snaps = _affine_frames(3, velocities=True)
    series = analyze_series(snaps, reference="previous", fields="E12", rate=True)
    for name, res in series:
        assert {"E12", "D11", "vorticity", "L"} <= set(res.fields)
        ok = res.valid & np.isfinite(res["D11"])
        assert np.allclose(res["D11"][ok], 0.1, atol=1e-8) and np.allclose(res["D22"][ok], -0.2, atol=1e-8)
    assert "D11_p99" in series.summary[0]


def test_cli_series_movie_and_exit_status(tmp_path, capsys):
    from PIL import Image

    from fem_strain.cli import main

    snaps = _affine_frames(4)
    run = _write_run(tmp_path / "run", snaps)
    out = tmp_path / "s"
    rc = main(["series", str(run), "--reference", "first", "--out", str(out), "--format", "vtu",
               "--fields", "E12,J", "--movie", "E12"])
    assert rc == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "4 frame(s) as vtu" in last and "E12.gif (4 frames)" in last and "0 frame(s) failed" in last
    with Image.open(out / "E12.gif") as im:
        assert im.n_frames == 4
    (run / "snapshot_0002.dump").write_text("ITEM: TIMESTEP\nnot a number\n")
    rc = main(["series", str(run), "--out", str(tmp_path / "s2"), "--fields", "E12"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "snapshot_0002 failed" in err and "expected an integer" in err


def test_movie_labels_give_the_wall_displacement_and_the_full_size_shortening(tmp_path):
    """A dem run at --scale 0.25 records shortening_m at full size and the wall's own displacement:
    the label gives the displacement on the map's axes, the full-size value in brackets."""
    import json

    from fem_strain.series import StrainSeries
    from fem_strain.series_cli import _labels

    (tmp_path / "metrics.json").write_text(json.dumps({"run": {"scale": 0.25}, "snapshots": [
        {"file": "reference.dump", "shortening_m": 0.0, "wall_displacement_m": 0.0},
        {"file": "snapshot_0001.dump", "shortening_m": 0.03, "wall_displacement_m": 0.0075},
        {"file": "snapshot_0002.dump", "shortening_m": 0.02}]}))  # full size: one number
    rows = [{"frame": n, "status": "ok", "step": 10 * i}
            for i, n in enumerate(["reference", "snapshot_0001", "snapshot_0002"])]
    labels = _labels([str(tmp_path)], StrainSeries(rows))
    assert labels == {"reference": "reference   step 0   shortening 0 cm",
                      "snapshot_0001": "snapshot_0001   step 10   shortening 0.75 cm (3 cm full size)",
                      "snapshot_0002": "snapshot_0002   step 20   shortening 2 cm"}


def test_movie_scale_is_fixed_and_symmetric_for_signed_fields():
    from fem_strain.movie import series_scale

    rows = [{"E12_p1": -0.01, "E12_p99": 0.02, "E12_min": -0.06, "E12_max": 0.025},
            {"E12_p1": -0.05, "E12_p99": 0.03, "E12_min": -0.055, "E12_max": 0.04}]
    s = series_scale(rows, "E12")
    assert (s.vmin, s.vmax) == (-0.05, 0.05) and s.cmap == "RdBu_r"
    assert s.extend == "min"  # -0.06 lies below the scale, 0.04 inside it
    assert "1st-99th percentile" in s.label and "2 maps" in s.label and "clipped" in s.label
    j = series_scale([{"J_p1": 0.9, "J_p99": 1.2}], "J")  # J is centred on 1
    assert (j.vmin, j.vmax) == (pytest.approx(0.8), pytest.approx(1.2))
    # a magnitude is anchored at 0; without min/max columns (older summaries) the percentile end clips
    m = series_scale([{"shear_max_p1": 0.001, "shear_max_p99": 0.2}], "shear_max")
    assert (m.vmin, m.vmax, m.extend) == (0.0, 0.2, "max")
    f = series_scale(rows, "E12", vmin=-1, vmax=2)
    assert (f.vmin, f.vmax, f.extend) == (-1.0, 2.0, "neither") and "fixed" in f.label


def test_frame_names_drop_the_format_extension():
    from fem_strain.io import format_extension
    from fem_strain.series import _frame_name

    assert format_extension("run/a.DUMP.gz") == ".dump.gz" and format_extension("x.lammpstrj") == ".lammpstrj"
    assert _frame_name("run/snapshot_0005.dump.gz") == "snapshot_0005" and _frame_name("r/Ref.NPZ") == "Ref"
    assert _frame_name("r/.npz") == ".npz"  # nothing would be left: the whole name
    with pytest.raises(InputError, match="unknown file extension"):
        format_extension("notes.docx")


def test_bad_arguments_are_input_errors(tmp_path):
    snaps = _affine_frames(3)
    with pytest.raises(InputError, match="accumulate"):
        analyze_series(snaps, reference="first", accumulate=True)
    with pytest.raises(InputError, match="k >= 1"):
        analyze_series(snaps, reference=0)
    with pytest.raises(InputError, match="format"):
        analyze_series(snaps, format="xlsx")
    with pytest.raises(InputError, match="no snapshot file"):
        analyze_series(tmp_path)
    with pytest.raises(InputError, match="needs out="):
        analyze_series(snaps, client=object())


# ----------------------------------------------------------------------------- Dask
@pytest.fixture(scope="module")
def dask_client():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                       env={"NUMBA_NUM_THREADS": "1"})
    client = distributed.Client(cluster)
    yield client
    client.close()
    cluster.close()


def _npz_equal(a, b):
    with np.load(a) as za, np.load(b) as zb:
        assert sorted(za.files) == sorted(zb.files)
        for k in za.files:
            assert np.array_equal(za[k], zb[k], equal_nan=za[k].dtype.kind == "f"), k


@pytest.mark.parametrize("reference", ["first", "previous"])
def test_two_dask_workers_give_the_serial_arrays(tmp_path, dask_client, reference):
    snaps = _affine_frames(6)
    run = _write_run(tmp_path / "run", snaps)
    serial = analyze_series(run, reference=reference, out=tmp_path / "serial", fields="F,E12,J")
    par = analyze_series(run, reference=reference, out=tmp_path / "dask", fields="F,E12,J", client=dask_client)
    assert par.names == serial.names and not par.failed
    for name in serial.names:
        _npz_equal(tmp_path / "serial" / f"{name}.npz", tmp_path / "dask" / f"{name}.npz")
    strip = [{k: v for k, v in r.items() if not k.startswith("seconds")} for r in serial.summary]
    assert strip == [{k: v for k, v in r.items() if not k.startswith("seconds")} for r in par.summary]


def test_a_killed_worker_costs_only_its_frame(tmp_path, dask_client):
    import signal

    snaps = _affine_frames(10)
    run = _write_run(tmp_path / "run", snaps)
    serial = analyze_series(run, reference="first", out=tmp_path / "serial", fields="E12,J")
    killed = []

    def kill_one(done, total, row):
        if not killed:
            pids = dask_client.run(os.getpid)
            pid = min(pids.values())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    par = analyze_series(run, reference="first", out=tmp_path / "dask", fields="E12,J", client=dask_client,
                         progress=kill_one)
    assert killed
    assert len(par.failed) <= 1  # retried on the other worker, or reported
    assert not [p for p in (tmp_path / "dask").iterdir() if p.name.startswith(".")]  # no half-written file
    for name in par.names:
        _npz_equal(tmp_path / "serial" / f"{name}.npz", tmp_path / "dask" / f"{name}.npz")
    assert len(par.names) + len(par.failed) == len(serial.names)
    dask_client.wait_for_workers(2, timeout=60)  # the nanny restarts it for the next test


def test_measures_leave_no_reference_cycle():
    """A series must not pile up frames: evaluate() once kept its inputs and intermediates in a
    cycle (a self-referencing closure) until the next full GC, ~80 MB per 1e5-particle frame."""
    import gc
    import weakref

    from fem_strain.measures import evaluate

    H = np.random.default_rng(0).normal(scale=0.1, size=(1000, 2, 2))
    alive = weakref.ref(H)
    gc.disable()
    try:
        out = evaluate(H, ("distortion", "E12", "rotation"))
        del out, H
        assert alive() is None  # freed by reference counting alone, no cycle
    finally:
        gc.enable()


def test_outputs_hold_only_the_element_fields_asked_for(tmp_path):
    """Series outputs: per-particle fields as asked; per-triangle values only with element_fields
    (none by default, and then none is evaluated); the values written are the element values."""
    import meshio

    snaps = _affine_frames(3)
    plain = analyze_series(snaps, reference="first", fields="E12,J", out=tmp_path / "plain")
    with np.load(tmp_path / "plain" / "frame_0002.npz") as z:
        names = set(z.files)
        assert "E12" in names and "J" in names and "triangles" in names
        assert not any(k.startswith("element_") for k in names)
        assert "E11" not in names and "F" not in names  # fields nobody asked for are not written
    res = compute_strain(snaps[0], snaps[2], fields=("E12", "J"), warn=False)
    res.to_npz(tmp_path / "x.npz", element=False)
    assert res.element._cache == {}  # writing evaluated no element field
    analyze_series(snaps, reference="first", fields="E12,J", out=tmp_path / "el", element_fields="J")
    with np.load(tmp_path / "el" / "frame_0002.npz") as z:
        assert sorted(k for k in z.files if k.startswith("element_")) == ["element_J"] + \
            sorted(f"element_flag_{k}" for k in res.element_flags)
        assert np.allclose(z["element_J"], np.linalg.det(_affine(2)), atol=1e-12)
    analyze_series(snaps, reference="first", fields="E12", out=tmp_path / "v", format="vtu")
    m = meshio.read(tmp_path / "v" / "frame_0001.vtu")
    assert m.cells[0].type == "triangle" and len(m.cells[0].data) == len(res.mesh.triangles)
    assert not m.cell_data and "E12" in m.point_data
    analyze_series(snaps, reference="first", fields="E12", out=tmp_path / "v2", format="vtu", element_fields=True)
    m = meshio.read(tmp_path / "v2" / "frame_0001.vtu")
    want = compute_strain(snaps[0], snaps[1], fields=("E12",), warn=False).element["E12"]
    assert np.array_equal(m.cell_data["E12"][0], want, equal_nan=True)
    assert len(plain) == 3
    with pytest.raises(InputError, match="element fields"):
        analyze_series(snaps, reference="first", out=tmp_path / "bad", element_fields="d2min")
    with pytest.raises(InputError, match="csv"):
        analyze_series(snaps, reference="first", out=tmp_path / "bad2", format="csv", element_fields=True)
    # the default of the writers themselves is unchanged: every field's element values
    res.to_npz(tmp_path / "all.npz")
    with np.load(tmp_path / "all.npz") as z:
        assert {"element_E12", "element_J"} <= set(z.files)


def test_cli_series_element_fields(tmp_path):
    from fem_strain.cli import main

    run = _write_run(tmp_path / "run", _affine_frames(3))
    assert main(["series", str(run), "--out", str(tmp_path / "s"), "--fields", "E12,J",
                 "--element-fields", "E12"]) == 0
    with np.load(tmp_path / "s" / "snapshot_0001.npz") as z:
        assert "element_E12" in z.files and "element_J" not in z.files
