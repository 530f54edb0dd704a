"""Sandbox scene: packing, configuration, generation (reproducible, layered, trimmed, bonded)."""
import math
import tomllib

import numpy as np
import pytest

from dem import analysis as A
from dem.output import dumps_toml
from dem.scenes import sandbox
from dem.scenes.config import default_config, load_config
from dem.scenes.packing import lattice_packing
from fem_strain.errors import InputError

# a small, soft version of the scene: same layering, 3.5 cm box, a 3 cm wedge;
# kn 10x softer only to allow a 3x larger time step in the tests; the stage-1 rest tolerance pinned at
# the value these tests were written with (the defaults' 0.5 came with kn 1.25e6)
TINY = {"scene": {"scale": 0.25, "box_length": 0.14, "wedge_length": 0.12},
        "materials": {"sand": {"kn": 2e4}, "microbeads": {"kn": 2e4}},
        "settle": {"ke_tol": 1e-5, "vmax_tol": 1e-2, "frictionless_vmax_tol": 0.1}}


@pytest.fixture(scope="module")
def tiny():
    cfg = load_config(overrides=TINY)
    sim, info = sandbox.build_reference(cfg)
    return cfg, sim, info


def test_lattice_packing_never_overlaps_and_is_seeded():
    p, r = lattice_packing((0, 0.05), (0, 0.02), 3e-4, 6e-4, np.random.default_rng(5))
    q, s = lattice_packing((0, 0.05), (0, 0.02), 3e-4, 6e-4, np.random.default_rng(5))
    np.testing.assert_array_equal(p, q)
    np.testing.assert_array_equal(r, s)
    from scipy.spatial import cKDTree
    pairs = cKDTree(p).query_pairs(2 * 6e-4, output_type="ndarray")
    d = np.hypot(*(p[pairs[:, 0]] - p[pairs[:, 1]]).T)
    assert np.all(d >= r[pairs[:, 0]] + r[pairs[:, 1]] - 1e-15)
    assert np.all((r >= 3e-4) & (r <= 6e-4))
    assert p[:, 0].min() - r[np.argmin(p[:, 0])] >= 0 and np.all(p[:, 0] + r <= 0.05)


def test_defaults_round_trip_through_toml_writer():
    cfg = default_config()
    assert tomllib.loads(dumps_toml(cfg)) == cfg


@pytest.mark.parametrize("override, words", [
    ({"scene": {"scale": "big"}}, "scene.scale"),
    ({"scene": {"sclae": 1.0}}, "sclae"),
    ({"scene": {"scale": -1.0}}, "scene.scale"),
    ({"shortening": {"wall_speed": "fast"}}, "wall_speed"),
    ({"scene": {"band_materials": ["sand", "mud"]}}, "mud"),
    ({"engine": {"dt_safety": 3.0}}, "dt_safety"),
    ({"scene": {"scale": 0.01}}, "thinner"),
])
def test_bad_configuration_is_refused_with_the_key(override, words):
    with pytest.raises(InputError, match=words):
        load_config(overrides=override)


def test_cohesion_maps_to_bond_strength():
    cfg = load_config()
    table, index = sandbox.build_materials(cfg)
    d_mean = cfg["scene"]["radius_min"] + cfg["scene"]["radius_max"]
    s, b, w = index["sand"], index["microbeads"], index["wall"]
    assert table.bond_sn[s, s] == pytest.approx(10.0 * d_mean)
    assert table.cohesive[s, b] and not table.cohesive[s, w]
    # base and wall friction 19 deg for every grain, whatever its own friction (the wall's, not the min)
    for grain in (s, b):
        assert table.mu[grain, w] == table.mu[w, grain] == pytest.approx(math.tan(math.radians(19)), abs=1e-3)
        assert table.mu[grain, w] > cfg["materials"]["microbeads"]["friction"]
    assert table.mu[s, b] == min(cfg["materials"]["sand"]["friction"], cfg["materials"]["microbeads"]["friction"])


