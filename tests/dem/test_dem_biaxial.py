"""Biaxial scene and calibration: Mohr-Coulomb algebra against closed forms, the
servo against its target, frictionless disks against frictional ones, the
calibration search against a synthetic material with a known answer."""
import json
import math

import numpy as np
import pytest

from dem.cli import main
from dem.output import dumps_toml
from dem.scenes import biaxial as B
from dem.scenes import calibrate as C
from dem.scenes.config import load_config
from fem_strain.errors import InputError

# a tiny sample (~80 disks), fast shear (I 5e-3), short test: behaviour, not calibration; its own
# contact stiffness (2e5 N/m, whatever the defaults say): the shear's steps grow with sqrt(kn), and
# these tests check the procedure, not the stiffness
TINY = {"biaxial": {"width": 0.006, "height": 0.012, "axial_strain": 0.03, "residual_from_strain": 0.02,
                    "target_inertial_number": 5e-3, "record_every_strain": 0.0005, "smooth_strain": 0.004,
                    "hold_steps": 200},
        "materials": {"sand": {"kn": 2e5}, "microbeads": {"kn": 2e5}}}


def _tiny(**materials):
    ov = {k: {q: dict(v) if isinstance(v, dict) else v for q, v in g.items()} for k, g in TINY.items()}
    ov["materials"]["sand"].update(materials)
    return load_config(overrides=ov)


# ---------------------------------------------------------------- Mohr-Coulomb
@pytest.mark.parametrize("phi, c", [(30.0, 0.0), (36.0, 10.0), (21.0, 4.5), (45.0, 100.0)])
def test_mohr_coulomb_fit_recovers_phi_and_cohesion_exactly(phi, c):
    s3 = np.array([100.0, 250.0, 600.0])
    n = (1 + math.sin(math.radians(phi))) / (1 - math.sin(math.radians(phi)))
    s1 = n * s3 + 2 * c * math.sqrt(n)          # the envelope, in principal stresses
    fit = B.mohr_coulomb_fit(s3, s1)
    assert fit["phi_deg"] == pytest.approx(phi, abs=1e-9)
    assert fit["cohesion_pa"] == pytest.approx(c, abs=1e-7)
    assert fit["rms_pa"] < 1e-8
    # the same pairs from tau = c + sigma tan(phi): the failure circle touches the line
    centre, radius = (s1 + s3) / 2, (s1 - s3) / 2
    dist = (c + centre * math.tan(math.radians(phi))) * math.cos(math.radians(phi))
    np.testing.assert_allclose(radius, dist, rtol=1e-12)
    np.testing.assert_allclose(B.ratio_for_angle(phi, s3, c), s1 / s3, rtol=1e-12)


def test_one_confining_stress_gives_the_cohesionless_angle():
    fit = B.mohr_coulomb_fit([200.0], [600.0])       # ratio 3: sin phi = 1/2
    assert fit["phi_deg"] == pytest.approx(30.0, abs=1e-12) and fit["cohesion_pa"] == 0.0
    s3 = np.array([100.0, 300.0, 600.0])
    fit = B.mohr_coulomb_fit(s3, 3.0 * s3, cohesionless=True)
    assert fit["phi_deg"] == pytest.approx(30.0, abs=1e-12) and fit["cohesion_pa"] == 0.0
    assert B.friction_angle_deg(B.ratio_for_angle(31.0)) == pytest.approx(31.0, abs=1e-12)


@pytest.mark.parametrize("s3, s1", [([], []), ([100.0, 200.0], [300.0]), ([-1.0, 100.0], [10.0, 300.0]),
                                    ([100.0, np.nan], [300.0, 500.0]), ([100.0, 200.0], [300.0, 100.0])])
def test_mohr_coulomb_fit_refuses_bad_input(s3, s1):
    with pytest.raises(InputError, match="mohr_coulomb_fit"):
        B.mohr_coulomb_fit(s3, s1)


