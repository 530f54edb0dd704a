"""The `dem` command end to end at a tiny scale: files, columns, metrics, resume, info, errors."""
import contextlib
import io
import json
import subprocess
import sys
import tomllib
import warnings

import numpy as np
import pytest

import fem_strain
from dem.cli import main
from dem.output import dumps_toml
from dem.scenes.config import load_config

# the settling of this I/O scene is pinned (stage-1 rest criterion and fill estimate), so that its pack,
# and with it the OVITO comparison's edge particles, does not move with the sandbox defaults (with 0.5 /
# 0.57 one of its 450 particles had fewer than 3 neighbours in our cutoff and OVITO called it valid)
TINY = {"scene": {"scale": 0.25, "box_length": 0.14, "wedge_length": 0.08},
        "materials": {"sand": {"kn": 2e4}, "microbeads": {"kn": 2e4}},
        "settle": {"ke_tol": 1e-5, "vmax_tol": 1e-2, "frictionless_vmax_tol": 0.1, "compaction": 0.62},
        "shortening": {"chunk_steps": 50}}
# 0.004 m full-size equivalent = 1 mm of wall travel at scale 0.25, in two snapshots;
# a fast wall (the default "auto" would take ~10x more steps) keeps the test short
RUN = ["--shortening", "0.004", "--snapshot-every", "0.002", "--wall-speed", "0.01", "--no-progress"]


@pytest.fixture(scope="module")
def cfg_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    p.write_text(dumps_toml(TINY))
    return p


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, cfg_file):
    out = tmp_path_factory.mktemp("runs") / "full"
    printed, bars = io.StringIO(), io.StringIO()
    args = [a for a in RUN if a != "--no-progress"]  # the progress bars are part of what is tested
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(bars), \
            warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["run", "sandbox", "--out", str(out), "--config", str(cfg_file), *args]) == 0
    (out.parent / "stdout.txt").write_text(printed.getvalue())  # beside the run folder, not in it
    (out.parent / "stderr.txt").write_text(bars.getvalue())
    (out.parent / "warnings.txt").write_text("\n".join(f"{w.category.__name__}: {w.message}" for w in caught))
    return out


def test_progress_bar_ends_at_its_total_without_warnings(full_run):
    assert "0.400/0.400 cm" in (full_run.parent / "stderr.txt").read_text()
    assert "Tqdm" not in (full_run.parent / "warnings.txt").read_text()


def test_run_prints_where_it_wrote_what(full_run):
    text = (full_run.parent / "stdout.txt").read_text()
    assert f"wrote {full_run.resolve()}/" in text
    assert "reference.dump" in text and "snapshot_0001.dump .. snapshot_0002.dump  2 snapshot(s)" in text
    assert "metrics.json" in text and "config.toml" in text
    assert f"fem-strain analyze {full_run / 'reference.dump'} {full_run / 'snapshot_0002.dump'}" in text


def test_run_writes_every_file(full_run):
    names = sorted(p.name for p in full_run.iterdir())
    assert names == ["broken_bonds.csv", "checkpoint.npz", "config.toml", "metrics.json",
                     "reference.dump", "snapshot_0001.dump", "snapshot_0002.dump"]


def test_dumps_have_the_columns_and_load_with_fem_strain(full_run):
    head = (full_run / "snapshot_0002.dump").read_text().splitlines()
    cols = next(line for line in head if line.startswith("ITEM: ATOMS")).split()[2:]
    for c in ("id", "type", "x", "y", "radius", "vx", "vy", "omega", "layer"):
        assert c in cols
    ref = fem_strain.read_snapshot(full_run / "reference.dump")
    cur = fem_strain.read_snapshot(full_run / "snapshot_0002.dump")
    np.testing.assert_array_equal(ref.ids, cur.ids)
    assert set(np.unique(ref.attrs["type"])) == {1, 2}  # sand and microbeads
    # the mobile wall moved 1 mm: nothing lies beyond it
    # (an elastic wall overlap of a few % of a grain allowed: kn is soft in this test)
    assert (cur.positions[:, 0] + cur.radius).max() <= 0.035 - 1e-3 + 0.1 * 6e-4
    res = fem_strain.compute_strain(ref, cur, fields=("E12", "J"))
    assert np.isfinite(res["J"]).mean() > 0.9


