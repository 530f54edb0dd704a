"""The DEM benchmark scripts' own logic: the rate test's comparison (known answers on synthetic
records), the segment benchmark's re-bonding after stiffening (restored bonds exert no force) and the
dashpot split of a contact's force against the contact law's closed form."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import dashpot_share
import rate_test
import sandbox_segment_speed as seg
import settle_profile
import wall_friction_insitu as wfi
from test_dem_engine import make_sim


def _records(values):
    """values[(factor, seed)] = (slope, thrusts, force) at every stage."""
    return {k: {cm: {"slope_deg": s, "forward_thrusts": t, "wall_force_N_per_m": f} for cm in rate_test.STAGES_CM}
            for k, (s, t, f) in values.items()}


def test_rate_comparison_means_spreads_and_verdicts():
    rec = _records({(1.0, 1): (10.0, 2, 50.0), (1.0, 2): (12.0, 2, 60.0),
                    (0.5, 1): (10.5, 3, 70.0), (0.5, 2): (12.5, 2, 60.0)})
    c = rate_test.compare(rec, [1, 2], [1.0, 0.5])
    slope = c["2cm/slope_deg"]
    assert slope["mean_v1"] == 11.0 and slope["mean_v0.5"] == 11.5 and slope["spread_v1"] == 2.0
    assert slope["change_of_mean_v0.5"] == pytest.approx(0.5) and slope["passes_v0.5"] is True
    assert slope["paired_change_v0.5"] == {"1": pytest.approx(0.5), "2": pytest.approx(0.5)}
    # equal thrust counts at the reference speed: spread 0, and a change of 0.5 fails
    thr = c["6cm/forward_thrusts"]
    assert thr["spread_v1"] == 0 and thr["change_of_mean_v0.5"] == 0.5 and thr["passes_v0.5"] is False
    # change 10 N/m against a spread of 10 N/m: not less than the spread
    assert c["10cm/wall_force_N_per_m"]["passes_v0.5"] is False


def test_rate_comparison_no_verdict_while_a_run_is_missing_a_stage():
    rec = _records({(1.0, 1): (10.0, 2, 50.0), (1.0, 2): (12.0, 2, 60.0), (0.5, 1): (10.0, 2, 50.0)})
    c = rate_test.compare(rec, [1, 2], [1.0, 0.5])
    assert c["2cm/slope_deg"]["passes_v0.5"] is None
    assert c["2cm/slope_deg"]["paired_change_v0.5"] == {"1": 0.0}


def test_no_change_passes_even_with_zero_spread():
    rec = _records({(1.0, 1): (10.0, 2, 50.0), (1.0, 2): (12.0, 2, 60.0),
                    (0.5, 1): (10.0, 2, 50.0), (0.5, 2): (12.0, 2, 60.0)})
    assert rate_test.compare(rec, [1, 2], [1.0, 0.5])["2cm/forward_thrusts"]["passes_v0.5"] is True


def test_rate_report_compares_the_window_mean_of_the_wall_force():
    """Runs that record the window mean are compared on it as on the single value; runs before it
    (no such field) leave its row without a verdict instead of failing."""
    rec = _records({(1.0, 1): (10.0, 2, 50.0), (1.0, 2): (12.0, 2, 60.0),
                    (0.5, 1): (10.0, 2, 40.0), (0.5, 2): (12.0, 2, 70.0)})
    # the means sit between the snapshots' jumps: seeds 4 N/m apart, half speed 1 N/m lower
    means = {(1.0, 1): 55.0, (1.0, 2): 59.0, (0.5, 1): 54.0, (0.5, 2): 58.0}
    for k, m in means.items():
        for cm in rate_test.STAGES_CM:
            rec[k][cm]["wall_force_mean_N_per_m"] = m
    c = rate_test.compare(rec, [1, 2], [1.0, 0.5])
    single, mean = c["2cm/wall_force_N_per_m"], c["2cm/wall_force_mean_N_per_m"]
    assert single["change_of_mean_v0.5"] == 0.0 and single["passes_v0.5"] is True
    assert mean["mean_v1"] == 57.0 and mean["spread_v1"] == 4.0
    assert mean["change_of_mean_v0.5"] == -1.0 and mean["passes_v0.5"] is True
    assert mean["paired_change_v0.5"] == {"1": -1.0, "2": -1.0}
    md = rate_test.markdown(c, {"scale": 1.0, "seeds": [1, 2], "runs": {}}, [1.0, 0.5])
    assert "| 2 cm | wall force, window mean (N/m) | 55.00 / 59.00 | 54.00 / 58.00 | -1.00 / -1.00 | -1.00 | 4.00 | yes |" in md
    old = _records({(1.0, 1): (10.0, 2, 50.0), (1.0, 2): (12.0, 2, 60.0),
                    (0.5, 1): (10.0, 2, 40.0), (0.5, 2): (12.0, 2, 70.0)})
    c = rate_test.compare(old, [1, 2], [1.0, 0.5])
    assert c["2cm/wall_force_mean_N_per_m"]["passes_v0.5"] is None


def test_rebonding_restores_the_checkpoints_bonds_at_zero_force():
    sim = make_sim(n=60, seed=3, bonds=True, gravity=(0.0, 0.0), vel_scale=0.0)
    before = sim.state_dict()
    pairs = seg.intact_bond_pairs(before)
    assert len(pairs) == len(sim.bonds) > 20
    b = sim.bonds
    ids = sim.state.ids
    key = lambda k: (int(ids[b.bi[k]]), int(ids[b.bj[k]]))
    broken = np.arange(len(b)) % 3 == 0   # break a third of them, and move the particles a little
    d0_kept = {key(k): b.d0[k] for k in range(len(b)) if not broken[k]}
    b.intact[broken] = False
    b.break_step[broken] = 7
    b.break_mode[broken] = 1
    sim._sort_bonds()
    sim.state.pos[:] += np.random.default_rng(0).normal(0.0, 1e-6, sim.state.pos.shape)
    assert seg.rebonded(sim, pairs) == int(broken.sum())
    b = sim.bonds
    assert b.intact.all() and sim._bond_active == len(b) and (b.break_step == -1).all()
    assert {key(k) for k in range(len(b))} == pairs
    # a restored bond's rest length is its current length (no force at restoration); the others keep theirs
    d = np.hypot(*(sim.state.pos[b.bj] - sim.state.pos[b.bi]).T)
    for k in range(len(b)):
        assert b.d0[k] == (d0_kept[key(k)] if key(k) in d0_kept else d[k])
        assert key(k) in d0_kept or b.xi[k] == 0.0
    assert seg.rebonded(sim, pairs) == 0


def test_settle_profile_records_every_check_of_both_stages():
    """The settling profile is the settling of build_reference itself (the same steps), with one row
    per check of each stage and the packing measures at the stage-2 steps asked for."""
    from dem.scenes.config import load_config
    cfg = load_config(None)
    cfg["scene"]["scale"] = 0.1
    for m in ("sand", "microbeads"):   # softer than the default: fewer steps, the same bookkeeping
        cfg["materials"][m]["kn"] = 2e5
    rows, info = settle_profile.profile(cfg, 1000)
    every = cfg["settle"]["check_every_steps"]
    for stage, key in ((1, "settle_steps_1"), (2, "settle_steps_2")):
        steps = [r["steps"] for r in rows if r["stage"] == stage]
        assert steps == list(range(every, info[key] + 1, every)), stage
    measured = [r["steps"] for r in rows if "overlap_mean_over_radius_under_wedge" in r]
    assert measured and all(r % 1000 == 0 and r <= info["settle_steps_2"] for r in measured)
    assert all(r["stage"] == 2 for r in rows if "solid_fraction" in r)
    last = [r for r in rows if r["stage"] == 2][-1]
    assert last["ke_ratio"] < cfg["settle"]["ke_tol"] and last["vmax_ratio"] < cfg["settle"]["vmax_tol"]


def test_dashpot_split_of_one_contact_is_the_contact_law():
    """Two disks overlapping by delta, approaching at 2 v and shearing at 2 u: the spring and dashpot
    parts are kn delta, cn 2 v (cn = 2 beta sqrt(m_eff kn)), and cs 2 u below the Coulomb cap."""
    import math

    from dem.materials import Material, MaterialTable, damping_ratio
    from dem.simulation import Simulation
    from dem.state import ParticleState

    r, kn, rho, e, delta, v, u = 5e-4, 1e6, 2500.0, 0.3, 1e-6, 1e-3, 2e-4
    mats = MaterialTable([Material("p", rho, kn=kn, ks_ratio=0.5, friction=10.0, restitution=e)])
    st = ParticleState.create([[0.0, 0.0], [2 * r - delta, 0.0]], r, mats.densities,
                              vel=[[v, -u], [-v, u]])
    sim = Simulation(st, mats)
    parts = dashpot_share.contact_parts(sim)
    assert parts["i"].size == 1
    m_eff = rho * math.pi * r * r / 2
    kp, ksp = mats.kn[0, 0], mats.ks[0, 0]
    beta = float(damping_ratio(e))
    i_is_left = sim.state.pos[parts["i"][0], 0] < sim.state.pos[parts["j"][0], 0]
    sign = 1.0 if i_is_left else -1.0        # t = (-n_y, n_x) flips with n
    assert parts["fn_spring"][0] == pytest.approx(kp * delta, rel=1e-6)
    assert parts["fn_dash"][0] == pytest.approx(2 * beta * math.sqrt(m_eff * kp) * 2 * v, rel=1e-9)
    assert not parts["sliding"][0] and parts["ft_spring"][0] == 0.0   # no tangential history yet
    assert parts["ft_dash"][0] == pytest.approx(sign * 2 * beta * math.sqrt(m_eff * ksp) * 2 * u, rel=1e-9)


def test_rate_report_context_rows_and_chosen_stages():
    """The wall force's window std and the thrusts outside the persistent count are shown with the same
    numbers (means, changes) but never judged; --stages picks the stages compared."""
    rec = {k: {4: {"slope_deg": 9.0, "forward_thrusts": 1, "wall_force_N_per_m": 60.0,
                   "wall_force_std_N_per_m": sd, "forward_thrusts_raw": raw}}
           for k, (sd, raw) in {(1.0, 1): (3.0, 2), (1.0, 2): (5.0, 1), (0.5, 1): (4.0, 2),
                                (0.5, 2): (9.0, 3)}.items()}
    c = rate_test.compare(rec, [1, 2], [1.0, 0.5], stages=(4,))
    assert set(c) == {f"4cm/{k}" for k, _, _ in rate_test.QUANTITIES + rate_test.CONTEXT}
    sd = c["4cm/wall_force_std_N_per_m"]
    assert sd["mean_v1"] == 4.0 and sd["change_of_mean_v0.5"] == 2.5 and sd["passes_v0.5"] is None
    assert c["4cm/forward_thrusts_raw"]["paired_change_v0.5"] == {"1": 0, "2": 2}
    assert c["4cm/slope_deg"]["passes_v0.5"] is True   # no change at all
    md = rate_test.markdown(c, {"scale": 1.0, "seeds": [1, 2], "stages": [4], "runs": {}}, [1.0, 0.5])
    assert "| 4 cm | wall force, window std (N/m) | 3.00 / 5.00 | 4.00 / 9.00 | +1.00 / +4.00 | +2.50 | 2.00 | (context) |" in md
    assert "| 2 cm |" not in md


def test_rate_test_extends_a_shorter_finished_run(tmp_path):
    """--shortening M: a finished run planned for less is not complete for M and is extended with
    `dem run --resume DIR --shortening M`; one planned for M or more is reused or only resumed (runs are
    not cut); a new folder is started with M.  Folders written as `dem run` writes them (config.toml's
    total, metrics.json's snapshots and plan)."""
    import json

    from dem.output import dumps_toml
    from dem.scenes.config import load_config
    short = tmp_path / "s1_v1_seed1"
    short.mkdir()
    cfg = load_config(overrides={"shortening": {"shortening": 0.02, "snapshot_every": 0.01}})
    (short / "config.toml").write_text(dumps_toml(cfg))
    (short / "metrics.json").write_text(json.dumps({"run": {"snapshot_steps": [100, 200]},
                                                    "snapshots": [{}, {}, {}]}))
    assert rate_test.run_total(short) == 0.02
    assert rate_test.complete(short) and rate_test.complete(short, 0.02)
    assert not rate_test.complete(short, 0.06)
    argv = rate_test.command(short, 1.0, 1, tmp_path / "speed.toml", 1, 0.06)
    assert argv[3:5] == ["run", "--resume"] and argv[-2:] == ["--shortening", "0.06"]
    assert "--shortening" not in rate_test.command(short, 1.0, 1, tmp_path / "speed.toml", 1, 0.01)
    assert "--shortening" not in rate_test.command(short, 1.0, 1, tmp_path / "speed.toml", 1)
    new = rate_test.command(tmp_path / "s1_v1_seed2", 1.0, 2, tmp_path / "speed.toml", 1, 0.06)
    assert new[4] == "sandbox" and new[-2:] == ["--shortening", "0.06"]
    assert rate_test.run_total(tmp_path / "s1_v1_seed2") is None


def test_direction_counts_pairs_and_tests_the_seeds_means_by_sign_flips():
    """A shift of one sign in every seed, smaller than the spread: every verdict passes, the direction row shows
    it (all pairs lower, each seed's mean change, the smallest sign-flip p three seeds allow, 2/8).  The verdicts
    are compare's, unchanged."""
    stages = (1, 2, 3)
    base = {1: 10.0, 2: 12.0, 3: 11.0}                  # spread 2 deg at every stage
    shift = {1: -0.5, 2: -0.3, 3: -0.1}                 # lower at half speed, by less than the spread
    rec = {}
    for s, v in base.items():
        rec[(1.0, s)] = {cm: {"slope_deg": v + 0.1 * cm, "forward_thrusts": 1, "wall_force_N_per_m": 50.0 + s}
                         for cm in stages}
        rec[(0.5, s)] = {cm: {"slope_deg": v + 0.1 * cm + shift[s] * cm, "forward_thrusts": 1,
                              "wall_force_N_per_m": 50.0 + s + (1.0 if s == 1 else -1.0)} for cm in stages}
    c = rate_test.compare(rec, [1, 2, 3], [1.0, 0.5], stages)
    assert all(c[f"{cm}cm/slope_deg"]["passes_v0.5"] for cm in stages)
    d = rate_test.direction(rec, [1, 2, 3], [1.0, 0.5], stages)
    sl = d["slope_deg/v0.5"]
    assert (sl["lower"], sl["higher"], sl["equal"], sl["pairs"]) == (9, 0, 0, 9)
    assert {s: v["mean_change"] for s, v in sl["per_seed"].items()} == \
        {"1": pytest.approx(-1.0), "2": pytest.approx(-0.6), "3": pytest.approx(-0.2)}
    assert sl["mean_of_seed_means"] == pytest.approx(-0.6) and sl["sign_flip_p"] == pytest.approx(0.25)
    th = d["forward_thrusts/v0.5"]
    assert (th["lower"], th["higher"], th["equal"]) == (0, 0, 9) and th["sign_flip_p"] == 1.0
    wf = d["wall_force_N_per_m/v0.5"]                   # +1, -1, -1 per seed: no direction
    assert (wf["lower"], wf["higher"]) == (6, 3) and wf["sign_flip_p"] == pytest.approx(1.0)
    # by hand: means +1, -1, -1 -> |mean| 1/3; the sign patterns give |sum| 1 or 3, all >= 1
    assert "wall_force_mean_N_per_m/v0.5" in d and d["wall_force_mean_N_per_m/v0.5"]["pairs"] == 0
    # a missing stage in one run drops that pair only
    del rec[(0.5, 3)][2]
    sl = rate_test.direction(rec, [1, 2, 3], [1.0, 0.5], stages)["slope_deg/v0.5"]
    assert sl["pairs"] == 8 and sl["per_seed"]["3"]["stages"] == 2
    assert sl["per_seed"]["3"]["mean_change"] == pytest.approx(-0.2)   # (-0.1 - 0.3) / 2


def test_chance_failure_fraction_matches_the_two_seed_closed_form():
    """Two seeds, no effect, independent realisations: the change of the mean is N(0, 1) and the spread
    |A1 - A2| ~ |N(0, 2)| independent of it, so P(fail) = P(|Z1| >= sqrt 2 |Z2|) = (2/pi) atan(1/sqrt 2)."""
    import math
    exact = 2 / math.pi * math.atan(1 / math.sqrt(2))
    assert rate_test.chance_failure_fraction(2, 0.0, 200_000) == pytest.approx(exact, abs=0.005)
    three = [rate_test.chance_failure_fraction(3, r, 100_000) for r in (0.0, 0.5, 0.9)]
    assert 0.12 < three[0] < 0.17 and three[0] > three[1] > three[2]   # pairing makes chance failures rarer
    assert rate_test.chance_failure_fraction(5, 0.0, 100_000) < three[0]
    with pytest.raises(ValueError, match="n_seeds"):
        rate_test.chance_failure_fraction(1)
    with pytest.raises(ValueError, match="rho"):
        rate_test.chance_failure_fraction(3, 1.0)


def test_rate_report_on_run_folders_has_the_direction_table(tmp_path):
    """rate_test.py --only-existing on folders holding what `dem run` writes (config.toml, metrics.json with
    the snapshot records the comparison reads): the verdict table as before, the failed-cell count, the chance
    level and the direction rows, in rate_test.md and rate_test.json."""
    import json

    from dem.output import dumps_toml
    from dem.scenes.config import load_config
    cfg = dumps_toml(load_config(overrides={"shortening": {"shortening": 0.02, "snapshot_every": 0.01}}))
    slope = {(1.0, 1): 9.0, (1.0, 2): 10.0, (1.0, 3): 11.0, (0.5, 1): 8.5, (0.5, 2): 9.8, (0.5, 3): 10.9}
    for (f, s), v in slope.items():
        d = tmp_path / rate_test.run_name(1.0, f, s)
        d.mkdir()
        (d / "config.toml").write_text(cfg)
        snaps = [{"file": "reference.dump", "shortening_m": 0.0}] + [
            {"file": f"snapshot_000{cm}.dump", "shortening_m": cm / 100, "surface_slope_deg": v - 0.1 * cm,
             "n_forward_thrusts": 0, "wall_force_x_N_per_m": 60.0 + s, "wall_force_x_mean_N_per_m": 58.0 + s,
             "decollement_uplift_max_fullsize_m": 0.002} for cm in (1, 2)]
        (d / "metrics.json").write_text(json.dumps({"run": {"snapshot_steps": [100, 200], "scale": 1.0,
                                                            "box_length_m": 0.35, "solid_fraction": 0.84},
                                                    "snapshots": snaps}))
    rate_test.main(["--seeds", "1", "2", "3", "--runs", str(tmp_path), "--only-existing", "--stages", "1", "2",
                    "--out", str(tmp_path / "report")])
    md = (tmp_path / "report" / "rate_test.md").read_text()
    assert "| 2 cm | surface slope (deg) | 8.80 / 9.80 / 10.80 | 8.30 / 9.60 / 10.70 | -0.50 / -0.20 / -0.10 | " \
           "-0.27 | 2.00 | yes |" in md
    assert "Cells judged: 8, failed: 0." in md and "fails by chance in 14." in md
    assert "| surface slope (deg) | 6 / 0 / 0 of 6 | 1: -0.50 (2) / 2: -0.20 (2) / 3: -0.10 (2) | -0.27 | 0.25 |" \
        in md
    assert "| persistent forward thrusts | 0 / 0 / 6 of 6 |" in md
    meta = json.loads((tmp_path / "report" / "rate_test.json").read_text())["meta"]
    assert meta["direction"]["slope_deg/v0.5"]["lower"] == 6
    assert meta["chance_failure"]["n_seeds"] == 3 and 0.12 < meta["chance_failure"]["rho_0"] < 0.17


# ------------------------------------------------------------- the wall friction a run mobilises
def test_insitu_wall_contacts_sum_to_the_engines_wall_forces():
    # serial twin: the script's per-contact readout of a state dict, summed, is Simulation.wall_forces
    sim = make_sim(60, seed=3)
    sim.run(20000)
    sd = sim.state_dict()
    total = sim.wall_forces()
    touching = 0
    for k, name in enumerate(sim.walls.names):
        c = wfi.wall_contacts(sd, name)
        touching += c["i"].size > 0
        assert [c["fx"].sum(), c["fy"].sum()] == pytest.approx(list(total[k]), rel=1e-9, abs=1e-12)
        assert np.all(np.abs(c["ft"]) <= c["mu"] * c["fn"] * (1 + 1e-9) + 1e-12)
    assert touching >= 2 and wfi.wall_contacts(sd, "base")["i"].size > 3


def test_insitu_base_friction_of_blocks_dragged_over_the_base_is_the_contact_friction():
    # a dragged plane: non-rotating disks (blocks) on a base moving at +v, held by a frictionless stop
    # ahead of them; every base contact slides, so sum Fx / sum Fn on the base is the wall's friction
    # (Coulomb), the contacts sit at the cap and the grains stay (vx << v)
    from dem.materials import Material, MaterialTable
    from dem.simulation import Simulation
    from dem.state import ParticleState
    from dem.walls import Wall, WallSet
    mu, r = 0.344, 5e-4
    mats = MaterialTable([Material("sand", 1560.0, kn=1e6, friction=0.5, restitution=0.5),
                          Material("wall", 0.0, kn=np.inf, friction=mu, restitution=0.5),
                          Material("stop", 0.0, kn=np.inf, friction=0.0, restitution=0.5)])
    n = 6
    pos = np.column_stack([np.arange(n) * 2.02 * r, np.full(n, r * 0.999)])
    st = ParticleState.create(pos, r, mats.densities)
    st.inertia[:] = np.inf
    x_stop = pos[-1, 0] + r * 1.001
    walls = WallSet([Wall((-1.0, 0.0), (1.0, 0.0), 1, velocity=(0.01, 0.0), name="base"),
                     Wall((x_stop, 0.0), (x_stop, 0.01), 2, name="mobile")])
    sim = Simulation(st, mats, walls, gravity=(0.0, -9.81), local_damping=0.0)
    sim.run(int(0.05 / sim.dt))
    c = wfi.wall_contacts(sim.state_dict(), "base")
    assert c["i"].size == n
    # the base drags the grains toward +x, so they pull it back toward -x
    assert c["fx"].sum() / c["fn"].sum() == pytest.approx(-mu, rel=1e-3)
    assert np.all(np.abs(c["ft"]) >= 0.99 * mu * c["fn"])
    assert np.all(np.abs(c["vx"]) < 1e-3 * 0.01)


def test_band_displacements_read_each_bands_motion_per_unit_of_wall_displacement(tmp_path):
    # two synthetic dumps: band L moves by (L + 1) / 4 of the wall's displacement everywhere
    from fem_strain import Snapshot, write_snapshot
    rng = np.random.default_rng(0)
    n = 4000
    x = rng.uniform(0.05, 0.25, n)
    layer = rng.integers(0, 4, n)
    y = layer * 0.005 + rng.uniform(0.0003, 0.0047, n)
    ids = rng.permutation(n) + 10
    du = -0.01
    a = Snapshot(np.column_stack([x, y]), ids=ids, attrs={"layer": layer})
    moved = np.column_stack([x + du * (layer + 1) / 4.0, y])
    order = rng.permutation(n)       # the second dump in another particle order
    b = Snapshot(moved[order], ids=ids[order], attrs={"layer": layer[order]})
    write_snapshot(a, tmp_path / "a.dump")
    write_snapshot(b, tmp_path / "b.dump")
    rows = wfi.band_displacements(tmp_path, "a.dump", "b.dump", 0.25, 0.25 + du, 0.02)
    full = [row for row in rows if row["band0"] is not None]
    assert len(full) >= 8
    for row in full:
        for L in range(4):
            assert row[f"band{L}"] == pytest.approx((L + 1) / 4.0, rel=1e-9)
        assert row["base_row"] == pytest.approx(0.25, rel=1e-9)
    # band 2 moves 0.75 of the wall: a third slip on the base, none inside band 0, a third in the microbeads
    det = wfi.detachment(rows)
    assert det["bins"] == len(full)
    assert [det["basal_slip"], det["shear_in_band0"], det["shear_in_microbeads"], det["shear_band1_to_band2"]] == \
        pytest.approx([1 / 3, 0.0, 1 / 3, 1 / 3], abs=1e-9)


def test_calibration_points_scores_each_point_as_calibrate_and_compacts_once():
    # the synthetic plane of test_dem_biaxial (peak 20 + 20 mu + 12 mur, residual 14 + 4 mu + 35 mur) plus a
    # per-seed offset: every point's record is the mean over the samples, and every series of every point
    # gets the same compaction cache (one compaction per sample and stress for all points)
    import calibration_points as cp
    from dem.scenes import calibrate as C
    from dem.scenes.config import load_config
    seen = []

    def fake_series(cfg, material, sigma3_list, progress=None, cache=None):
        mu = cfg["materials"][material]["friction"]
        mur = cfg["materials"][material]["rolling_friction"]
        off = {1: 1.0, 2: -3.0}[cfg["biaxial"]["seed"]]
        seen.append((mu, mur, cfg["biaxial"]["seed"], id(cache)))
        peak, res = 20.0 + 20.0 * mu + 12.0 * mur + off, 14.0 + 4.0 * mu + 35.0 * mur - off
        summary = {"peak": {"phi_deg": peak, "cohesion_pa": 0.0}, "residual": {"phi_deg": res, "cohesion_pa": 0.0},
                   "residual_cohesionless": {"phi_deg": res, "cohesion_pa": 0.0},
                   "peak_phi_deg_mean_no_cohesion": peak, "residual_phi_deg_mean_no_cohesion": res,
                   "dilatancy_deg_mean": 10.0, "tests": [{"inertial_number_max": 1e-4, "sigma3_max_rel_error": 0.0}]}
        return [], summary

    mp = pytest.MonkeyPatch()
    mp.setattr(C, "biaxial_series", fake_series)
    try:
        rows = cp.evaluate_points(load_config(), "sand", [(0.3, 0.5), (0.2, 0.1)], [1, 2], log=lambda m: None)
    finally:
        mp.undo()
    assert [(s[0], s[1], s[2]) for s in seen] == [(0.3, 0.5, 1), (0.3, 0.5, 2), (0.2, 0.1, 1), (0.2, 0.1, 2)]
    assert len({s[3] for s in seen}) == 1
    for row, (mu, mur) in zip(rows, [(0.3, 0.5), (0.2, 0.1)]):
        assert row["peak_phi_deg"] == pytest.approx(20.0 + 20.0 * mu + 12.0 * mur - 1.0)
        assert row["residual_phi_deg"] == pytest.approx(14.0 + 4.0 * mu + 35.0 * mur + 1.0)
        assert row["peak_error_deg"] == pytest.approx(row["peak_phi_deg"] - 36.0)
    assert [r["evaluation"] for r in rows] == [0, 1]


def test_compare_two_run_sets_reads_each_seed_folder(tmp_path):
    """rate_test --compare REF OTHER: two sets of seedN/ run folders at one speed, judged by the rate test's
    criterion (a change of the mean under REF's seed spread passes), labelled in the report; nothing runs."""
    def write_set(name, slopes):
        for seed, slope in slopes.items():
            d = tmp_path / name / f"seed{seed}"
            d.mkdir(parents=True)
            snaps = [{"shortening_m": cm / 100, "file": f"snapshot_{cm:04d}.dump", "surface_slope_deg": slope + cm,
                      "wedge_length_m": 0.2, "n_forward_thrusts": 1, "wall_force_x_N_per_m": 80.0,
                      "wedge_height_m": 0.06, "decollement_uplift_max_fullsize_m": 0.005,
                      "wall_displacement_m": cm / 100} for cm in (0, 2, 6, 10)]
            (d / "config.toml").write_text("")      # the defaults (the sand's density)
            (d / "metrics.json").write_text(json.dumps(
                {"run": {"scale": 1.0, "solid_fraction": 0.84, "box_length_m": 0.35, "snapshot_steps": [1, 2, 3],
                         "particles": 16800}, "snapshots": snaps}))
    write_set("former", {1: 6.0, 2: 8.0, 3: 7.0})     # spread 2.0 at every stage
    write_set("new", {1: 6.5, 2: 7.5, 3: 9.0})        # mean +0.67: passes
    out = tmp_path / "report"
    cmp = rate_test.main(["--compare", str(tmp_path / "former"), str(tmp_path / "new"), "--labels",
                          "former settling", "new settling", "--out", str(out)])
    row = cmp["6cm/slope_deg"]
    assert row["per_seed"]["2.0"] == {"1": 12.5, "2": 13.5, "3": 15.0}
    assert row["spread_v1"] == pytest.approx(2.0) and row["change_of_mean_v2"] == pytest.approx(2 / 3)
    assert row["passes_v2"] is True
    md = (out / "comparison.md").read_text()
    assert "former settling" in md and "new settling" in md and "x0.5" not in md
    assert json.loads((out / "comparison.json").read_text())["meta"]["sets"]["new settling"].endswith("new")
    with pytest.raises(SystemExit, match="holds no metrics.json"):
        rate_test.main(["--compare", str(tmp_path / "former"), str(tmp_path / "missing")])