def test_a_wall_gives_its_own_friction_to_every_grain():
    """The pair rule: min of the two grains' coefficients, a wall's own against any grain (even a grain
    rougher or smoother than it), a frictionless platen frictionless for all."""
    from dem.materials import Material, MaterialTable
    t = MaterialTable([Material("smooth", 1500.0, kn=1e6, friction=0.1, rolling_friction=0.05, restitution=0.5),
                       Material("rough", 1500.0, kn=1e6, friction=0.6, rolling_friction=0.4, restitution=0.5,
                                residual_friction=0.3),
                       Material("wall", 0.0, kn=math.inf, friction=0.35, rolling_friction=0.15, restitution=0.5),
                       Material("platen", 0.0, kn=math.inf, friction=0.0, restitution=0.5)])
    np.testing.assert_array_equal(t.mu, [[0.1, 0.1, 0.35, 0.0], [0.1, 0.6, 0.35, 0.0],
                                         [0.35, 0.35, 0.35, 0.0], [0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(t.mur[:2, 2:], [[0.15, 0.0], [0.15, 0.0]])
    assert t.mu_res[1, 1] == 0.3 and t.mu_res[1, 2] == 0.35 and t.mu_res[0, 1] == 0.1


def test_generation_is_reproducible(tiny):
    cfg, sim, info = tiny
    sim2, info2 = sandbox.build_reference(cfg)
    o1, o2 = np.argsort(sim.state.ids), np.argsort(sim2.state.ids)
    np.testing.assert_array_equal(sim.state.pos[o1], sim2.state.pos[o2])
    np.testing.assert_array_equal(sim.state.attrs["layer"][o1], sim2.state.attrs["layer"][o2])
    assert info["bonds"] == info2["bonds"]


def test_another_seed_gives_another_packing():
    cfg = load_config(overrides={**TINY, "scene": {**TINY["scene"], "seed": 2}})
    from dem.scenes.packing import columns_packing
    geo = sandbox.geometry(cfg)
    p1, _ = columns_packing(geo.length, geo.surface, geo.r_min, geo.r_max, np.random.default_rng(1))
    p2, _ = columns_packing(geo.length, geo.surface, geo.r_min, geo.r_max, np.random.default_rng(2))
    assert p1.shape != p2.shape or not np.array_equal(p1, p2)


def test_layers_and_microbeads_at_their_heights(tiny):
    cfg, sim, info = tiny
    geo = sandbox.geometry(cfg)
    st = sim.state
    d = 2 * geo.r_max
    lay, y = st.attrs["layer"], st.pos[:, 1]
    for k in range(geo.n_bands):  # each band's centres stay within a diameter of [k t, (k+1) t]
        m = lay == k
        assert m.any()
        assert y[m].min() > k * geo.band - d and y[m].max() < (k + 1) * geo.band + d
    _, index = sandbox.build_materials(cfg)
    beads = st.material == index["microbeads"]
    assert np.all(lay[beads] == 1) and np.all(st.material[lay == 1] == index["microbeads"])
    assert abs(np.median(y[beads]) - 1.5 * geo.band) < d
    # flat top of the stack (foreland half): surface at the 3.5 cm x scale mark, within a diameter
    x, top = A.surface_profile(st.pos, st.radius, x_range=(0, geo.length - geo.wedge_length))
    assert abs(np.nanmedian(top) - geo.stack) < d
    # bonds only where both are cohesive and touching: every sand/bead pair, none to walls
    assert info["bonds"] > st.n  # a bonded packing: more than one bond per particle
    assert len(sim.broken_bonds) == 0  # bonds were made at rest, nothing broke yet


def test_wedge_slope_after_trimming(tiny):
    cfg, sim, info = tiny
    geo = sandbox.geometry(cfg)
    fit = A.fit_surface_slope(sim.state.pos, sim.state.radius, geo.length, geo.stack)
    assert abs(fit.slope_deg - 10.0) < 2.0
    # the toe sits where the wedge starts, threshold / tan(10 deg) inside it (a grain's tolerance)
    toe = geo.length - geo.wedge_length + fit.threshold / math.tan(math.radians(10))
    assert abs(fit.toe_x - toe) < 2 * geo.r_max / math.tan(math.radians(10)) * 2


def test_undeformed_reference_has_no_forward_thrusts(tiny):
    cfg, sim, info = tiny
    geo = sandbox.geometry(cfg)
    st = sim.state
    th = A.forward_thrusts(st.pos, st.radius, st.attrs["layer"], geo.length, geo.band)
    assert th.count == 0


def test_settled_reference_is_at_rest(tiny):
    cfg, sim, info = tiny
    g, d = cfg["engine"]["gravity"], 2 * float(sim.state.radius.mean())
    ke_ratio = sim.kinetic_energy() / (sim.state.n * sim.state.mass.mean() * g * d)
    assert ke_ratio < cfg["settle"]["ke_tol"]
    assert 0.7 < info["solid_fraction"] < 0.9  # dense random 2D polydisperse packing


def test_settle_raises_when_not_at_rest():
    cfg = load_config(overrides={**TINY, "settle": {"max_time": 1e-3, "check_every_steps": 10}})
    with pytest.raises(sandbox.SettleError, match="not at rest"):
        sandbox.build_reference(cfg)


def test_auto_wall_speed_hits_the_target_inertial_number():
    cfg = load_config(overrides=TINY)
    v = sandbox.auto_wall_speed(cfg, 0.8)
    geo = sandbox.geometry(cfg)
    i = A.inertial_number(v, geo.wedge_height, geo.r_min + geo.r_max, 1560.0, solid_fraction=0.8)
    assert i == pytest.approx(1e-3)


def test_frictionless_first_gives_a_dense_pack(tiny):
    """Dense packing (issue 11 item 1): the bulk solid fraction reported agrees
    with an independent measurement (grid points covered by a disk), reaches
    0.83 with >= 3.6 contacts per particle, and beats settling with friction."""
    cfg, sim, info = tiny
    assert info["frictionless_first"]
    (x0, x1), (y0, y1) = info["packing_window_m"]
    from scipy.spatial import cKDTree
    h = 2e-5
    gx, gy = np.meshgrid(np.arange(x0, x1, h) + h / 2, np.arange(y0, y1, h) + h / 2)
    pts = np.c_[gx.ravel(), gy.ravel()]
    st = sim.state
    dist, row = cKDTree(st.pos).query(pts, k=4)
    covered = np.any(dist < st.radius[row], axis=1).mean()
    # disks counted whole vs a union area: they differ by the overlaps and the window edge
    assert covered == pytest.approx(info["solid_fraction"], abs=0.015)
    assert info["solid_fraction"] >= 0.83 and info["contacts_per_particle"] >= 3.6
    loose = load_config(overrides={**TINY, "settle": {**TINY["settle"], "frictionless_first": False}})
    _, info2 = sandbox.build_reference(loose)
    assert info2["solid_fraction"] < info["solid_fraction"] - 0.02
    assert info2["contacts_per_particle"] < info["contacts_per_particle"]


def test_bond_break_stretch_makes_bonds_break_at_that_displacement():
    """scene.bond_break_stretch = 0.02: a bonded pair of sand grains pulled apart
    breaks when the stretch reaches 2 % of the mean diameter (the strength is
    unchanged), not at strength / kn as with the contacts' stiffness (1.6e-5 d at kn 1.25e6)."""
    from dem.simulation import Simulation
    from dem.state import ParticleState
    cfg = load_config(overrides={"scene": {"bond_break_stretch": 0.02}})
    table, index = sandbox.build_materials(cfg)
    s = index["sand"]
    d_mean = cfg["scene"]["radius_min"] + cfg["scene"]["radius_max"]
    strength = cfg["scene"]["cohesion"] * d_mean
    assert table.bond_kn[s, s] * 0.02 * d_mean == pytest.approx(strength)
    assert table.bond_ks[s, s] == pytest.approx(table.bond_kn[s, s])
    r = 4.5e-4
    st = ParticleState.create([[0.0, 0.0], [2 * r, 0.0]], r, table.densities, material=s)
    sim = Simulation(st, table, dt=1e-6, local_damping=0.0)
    assert sim.make_bonds() == 1
    m = float(st.mass[0])
    # kinetic energy of the relative motion (m_eff = m / 2, speed 2 v: m v^2) 5x the
    # bond's elastic energy at its strength (its dashpot takes a part)
    v = np.sqrt(5 * strength**2 / (2 * table.bond_kn[s, s]) / m)
    sim.state.vel[:] = [[-v, 0.0], [v, 0.0]]
    d0 = 2 * r
    while sim.bonds.intact[0] and sim.step < 200_000:
        sim.run(10)
    assert not sim.bonds.intact[0] and sim.broken_bonds[0].mode == "tension"
    stretch = np.hypot(*(sim.state.pos[1] - sim.state.pos[0])) - d0
    assert stretch == pytest.approx(0.02 * d_mean, rel=0.05)
    # the default: the contacts' stiffness, a brittle bond (breaks at 1.6e-5 d at kn 1.25e6)
    table0, _ = sandbox.build_materials(load_config())
    assert table0.bond_kn[s, s] == table0.kn[s, s]
    assert strength / table0.bond_kn[s, s] < 1e-4 * d_mean


def test_softer_frictionless_stage_is_stiffened_before_the_real_materials():
    """settle.frictionless_kn: the frictionless fill settles at a 10x softer contact stiffness (a
    sqrt(10)x longer time step, so fewer steps for the same fall), is stiffened back (stage "1b"), and
    the reference has the materials' own stiffness and time step, a pack as dense as the one settled
    stiff all the way, and contact overlaps of the real stiffness: overlap under a given weight goes as
    1 / kn, so an unstiffened soft pack would show ~10x the stiff pack's overlap."""
    from dem.scenes import run as runmod
    # the stage-1 rest criterion and fill estimate these numbers were measured with (the former defaults)
    pinned = {**TINY["settle"], "frictionless_ke_tol": 1e-4, "compaction": 0.62, "frictionless_kn": 0.0}
    stiff = {**TINY, "materials": {"sand": {"kn": 2e5}, "microbeads": {"kn": 2e5}}, "settle": pinned}
    soft = {**stiff, "settle": {**pinned, "frictionless_kn": 2e4}}
    sim0, info0 = sandbox.build_reference(load_config(overrides=stiff))
    sim1, info1 = sandbox.build_reference(load_config(overrides=soft))
    assert info0["settle_kn_frictionless"] is None and info0["settle_steps_stiffening"] == 0
    assert info1["settle_kn_frictionless"] == 2e4 and info1["settle_steps_stiffening"] > 0
    assert info1["settle_steps_1"] < info0["settle_steps_1"]
    assert sim1.dt == sim0.dt and np.all(sim1.materials.kn == sim0.materials.kn)
    for info in (info0, info1):
        assert info["solid_fraction"] >= 0.83 and info["contacts_per_particle"] >= 3.6
    # this tiny scene's packing window holds ~300 disks: its solid fraction moves by 0.035 from seed to
    # seed (seeds 1-5, either stiffness: 0.826-0.861)
    assert info1["solid_fraction"] == pytest.approx(info0["solid_fraction"], abs=0.03)
    geo = sandbox.geometry(load_config(overrides=stiff))
    ov0, ov1 = (runmod.overlap_stats(s, geo, geo.length)["overlap_mean_over_radius_under_wedge"]
                for s in (sim0, sim1))
    assert 0.67 < ov1 / ov0 < 1.5       # seeds 1-5: 0.96-1.27
    # a stiffness at or above the materials' is no soft stage at all
    same = load_config(overrides={**stiff, "settle": {**pinned, "frictionless_kn": 2e5}})
    assert sandbox.settle_kn(same, sandbox.build_materials(same)[0]) is None


def test_settle_criterion_counts_only_from_min_steps():
    """settle(min_steps=N): a pack already at rest is 'settled' at the first check, unless the criterion may
    only count from N steps on; then at the first check at or after N."""
    from dem.simulation import Simulation
    from dem.state import ParticleState
    cfg = load_config()
    table, index = sandbox.build_materials(cfg)
    st = ParticleState.create([[0.0, 0.0], [0.01, 0.0]], 4.5e-4, table.densities, material=index["sand"])
    sim = Simulation(st, table, dt=1e-6, local_damping=0.0)
    every = cfg["settle"]["check_every_steps"]
    assert sandbox.settle(sim, cfg) == every
    assert sandbox.settle(sim, cfg, min_steps=2 * every + 1) == 3 * every
    assert sandbox.settle(sim, cfg, min_steps=2 * every) == 2 * every


def test_stiffened_quarter_scale_pack_closes_before_it_counts_as_at_rest():
    """The defaults' quarter-scale settling (seed 1): right after the stiffening's force jump is damped the
    loose rest criterion is met while the shallow pack still floats apart, and the frictional stage froze
    it at 3.41 contacts per particle; with settle.stiffening_min_time (0.02 s) it closes first and the
    reference has >= 3.6 contacts (the dense-packing target), as dense as before."""
    quarter = load_config(overrides={"scene": {"scale": 0.25}})
    assert quarter["settle"]["stiffening_min_time"] == 0.02
    sim, info = sandbox.build_reference(quarter)
    assert info["settle_steps_stiffening"] >= math.ceil(0.02 / sim.dt)
    sudden = load_config(overrides={"scene": {"scale": 0.25}, "settle": {"stiffening_min_time": 0.0}})
    _, info0 = sandbox.build_reference(sudden)
    assert info0["settle_steps_stiffening"] < info["settle_steps_stiffening"]
    assert info0["contacts_per_particle"] < 3.5
    assert info["contacts_per_particle"] >= 3.6
    assert info["solid_fraction"] == pytest.approx(info0["solid_fraction"], abs=0.01)


def test_frictionless_kn_must_be_a_stiffness():
    for bad in (-1.0, float("nan"), "soft"):
        with pytest.raises(InputError, match="settle.frictionless_kn"):
            load_config(overrides={"settle": {"frictionless_kn": bad}})
        with pytest.raises(InputError, match="settle.stiffening_min_time"):
            load_config(overrides={"settle": {"stiffening_min_time": bad}})