def test_metrics_and_config(full_run):
    met = json.loads((full_run / "metrics.json").read_text())
    snaps = met["snapshots"]
    assert [s["file"] for s in snaps] == ["reference.dump", "snapshot_0001.dump", "snapshot_0002.dump"]
    for key in ("shortening_m", "step", "time_s", "surface_slope_deg", "n_forward_thrusts",
                "thrust_spacing_m", "n_broken_bonds", "kinetic_energy_J", "inertial_number"):
        assert key in snaps[-1]
    # snapshots fall on whole steps: within one wall step (v dt = 0.01 m/s x 2.9e-5 s,
    # i.e. 1.2e-6 m full-size equivalent) of the requested shortening
    step_fs = met["run"]["wall_step_m"] / 0.25
    np.testing.assert_allclose([s["shortening_m"] for s in snaps], [0, 0.002, 0.004], atol=step_fs)
    np.testing.assert_allclose(snaps[-1]["wall_displacement_m"], 0.001, atol=step_fs * 0.25)
    # the wall moved at 0.01 m/s for exactly the time elapsed
    assert snaps[-1]["time_s"] * 0.01 == pytest.approx(snaps[-1]["wall_displacement_m"], rel=1e-9)
    assert met["run"]["wall_speed_m_per_s"] == 0.01
    # the microbead band (band 1 of 1.25 mm at this scale: centres in [1, 2) bands) is measured on the
    # reference, whose own uplift is then that of a flat band: below half a band everywhere
    band = 0.005 * 0.25
    assert met["run"]["decollement_height_measured_m"] == pytest.approx(1.5 * band, abs=0.25 * band)
    assert abs(snaps[0]["decollement_uplift_max_m"]) < 0.5 * band
    assert snaps[0]["decollement_uplift_max_fullsize_m"] == pytest.approx(snaps[0]["decollement_uplift_max_m"] / 0.25)
    assert all(s["decollement_uplift_outside_pop_ups_m"] is not None for s in snaps)
    # config.toml is the exact configuration: reloading it gives the same dict
    used = load_config(full_run / "config.toml")
    assert used["scene"]["box_length"] == 0.14 and used["shortening"]["shortening"] == 0.004
    assert tomllib.loads((full_run / "config.toml").read_text()) == used
    csv = (full_run / "broken_bonds.csv").read_text().splitlines()
    assert csv[0] == "step,x,y,id_i,id_j,mode"
    assert len(csv) - 1 == snaps[-1]["n_broken_bonds"]


def test_resume_equals_uninterrupted_run(tmp_path, cfg_file, full_run):
    out = tmp_path / "killed"
    # stop right after snapshot 1 and its checkpoint: what a kill leaves behind
    assert main(["run", "sandbox", "--out", str(out), "--config", str(cfg_file), *RUN,
                 "--stop-after-snapshot", "1"]) == 0
    assert not (out / "snapshot_0002.dump").exists()
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    # bit for bit: same steps, same reductions (fixed chunking), same state restored
    for name in ("reference.dump", "snapshot_0001.dump", "snapshot_0002.dump", "broken_bonds.csv"):
        assert (out / name).read_bytes() == (full_run / name).read_bytes(), name
    a = json.loads((out / "metrics.json").read_text())["snapshots"]
    b = json.loads((full_run / "metrics.json").read_text())["snapshots"]
    assert a == b