def test_analyse_curve_on_a_synthetic_test():
    a = np.linspace(0.0, 0.15, 301)
    ratio = np.where(a < 0.03, 1 + 3 * a / 0.03, 4 - 1.5 * np.clip((a - 0.03) / 0.05, 0, 1))  # peak 4, residual 2.5
    r = 0.6                                           # steepest dilation rate, then constant volume
    vol = np.where(a < 0.01, -0.2 * a, -0.002 + r * (np.minimum(a, 0.06) - 0.01))
    out = B.analyse_curve(a, ratio, vol, residual_from=0.10, smooth=0.002)
    assert out["peak_ratio"] == pytest.approx(4.0, rel=0.01)
    assert out["peak_axial_strain"] == pytest.approx(0.03, abs=0.002)
    assert out["residual_ratio"] == pytest.approx(2.5, rel=1e-9)
    assert out["peak_phi_deg"] == pytest.approx(math.degrees(math.asin(3 / 5)), abs=0.3)
    assert out["residual_phi_deg"] == pytest.approx(math.degrees(math.asin(1.5 / 3.5)), abs=1e-6)
    assert out["dilatancy_deg"] == pytest.approx(math.degrees(math.asin(r / (2 + r))), abs=1e-6)
    with pytest.raises(InputError, match="residual window"):
        B.analyse_curve(a, ratio, vol, residual_from=0.2, smooth=0.002)


# ---------------------------------------------------------------- DEM
@pytest.fixture(scope="module")
def frictional():
    cfg = _tiny(friction=0.5, rolling_friction=0.15)
    return cfg, B.biaxial_test(cfg, 200.0)


def test_servo_holds_the_confining_stress(frictional):
    cfg, res = frictional
    s3 = res.curve["sigma3_pa"]
    assert res.info["particles"] > 50
    # prepared within the tolerance, then held while the sample is sheared and dilates
    assert abs(s3[0] - 200.0) <= cfg["biaxial"]["stress_tolerance"] * 200.0 + 1e-9
    assert np.mean(np.abs(s3[1:] - 200.0)) < 0.03 * 200.0
    assert np.max(np.abs(s3[1:] - 200.0)) < 0.10 * 200.0
    assert res.curve["axial_strain"][-1] >= cfg["biaxial"]["axial_strain"] - 1e-9
    # the platen is the one loaded wall: base and top carry the same force (quasi-static)
    st, sb = res.curve["sigma1_pa"][5:], res.curve["sigma1_base_pa"][5:]
    assert np.median(np.abs(st - sb) / st) < 0.05


def _at_sigma3(sim, sigma3, tol):
    st, sb, sl, sr = B._stresses(sim)
    return all(abs(s - sigma3) <= tol * sigma3 + 1e-9 for s in (st, sl, sr))


def test_soft_compaction_gives_the_stiff_servos_sample_in_fewer_steps():
    """The frictionless compaction at biaxial.prep_kn, then stiffened, against the servo compacting at the
    material's own stiffness (prep_kn 0): the same sigma3, the same density and contacts within the
    seed-to-seed noise, and far fewer steps (the servo's creep costs steps ~ kn).  216 disks: at ~70 the
    walls' layers dominate and the soft compaction packs them ~0.01 denser.  Seeds 1-4 (2026-12-24): solid
    fraction 0.8082-0.8133 (old) / 0.8083-0.8147 (new), contacts 3.28-3.39 / 3.08-3.32, steps 130-145k /
    45-51k; seed 1's differences +0.0025 and -0.11."""
    out = {}
    for prep in (0.0, 2e5):
        cfg = _tiny(kn=8e5)
        cfg["biaxial"].update(prep_kn=prep, width=0.01, height=0.02)
        sim, info = B.prepare_sample(cfg, 200.0)
        assert _at_sigma3(sim, 200.0, cfg["biaxial"]["stress_tolerance"])
        out[prep] = info
    old, new = out[0.0], out[2e5]
    assert old["compaction_kn"] == 8e5 and old["stiffening_steps"] == 0
    assert new["compaction_kn"] == 2e5 and new["stiffening_steps"] > 0
    assert new["dt_s"] == old["dt_s"]                   # the sample at the material's stiffness
    assert sim.materials.kn[0, 0] == pytest.approx(0.5 * 8e5)   # springs in series
    assert abs(new["solid_fraction"] - old["solid_fraction"]) < 0.006
    assert abs(new["contacts_per_particle"] - old["contacts_per_particle"]) < 0.25
    assert new["prepare_steps"] < 0.5 * old["prepare_steps"]