def test_info_prints_summary_and_table(full_run, capsys):
    assert main(["info", str(full_run)]) == 0
    text = capsys.readouterr().out
    assert "status       complete" in text
    assert "snapshot_0002.dump" in text and "slope deg" in text
    assert "scale 0.25" in text
    # the décollement column shows the recorded rise, in cm
    met = json.loads((full_run / "metrics.json").read_text())
    # the stiffness used and the overlap criterion's verdict on the reference, as recorded
    run = met["run"]
    assert run["kn_sand_n_per_m"] == 2e4
    assert run["overlap_criterion_met"] == (met["snapshots"][0]["overlap_mean_over_radius_under_wedge"] <= 1e-3)
    line = next(ln for ln in text.splitlines() if ln.startswith("stiffness"))
    assert "sand kn 2e+04 N/m" in line and (": met;" if run["overlap_criterion_met"] else ": NOT met;") in line
    row = next(line for line in text.splitlines() if line.startswith("snapshot_0002.dump"))
    cols = text.splitlines()[[i for i, ln in enumerate(text.splitlines()) if ln.startswith("file ")][0]].split()
    up = met["snapshots"][2]["decollement_uplift_outside_pop_ups_m"]
    assert "mb" in cols and f"{100 * up:.2f}" in row.split()


@pytest.mark.parametrize("argv, words", [
    (["run", "sandbox", "--out", "X", "--scale", "-1"], "--scale"),
    (["run", "sandbox", "--out", "X", "--seed", "one"], "--seed"),
    (["run", "sandbox", "--out", "X", "--bogus"], "unrecognized"),
    (["run", "moon", "--out", "X"], "invalid choice"),
])
def test_bad_flags_exit_2(argv, words, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err


def test_bad_inputs_exit_2_with_a_message(tmp_path, capsys, full_run):
    bad = tmp_path / "bad.toml"
    bad.write_text('[scene]\nscale = "big"\n')
    assert main(["run", "sandbox", "--out", str(tmp_path / "o"), "--config", str(bad)]) == 2
    assert "scene.scale" in capsys.readouterr().err
    bad.write_text("[scene\n")
    assert main(["run", "sandbox", "--out", str(tmp_path / "o"), "--config", str(bad)]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert main(["run", "sandbox", "--config", str(bad)]) == 2  # no --out
    assert main(["run", "--resume", str(tmp_path / "nothing")]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert main(["run", "sandbox", "--out", str(full_run)]) == 2  # a run is already there
    assert "already holds a run" in capsys.readouterr().err
    assert main(["run", "--resume", str(full_run), "--scale", "2"]) == 2
    assert main(["info", str(tmp_path / "nothing")]) == 2
    assert main(["run", "sandbox", "--out", str(tmp_path / "o"), "--threads", "999"]) == 2
    assert "--threads 999" in capsys.readouterr().err


def test_cli_process_reports_without_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "dem.cli", "run", "sandbox", "--out", str(tmp_path),
                        "--snapshot-every", "0"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "--snapshot-every" in p.stderr and "Traceback" not in p.stderr
    h = subprocess.run([sys.executable, "-m", "dem.cli", "run", "--help"], capture_output=True,
                       text=True, timeout=120)
    assert h.returncode == 0 and "--shortening" in h.stdout and "metres" in h.stdout


def test_killed_run_resumes_bit_for_bit(tmp_path, cfg_file, full_run):
    """A real SIGKILL between snapshots (checkpoints after every chunk): every file left is
    complete, and the resumed run equals the uninterrupted one."""
    import os
    import signal
    import time

    from dem.checkpoint import load_checkpoint

    out = tmp_path / "kill"
    cmd = [sys.executable, "-m", "dem.cli", "run", "sandbox", "--out", str(out), "--config",
           str(cfg_file), *RUN, "--checkpoint-every-s", "1e-9"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    killed = False
    try:
        # Generous: the point is when the kill lands (mid-interval), not how fast a loaded machine gets there.
        deadline = time.monotonic() + 900
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
            try:
                sim, run = load_checkpoint(out / "checkpoint.npz")
            except Exception:
                continue
            if run["next_index"] == 1 and int(sim["step"]) > run["step0"]:
                os.kill(proc.pid, signal.SIGKILL)  # mid-interval: after a time checkpoint
                killed = True
                break
    finally:
        still_running = proc.poll() is None and not killed
        if still_running:
            proc.kill()  # never leave a run behind, whatever went wrong above
        proc.wait(timeout=60)
    assert not still_running, "the run reached no mid-interval checkpoint in 900 s"
    if not killed:
        pytest.skip("the run finished before it could be killed")
    for dump in out.glob("*.dump"):
        fem_strain.read_snapshot(dump)  # complete, parseable
    json.loads((out / "metrics.json").read_text())
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    for name in ("snapshot_0001.dump", "snapshot_0002.dump", "broken_bonds.csv"):
        assert (out / name).read_bytes() == (full_run / name).read_bytes(), name


def test_wall_force_window_mean_on_a_synthetic_history(tmp_path, monkeypatch):
    """The window mean of metrics.json against a known wall-force history: the mobile wall's force is
    replaced by F(step) = 3 + 0.01 step + 2 (-1)^(step / 50), and the mean must be that of F over the
    chunk ends (every 50 steps from the previous snapshot, and the snapshot's step) inside the last
    wall_force_window of shortening, as the run loop documents."""
    from dem.simulation import Simulation

    plain = Simulation.wall_force

    def F(step):
        return 3.0 + 0.01 * step + 2.0 * (-1.0) ** (step // 50)

    def synthetic(self, key):
        return np.array([F(self.step), 0.0]) if key == "mobile" else plain(self, key)

    monkeypatch.setattr(Simulation, "wall_force", synthetic)
    cfg = tmp_path / "w.toml"
    cfg.write_text(dumps_toml({**TINY, "shortening": {"chunk_steps": 50, "wall_force_window": 0.0012}}))
    out = tmp_path / "w"
    assert main(["run", "sandbox", "--out", str(out), "--config", str(cfg), *RUN]) == 0
    m = json.loads((out / "metrics.json").read_text())
    step_disp = m["run"]["wall_step_m"]
    window = round(0.0012 * 0.25 / step_disp)
    ref, snaps = m["snapshots"][0], m["snapshots"][1:]
    assert ref["wall_force_x_N_per_m"] == F(ref["step"]) and "wall_force_x_mean_N_per_m" not in ref
    prev = ref["step"]
    for s in snaps:
        ends = np.append(np.arange(prev + 50, s["step"], 50), s["step"])
        inside = ends[ends > s["step"] - window]
        f = np.array([F(e) for e in inside])
        assert 3 <= inside.size < ends.size                  # a window, not the whole interval
        assert s["wall_force_mean_samples"] == inside.size
        assert s["wall_force_x_mean_N_per_m"] == pytest.approx(f.mean(), rel=1e-12)
        assert s["wall_force_x_std_N_per_m"] == pytest.approx(f.std(), rel=1e-9)
        assert s["wall_force_mean_window_m"] == pytest.approx((s["step"] - inside[0]) * step_disp / 0.25)
        assert s["wall_force_x_N_per_m"] == F(s["step"])     # the single value stays the snapshot's
        prev = s["step"]


def test_dumps_declare_the_walled_box(full_run):
    """'ff' (fixed, walled) x and y, z periodic as LAMMPS's 2D convention; x ends at the mobile wall."""
    for name, xhi in (("reference.dump", 0.035), ("snapshot_0002.dump", 0.035 - 1e-3)):
        head = (full_run / name).read_text().splitlines()[:12]
        i = head.index("ITEM: BOX BOUNDS ff ff pp")
        lo, hi = map(float, head[i + 1].split())
        assert lo == 0.0 and hi == pytest.approx(xhi, abs=1e-6)  # the wall stops within a step of 1 mm
        assert fem_strain.read_snapshot(full_run / name).periodic == (False, False)


def test_readme_library_snippet_runs_on_dem_run_output(full_run, tmp_path, monkeypatch):
    """The README's library snippet, as written, on the files its `dem run` command writes (tiny scale here)."""
    import pathlib
    import re
    import warnings

    readme = (pathlib.Path(__file__).parents[2] / "README.md").read_text()
    code = re.search(r"## Using the library.*?```python\n(.*?)```", readme, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "run").symlink_to(full_run)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fem_strain.StrainWarning)  # a few inverted elements are expected
        exec(compile(code, "README.md", "exec"), {})
    for name in ("strain.vtu", "strain.npz", "strain.csv"):
        assert (tmp_path / name).stat().st_size > 0


def test_ovito_reads_our_dem_dumps_with_matching_strain(full_run):
    pytest.importorskip("ovito")
    from fem_strain.benchmark.ovito_reference import ovito_atomic_strain_files

    ref = fem_strain.read_snapshot(full_run / "reference.dump")
    cur = fem_strain.read_snapshot(full_run / "snapshot_0002.dump")
    cutoff = 4.0 * float(ref.radius.mean())  # about two particle spacings
    F_ov, invalid, pbc = ovito_atomic_strain_files(full_run / "snapshot_0002.dump", full_run / "reference.dump",
                                                   cutoff)
    assert pbc == (False, False, True)  # walls are walls (the old 'pp pp pp' made OVITO wrap them)
    res = fem_strain.compute_strain(ref, cur, method="lsq", fields=("F",), cutoff=cutoff, warn=False)
    np.testing.assert_array_equal(invalid, ~res.valid)
    assert res.valid.mean() > 0.99
    np.testing.assert_allclose(res["F"][res.valid], F_ov[res.valid], rtol=0, atol=1e-10)


def test_loading_local_damping_acts_from_the_first_shortening_step_only(tmp_path, full_run):
    """engine.loading_local_damping: the settled reference is the defaults' (settling uses
    engine.local_damping), the shortening runs with the loading value, and the checkpoint carries it."""
    from dem.checkpoint import load_checkpoint
    from dem.scenes.run import run_sandbox

    cfg = load_config(overrides={**TINY, "engine": {"loading_local_damping": 0.2}, "shortening": {
        **TINY["shortening"], "shortening": 0.004, "snapshot_every": 0.002, "wall_speed": 0.01}})
    out = tmp_path / "ld"
    run_sandbox(out, cfg, progress=False, stop_after_snapshot=1)
    assert (out / "reference.dump").read_bytes() == (full_run / "reference.dump").read_bytes()
    assert (out / "snapshot_0001.dump").read_bytes() != (full_run / "snapshot_0001.dump").read_bytes()
    sim, _ = load_checkpoint(out / "checkpoint.npz")
    assert float(sim["local_damping"]) == 0.2
    # the defaults' run: settled with engine.local_damping (0.7; the reference above is its, byte for byte, so
    # the loading value did not act while settling) and shortened with the default loading value, 0 since
    # session 12 (the assertion read 0.7 before: the settling and loading values were the same then)
    sim0, _ = load_checkpoint(full_run / "checkpoint.npz")
    assert cfg["engine"]["local_damping"] == 0.7
    assert float(sim0["local_damping"]) == load_config()["engine"]["loading_local_damping"] == 0.0
    with pytest.raises(ValueError, match="loading_local_damping"):
        load_config(overrides={"engine": {"loading_local_damping": 1.0}})


def test_the_calibration_files_name_the_defaults_and_the_former_defaults():
    """docs/calibration/loading_damping0.toml (the rate-test candidate of sessions 10-11) is the defaults since
    session 12, so a --config with it changes nothing; former_defaults_alpha0.7.toml brings back exactly the five
    values it replaced (the loading damping and the materials calibrated with it), nothing else."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "docs" / "calibration"
    base = load_config()
    assert load_config(root / "loading_damping0.toml") == base
    old = load_config(root / "former_defaults_alpha0.7.toml")

    def leaves(cfg, prefix=()):
        for k, v in cfg.items():
            yield from leaves(v, prefix + (k,)) if isinstance(v, dict) else [(prefix + (k,), v)]

    now, before = dict(leaves(base)), dict(leaves(old))
    assert now.keys() == before.keys()
    assert {k: (before[k], now[k]) for k in now if before[k] != now[k]} == {
        ("engine", "loading_local_damping"): (0.7, 0.0),
        ("materials", "sand", "friction"): (0.267, 0.286),
        ("materials", "sand", "rolling_friction"): (0.592, 0.804),
        ("materials", "microbeads", "friction"): (0.120, 0.128),
        ("materials", "microbeads", "rolling_friction"): (0.438, 0.816)}
    # the session-13 candidate changes the microbeads' friction and rolling resistance and nothing else (its
    # wall material is measured at 19 deg and left alone); the start file of its search only those two too
    cand = dict(leaves(load_config(root / "candidate_session13.toml")))
    assert {k: (now[k], cand[k]) for k in now if cand[k] != now[k]} == {
        ("materials", "microbeads", "friction"): (0.128, 0.150),
        ("materials", "microbeads", "rolling_friction"): (0.816, 0.30)}
    start = dict(leaves(load_config(root / "start_microbeads_session13.toml")))
    assert {k for k in now if start[k] != now[k]} == {("materials", "microbeads", "friction"),
                                                      ("materials", "microbeads", "rolling_friction")}


def test_the_settling_files_name_the_defaults_and_the_former_settling():
    """The faster settling of session 14 (settle_session14.toml) is the defaults' since session 15, so it
    changes nothing; settle_former_defaults.toml brings back exactly the three settling values every run
    before session 15 had, and the session-14 record of the fill alone is explicit about all three."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "docs" / "calibration"
    base = load_config()
    assert load_config(root / "settle_session14.toml") == base
    old = load_config(root / "settle_former_defaults.toml")
    assert {k: (old["settle"][k], v) for k, v in base["settle"].items() if old["settle"][k] != v} == {
        "frictionless_kn": (0.0, 2e5), "frictionless_ke_tol": (1e-4, 1e-3), "compaction": (0.62, 0.59)}
    assert {k: v for k, v in old.items() if k != "settle"} == {k: v for k, v in base.items() if k != "settle"}
    fill = load_config(root / "settle_fill059_only.toml")["settle"]
    assert (fill["frictionless_kn"], fill["frictionless_ke_tol"], fill["compaction"]) == (0.0, 1e-4, 0.59)


def test_too_small_a_scale_for_the_automatic_wall_speed_is_refused_before_anything_runs(tmp_path, capsys):
    """At scale 0.1 the layer stack (3.5 mm) is thinner than the packing window's margins (2.4 mm at its
    base and at its top): the settled solid fraction, and with it the automatic wall speed, came out NaN
    and the run crashed after settling.  Now refused up front, with the bound (a window at least one of
    the largest diameters tall); an explicit wall speed runs."""
    import math

    from dem.scenes import sandbox
    from dem.scenes.config import PACKING_MARGIN_RADII
    out = tmp_path / "o"
    assert main(["run", "sandbox", "--scale", "0.1", "--shortening", "0.01", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "scene.scale=0.1" in err and "at least 0.172" in err and "--wall-speed" in err
    assert "Traceback" not in err and not out.exists()   # nothing written
    # the bound is the window's: thinner than 1.2 mm at 0.171, not at 0.172 (default radii, 7 x 5 mm bands)
    for scale, refused in ((0.171, True), (0.172, False)):
        cfg = load_config(overrides={"scene": {"scale": scale}, "shortening": {"wall_speed": 0.01}})
        (_, _), (y0, y1) = sandbox.packing_window(sandbox.geometry(cfg))
        assert y1 - y0 == pytest.approx(0.035 * scale - 2 * PACKING_MARGIN_RADII * 6e-4)
        assert (y1 - y0 < 1.2e-3) == refused, scale
        if refused:
            with pytest.raises(ValueError, match="at least 0.172"):
                load_config(overrides={"scene": {"scale": scale}})
    # at the bound the automatic speed is within 5 % of the one from the nominal solid fraction (the
    # disks' area under the target surface: an independent measure of the same pack)
    cfg = load_config(overrides={"scene": {"scale": 0.172}})
    _, info = sandbox.build_reference(cfg)
    v = sandbox.auto_wall_speed(cfg, info["solid_fraction"])
    assert math.isfinite(v) and v == pytest.approx(sandbox.auto_wall_speed(cfg, info["solid_fraction_nominal"]),
                                                   rel=0.05)
    # below it, with the wall speed given, the run completes (no solid fraction to report)
    assert main(["run", "sandbox", "--scale", "0.1", "--shortening", "0.001", "--wall-speed", "0.01",
                 "--out", str(out), "--threads", "1", "--no-progress"]) == 0
    met = json.loads((out / "metrics.json").read_text())
    assert met["run"]["solid_fraction"] is None and met["run"]["wall_speed_m_per_s"] == 0.01
    assert (out / "snapshot_0001.dump").is_file()


def test_a_finished_run_extended_is_the_longer_run(tmp_path, cfg_file, full_run, capsys):
    """`dem run --resume DIR --shortening M` on a finished run: the run to 0.002 (one snapshot) extended
    to 0.004 writes the same bytes (dumps, bonds, config.toml) and the same snapshot metrics as the run
    started with 0.004 (full_run); a shorter total is refused."""
    out = tmp_path / "short"
    short = [a if a != "0.004" else "0.002" for a in RUN]
    assert main(["run", "sandbox", "--out", str(out), "--config", str(cfg_file), *short]) == 0
    assert not (out / "snapshot_0002.dump").exists()
    assert main(["run", "--resume", str(out), "--shortening", "0.001", "--no-progress"]) == 2
    assert "extended, not cut" in capsys.readouterr().err
    assert main(["run", "--resume", str(out), "--shortening", "0.004", "--no-progress"]) == 0
    for name in ("reference.dump", "snapshot_0001.dump", "snapshot_0002.dump", "broken_bonds.csv",
                 "config.toml"):
        assert (out / name).read_bytes() == (full_run / name).read_bytes(), name
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (out, full_run))
    assert a["snapshots"] == b["snapshots"]
    wall = {"settle_wall_seconds", "shorten_wall_seconds"}
    assert {k: v for k, v in a["run"].items() if k not in wall} == \
        {k: v for k, v in b["run"].items() if k not in wall}
    assert main(["info", str(out)]) == 0 and "complete" in capsys.readouterr().out


def test_a_refused_extension_leaves_the_run_as_it_was(tmp_path, full_run, capsys):
    """A finished run whose snapshots (every 2 mm) are not the first of the longer total's plan (here the
    interval edited to 1.5 mm, so the plan would be 1.5, 3, 4.5 mm): the extension is refused and
    config.toml, which records the total, keeps its bytes (it was rewritten before the check)."""
    import shutil
    out = tmp_path / "edited"
    shutil.copytree(full_run, out)
    cfg = tomllib.loads((out / "config.toml").read_text())
    cfg["shortening"]["snapshot_every"] = 0.0015
    (out / "config.toml").write_text(dumps_toml(cfg))
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(["run", "--resume", str(out), "--shortening", "0.006", "--no-progress"]) == 2
    assert "not a multiple of shortening.snapshot_every" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_an_extension_off_the_snapshot_grid_is_refused():
    """Snapshots at 2 and 3 mm (a total of 3 mm, every 2 mm) are not the first of the plan for 4 mm
    (2, 4 mm): extending would leave a snapshot that the longer run does not have."""
    from dem.scenes.run import _reconcile_plan, snapshot_steps
    from fem_strain.errors import InputError
    cfg = load_config(overrides={"shortening": {"shortening": 0.004, "snapshot_every": 0.002}})
    step = 1e-7
    run = {"plan": snapshot_steps(0.003, 0.002, step), "next_index": 3, "wall_speed": 0.1, "dt": 1e-6,
           "summary": {}}
    assert run["plan"] == [20000, 30000]
    with pytest.raises(InputError, match="not a multiple of shortening.snapshot_every"):
        _reconcile_plan("X", cfg, run)
    on_grid = {**run, "plan": snapshot_steps(0.002, 0.002, step), "next_index": 2}
    _reconcile_plan("X", cfg, on_grid)
    assert on_grid["plan"] == [20000, 40000] == on_grid["summary"]["snapshot_steps"]
    assert on_grid["summary"]["shortening_total_m"] == 0.004