def test_compaction_at_the_materials_own_stiffness_is_the_plain_servo():
    """prep_kn at or above the material's kn (or 0) changes nothing: one servo, the same sample."""
    infos, pos = [], []
    for prep in (0.0, 2e5, 1e6):
        cfg = _tiny()
        cfg["biaxial"]["prep_kn"] = prep
        sim, info = B.prepare_sample(cfg, 200.0)
        infos.append(info)
        pos.append(sim.state.pos.copy())
    for info, p in zip(infos[1:], pos[1:]):
        assert info["stiffening_steps"] == 0 and info["prepare_steps"] == infos[0]["prepare_steps"]
        np.testing.assert_array_equal(p, pos[0])


def test_the_defaults_shear_without_local_damping_and_stay_quasi_static(monkeypatch):
    """Since session 12 the defaults switch Cundall's local damping off while the platen moves
    (engine.loading_local_damping 0; the compaction keeps engine.local_damping 0.7), with the materials
    calibrated so.  The tiny sample at the defaults' sand: the shear runs undamped but for the dashpots, and
    stays quasi-static all the same (sigma3 held, base and platen carry the same force, I at its target)."""
    from dem.simulation import Simulation

    seen = []
    real = Simulation.set_local_damping
    monkeypatch.setattr(Simulation, "set_local_damping", lambda self, a: (seen.append(a), real(self, a))[1])
    cfg = _tiny()
    assert cfg["engine"]["loading_local_damping"] == 0.0 and cfg["engine"]["local_damping"] == 0.7
    assert (cfg["materials"]["sand"]["friction"], cfg["materials"]["sand"]["rolling_friction"]) == (0.286, 0.804)
    res = B.biaxial_test(cfg, 200.0)
    assert seen[-1] == 0.0 and seen.count(0.0) == 1       # set once, for the shear
    s3 = res.curve["sigma3_pa"]
    assert np.mean(np.abs(s3[1:] - 200.0)) < 0.03 * 200.0
    assert np.max(np.abs(s3[1:] - 200.0)) < 0.10 * 200.0
    st, sb = res.curve["sigma1_pa"][5:], res.curve["sigma1_base_pa"][5:]
    assert np.median(np.abs(st - sb) / st) < 0.05
    assert res.info["inertial_number_median"] < 2 * cfg["biaxial"]["target_inertial_number"]
    # stronger than frictionless disks can be (< 12 deg, the next test); 70 disks sheared to 3 % are no
    # calibration (17.9 deg here, 19.7 with the damping on; the full sample gives 36.3, README "Calibration")
    assert res.analysis["peak_phi_deg"] > 12.0


def test_frictionless_disks_are_much_weaker_than_frictional_ones(frictional):
    _, res = frictional
    smooth = B.biaxial_test(_tiny(friction=0.0, rolling_friction=0.0, bond_normal_strength=0.0,
                                  bond_shear_strength=0.0), 200.0)
    # frictionless disks: a few degrees (geometric interlocking only); 0.5 + rolling: > 20 deg
    assert smooth.analysis["peak_phi_deg"] < 12.0
    assert res.analysis["peak_phi_deg"] > 20.0
    assert res.analysis["peak_phi_deg"] > smooth.analysis["peak_phi_deg"] + 10.0
    # no dilatancy comparison: at ~80 disks and 3 % strain the steepest dilation rate is noise (seeds
    # 1-5, 2026-12-24: frictional 1-25 deg, frictionless 6-19 deg, either one the larger)


def test_cli_run_biaxial_writes_table_curves_and_plot(tmp_path, capsys):
    cfg_file = tmp_path / "tiny.toml"
    cfg_file.write_text(dumps_toml(TINY))
    out = tmp_path / "bx"
    assert main(["run", "biaxial", "--out", str(out), "--config", str(cfg_file), "--confining", "150",
                 "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "peak phi" in text and "150" in text
    summary = json.loads((out / "biaxial.json").read_text())
    assert summary["tests"][0]["sigma3_pa"] == 150.0 and summary["peak"]["n_points"] == 1
    head = (out / "biaxial_curves.csv").read_text().splitlines()
    assert head[0].split(",") == list(B.CURVE_COLUMNS) and len(head) > 20
    assert (out / "biaxial.png").stat().st_size > 1000 and (out / "config.toml").is_file()
    assert main(["info", str(out)]) == 0
    assert capsys.readouterr().out == text            # dem info DIR prints the same table
    assert main(["run", "biaxial", "--out", str(out), "--config", str(cfg_file), "--no-progress"]) == 2
    assert "already holds" in capsys.readouterr().err
    assert main(["run", "--resume", str(out)]) == 2
    assert "not resumable" in capsys.readouterr().err


@pytest.mark.parametrize("override, words", [
    ({"biaxial": {"confining_stresses": []}}, "confining_stresses"),
    ({"biaxial": {"confining_stresses": [100.0, -5.0]}}, "confining_stresses"),
    ({"biaxial": {"material": "wall"}}, "biaxial.material"),
    ({"biaxial": {"residual_from_strain": 0.2}}, "residual_from_strain"),
    ({"biaxial": {"width": 0.001}}, "width"),
    ({"biaxial": {"servo_every_steps": 0}}, "servo_every_steps"),
    ({"biaxial": {"prep_kn": -1.0}}, "prep_kn"),
])
def test_bad_biaxial_configuration_is_refused(override, words):
    with pytest.raises(InputError, match=words):
        load_config(overrides=override)


# ---------------------------------------------------------------- calibration search
def _synthetic_material(monkeypatch, calls):
    """A material whose envelopes are known planes in (mu, mu_r), instead of DEM runs."""
    def fake_series(cfg, material, sigma3_list, progress=None, cache=None):
        mu = cfg["materials"][material]["friction"]
        mur = cfg["materials"][material]["rolling_friction"]
        calls.append((mu, mur))
        peak = 20.0 + 20.0 * mu + 12.0 * mur
        res = 14.0 + 4.0 * mu + 35.0 * mur
        summary = {"peak": {"phi_deg": peak, "cohesion_pa": 0.0}, "residual": {"phi_deg": res, "cohesion_pa": 0.0},
                   "residual_cohesionless": {"phi_deg": res, "cohesion_pa": 0.0},
                   "peak_phi_deg_mean_no_cohesion": peak, "residual_phi_deg_mean_no_cohesion": res,
                   "dilatancy_deg_mean": 10.0,
                   "tests": [{"inertial_number_max": 1e-4, "sigma3_max_rel_error": 0.0}]}
        return [], summary
    monkeypatch.setattr(C, "biaxial_series", fake_series)


def test_calibration_search_finds_the_known_parameters(monkeypatch):
    calls = []
    _synthetic_material(monkeypatch, calls)
    cfg = load_config()
    rep = C.calibrate(cfg, "sand", max_evaluations=20, tolerance_deg=0.2)
    # exact solution of 20 + 20 mu + 12 mur = 36, 14 + 4 mu + 35 mur = 31
    mu, mur = np.linalg.solve([[20.0, 12.0], [4.0, 35.0]], [16.0, 17.0])
    b = rep["best"]
    assert rep["converged"] and abs(b["peak_error_deg"]) <= 0.2 and abs(b["residual_error_deg"]) <= 0.2
    assert b["friction"] == pytest.approx(mu, abs=0.02) and b["rolling_friction"] == pytest.approx(mur, abs=0.01)
    start = (cfg["materials"]["sand"]["friction"], cfg["materials"]["sand"]["rolling_friction"])
    assert len(rep["history"]) == len(calls) <= 20 and calls[0] == start   # starts at the defaults


def test_calibration_reports_a_target_out_of_reach(monkeypatch):
    calls = []
    _synthetic_material(monkeypatch, calls)
    cfg = load_config(overrides={"calibration": {"sand": {"peak_friction_deg": 80.0}}})
    rep = C.calibrate(cfg, "sand", max_evaluations=6, tolerance_deg=0.5)
    assert not rep["converged"] and len(calls) <= 6
    assert rep["best"]["friction"] == pytest.approx(C.MU_RANGE[1]) or rep["stopped_by"] == "budget"
    clay = load_config(overrides={"materials": {"clay": {"density": 1800.0, "kn": 2e5, "friction": 0.2}}})
    with pytest.raises(InputError, match="no calibration targets"):
        C.calibrate(clay, "clay")
    with pytest.raises(InputError, match="max_evaluations"):
        C.calibrate(cfg, "sand", max_evaluations=0)


def test_a_stopped_calibration_keeps_its_finished_evaluations(monkeypatch, tmp_path, capsys):
    # each evaluation is a biaxial series of minutes: dem calibrate writes calibration.csv after every one,
    # so a search killed (here: the third series raises) leaves the first two on disk, and no report
    import csv

    from dem import cli

    calls = []
    _synthetic_material(monkeypatch, calls)
    fake = C.biaxial_series

    def failing_series(cfg, material, sigma3_list, progress=None, cache=None):
        if len(calls) == 2:
            raise KeyboardInterrupt
        return fake(cfg, material, sigma3_list, progress, cache)

    monkeypatch.setattr(C, "biaxial_series", failing_series)
    out = tmp_path / "cal"
    assert cli.main(["calibrate", "sand", "--out", str(out), "--no-progress", "--tolerance-deg", "0.2"]) == 130
    assert "finished evaluations are in" in capsys.readouterr().err
    rows = list(csv.DictReader((out / "calibration.csv").open()))
    assert [(float(r["friction"]), float(r["rolling_friction"])) for r in rows] == \
        [pytest.approx(c, rel=1e-5) for c in calls]
    assert len(rows) == 2 and [int(r["evaluation"]) for r in rows] == [0, 1]
    for r, (mu, mur) in zip(rows, calls):   # the synthetic plane's angles, as the report would have them
        assert float(r["peak_phi_deg"]) == pytest.approx(20.0 + 20.0 * mu + 12.0 * mur, rel=1e-5)
    assert not (out / "calibration.json").exists()
    # a finished search writes the same file whole (the history of the report); the synthetic series has no
    # curves to plot
    monkeypatch.setattr(C, "biaxial_series", fake)
    monkeypatch.setattr(C, "write_biaxial_outputs", lambda *a, **k: None)
    calls.clear()
    out2 = tmp_path / "cal2"
    assert cli.main(["calibrate", "sand", "--out", str(out2), "--no-progress", "--tolerance-deg", "0.2"]) == 0
    rows2 = list(csv.DictReader((out2 / "calibration.csv").open()))
    assert len(rows2) == len(calls) and (out2 / "calibration.json").exists()


def test_calibration_on_several_samples_scores_the_mean_of_their_angles(monkeypatch, tmp_path):
    # one sample's angles move with its packing seed by about the tolerance: the synthetic plane of
    # _synthetic_material plus a per-seed offset (+1.5 / -0.5 deg peak, -1.0 / +2.0 deg residual), so the
    # mean of seeds 1 and 2 is the plane + (0.5, 0.5) deg, and the search must converge on the parameters
    # of that mean (a single seed would converge elsewhere)
    calls = []
    offset = {1: (1.5, -1.0), 2: (-0.5, 2.0)}

    def fake_series(cfg, material, sigma3_list, progress=None, cache=None):
        mu = cfg["materials"][material]["friction"]
        mur = cfg["materials"][material]["rolling_friction"]
        seed = cfg["biaxial"]["seed"]
        calls.append((mu, mur, seed))
        peak = 20.0 + 20.0 * mu + 12.0 * mur + offset[seed][0]
        res = 14.0 + 4.0 * mu + 35.0 * mur + offset[seed][1]
        summary = {"peak": {"phi_deg": peak, "cohesion_pa": float(seed)},
                   "residual": {"phi_deg": res, "cohesion_pa": 0.0},
                   "residual_cohesionless": {"phi_deg": res, "cohesion_pa": 0.0},
                   "peak_phi_deg_mean_no_cohesion": peak, "residual_phi_deg_mean_no_cohesion": res,
                   "dilatancy_deg_mean": 10.0,
                   "tests": [{"inertial_number_max": 1e-4 * seed, "sigma3_max_rel_error": 0.01 * seed}]}
        return [], summary

    monkeypatch.setattr(C, "biaxial_series", fake_series)
    cfg = load_config()
    rep = C.calibrate(cfg, "sand", max_evaluations=20, tolerance_deg=0.2, sample_seeds=[1, 2])
    mu, mur = np.linalg.solve([[20.0, 12.0], [4.0, 35.0]], [16.0 - 0.5, 17.0 - 0.5])
    b = rep["best"]
    assert rep["converged"] and rep["sample_seeds"] == [1, 2]
    assert b["friction"] == pytest.approx(mu, abs=0.02) and b["rolling_friction"] == pytest.approx(mur, abs=0.01)
    # every evaluation ran both samples, each with its own seed, at the same parameters
    assert len(calls) == 2 * len(rep["history"])
    assert [c[2] for c in calls] == [1, 2] * len(rep["history"])
    for h in rep["history"]:
        p1, p2 = h["per_seed"]
        assert (p1["seed"], p2["seed"]) == (1, 2)
        assert p1["peak_phi_deg"] - p2["peak_phi_deg"] == pytest.approx(2.0)
        assert h["peak_phi_deg"] == pytest.approx((p1["peak_phi_deg"] + p2["peak_phi_deg"]) / 2)
        assert h["residual_phi_deg"] == pytest.approx((p1["residual_phi_deg"] + p2["residual_phi_deg"]) / 2)
        assert h["peak_cohesion_pa"] == pytest.approx(1.5)
        # the worst sample's servo error and inertial number, not their mean
        assert h["sigma3_max_rel_error"] == pytest.approx(0.02) and h["inertial_number_max"] == pytest.approx(2e-4)
    # the csv names each sample's angles
    C.write_calibration_history(tmp_path / "c.csv", rep["history"])
    import csv
    row = list(csv.DictReader((tmp_path / "c.csv").open()))[-1]
    assert row["sample_seeds"] == "1;2"
    assert [float(v) for v in row["peak_phi_deg_per_seed"].split(";")] == \
        [pytest.approx(p["peak_phi_deg"], rel=1e-5) for p in rep["history"][-1]["per_seed"]]
    with pytest.raises(InputError, match="sample_seeds"):
        C.calibrate(cfg, "sand", sample_seeds=[1, 1])
    # the CLI passes --sample-seeds through
    from dem import cli
    monkeypatch.setattr(C, "write_biaxial_outputs", lambda *a, **k: None)
    calls.clear()
    out = tmp_path / "cal"
    assert cli.main(["calibrate", "sand", "--out", str(out), "--no-progress", "--tolerance-deg", "0.2",
                     "--sample-seeds", "2,1"]) == 0
    assert json.loads((out / "calibration.json").read_text())["sample_seeds"] == [2, 1]
    assert [c[2] for c in calls[:2]] == [2, 1]
