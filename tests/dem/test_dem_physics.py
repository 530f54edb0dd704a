"""DEM physics against closed forms and physical laws (each test can fail).

Units SI; disks of unit thickness.  Closed forms used:
* restitution of a linear spring-dashpot: e for beta = -ln e / sqrt(pi^2 + ln^2 e);
* static overlap on a rigid base: m g / k_n;
* block (rotation suppressed) on an incline: slides iff tan(theta) > mu, then
  a = g (sin theta - mu cos theta);  free disk: rolls without slipping iff
  tan(theta) < 3 mu (I = m r^2 / 2), a = (2/3) g sin theta, else slides;
* bond breaks when its spring force reaches the strength.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from dem.materials import Material, MaterialTable
from dem.simulation import Simulation, SimulationError
from dem.state import ParticleState
from dem.walls import Wall, WallSet, box_walls

G = 9.81
R = 5e-4
KN = 1e6
RHO = 2500.0
M = RHO * math.pi * R * R


def table(e=0.5, mu=0.5, wall_mu=None, **kw):
    return MaterialTable([Material("p", RHO, kn=KN, friction=mu, restitution=e, **kw),
                          Material("wall", 0.0, kn=np.inf, friction=mu if wall_mu is None else wall_mu,
                                   restitution=e)])


def base(length=1.0):
    return WallSet([Wall((-length, 0.0), (length, 0.0), 1, name="base")])


# ------------------------------------------------------------------ collisions
@pytest.mark.parametrize("e", [0.5, 0.9])
def test_head_on_collision_restitution(e):
    mats = table(e=e)
    v = 0.1
    st = ParticleState.create([[0, 0], [2 * R + 1e-5, 0]], R, mats.densities, vel=[[v, 0], [-v, 0]])
    probe = Simulation(st.copy(), mats, local_damping=0.0)
    # one tenth of the default step so that the contact (about 20 steps at the
    # default) is resolved well enough for a 1 % check
    sim = Simulation(st, mats, local_damping=0.0, dt=0.1 * probe.dt)
    tc = math.pi * math.sqrt((M / 2) / mats.kn[0, 0])
    sim.run(int((1e-5 / (2 * v) + 3 * tc) / sim.dt))
    o = np.argsort(sim.state.ids)
    vel = sim.state.vel[o]
    assert sim.contacts_per_particle() == 0          # separated again
    e_meas = (vel[1, 0] - vel[0, 0]) / (2 * v)
    assert abs(e_meas - e) < 0.01 * e, e_meas
    assert abs(vel.sum(axis=0)).max() < 1e-15        # momentum


@pytest.mark.parametrize("during", [False, True])
def test_dashpots_switched_off_in_a_running_simulation_give_elastic_rebound(during):
    """set_materials(with_restitution(1)) removes the dashpots: the head-on collision of the test
    above rebounds with e = 1 instead of 0.3 (switched before the contact, or half-way through it:
    then the pair's dashpot acted in the compression only, so 0.3 < e < 1), and the table is part of
    the state (a checkpoint carries it)."""
    mats = table(e=0.3)
    v = 0.1
    st = ParticleState.create([[0, 0], [2 * R + 1e-5, 0]], R, mats.densities, vel=[[v, 0], [-v, 0]])
    probe = Simulation(st.copy(), mats, local_damping=0.0)
    sim = Simulation(st, mats, local_damping=0.0, dt=0.1 * probe.dt)
    tc = math.pi * math.sqrt((M / 2) / mats.kn[0, 0])
    reach = int(1e-5 / (2 * v) / sim.dt)
    sim.run(reach + (int(0.4 * tc / sim.dt) if during else 0))
    sim.set_materials(mats.with_restitution(1.0))
    assert sim.materials.beta.max() == 0.0
    sim = Simulation.from_state_dict(sim.state_dict())          # the switch survives a checkpoint
    sim.run(int(3 * tc / sim.dt))
    o = np.argsort(sim.state.ids)
    vel = sim.state.vel[o]
    assert sim.contacts_per_particle() == 0
    e_meas = (vel[1, 0] - vel[0, 0]) / (2 * v)
    if during:
        assert 0.35 < e_meas < 0.95, e_meas
    else:
        assert abs(e_meas - 1.0) < 0.01, e_meas


def test_set_materials_refuses_another_stiffness_or_density():
    mats = table(e=0.3)
    st = ParticleState.create([[0, 0], [3 * R, 0]], R, mats.densities)
    sim = Simulation(st, mats, base())
    with pytest.raises(ValueError, match="kn"):
        sim.set_materials(MaterialTable([Material("p", RHO, kn=2 * KN), Material("wall", 0.0, kn=np.inf)]))
    with pytest.raises(ValueError, match="densities"):
        sim.set_materials(MaterialTable([Material("p", 2 * RHO, kn=KN), Material("wall", 0.0, kn=np.inf)]))
    with pytest.raises(ValueError, match="materials"):
        sim.set_materials(MaterialTable([Material("p", RHO, kn=KN)]))


def test_elastic_stack_has_no_energy_drift():
    """Undamped (e = 1) stack of three disks on the base oscillating about
    equilibrium, always in contact, 1e5 steps.  The leapfrog energy
    E_n = 1/2 v_{n-1/2} M v_{n+1/2} + U(x_n) of a linear system has no drift;
    measured relative to the oscillation energy E - E_equilibrium."""
    mats = table(e=1.0)
    kp = mats.kn[0, 0]
    # static equilibrium overlaps: 3 m g / kn (base), 2 m g / kp, m g / kp
    ov = np.array([3 * M * G / KN, 2 * M * G / kp, M * G / kp])
    yeq = np.cumsum(np.r_[R - ov[0], 2 * R - ov[1:]])
    y = np.cumsum(np.r_[R - 1.2 * ov[0], 2 * R - np.array([0.8, 1.1]) * ov[1:]])
    st = ParticleState.create(np.c_[np.zeros(3), y], R, mats.densities)
    sim = Simulation(st, mats, base(), gravity=(0, -G), local_damping=0.0)

    def energy(vm, vp, x):
        over = np.r_[R - x[0, 1], 2 * R - np.diff(x[:, 1])]
        assert np.all(over > 0), "the stack must stay in contact"
        return (0.5 * M * np.sum(vm * vp) + M * G * x[:, 1].sum()
                + 0.5 * KN * over[0] ** 2 + 0.5 * kp * np.sum(over[1:] ** 2))

    def e_now():
        x, vm = sim.state.pos.copy(), sim.state.vel.copy()
        sim.run(1)
        return energy(vm, sim.state.vel, x)

    e_eq = M * G * yeq.sum() + 0.5 * KN * ov[0] ** 2 + 0.5 * kp * np.sum(ov[1:] ** 2)
    e0 = e_now()
    assert e0 - e_eq > 0
    for _ in range(10):
        sim.run(10_000 - 1)
        e1 = e_now()
        assert abs(e1 - e0) < 1e-6 * (e0 - e_eq), (e1 - e0) / (e0 - e_eq)
    assert sim.step >= 100_000


# ---------------------------------------------------------------------- statics
def test_disk_resting_on_base_overlap_is_mg_over_kn():
    mats = table()
    st = ParticleState.create([[0.0, R * 1.01]], R, mats.densities)
    sim = Simulation(st, mats, base(), gravity=(0, -G), local_damping=0.7)
    sim.run(20_000)
    overlap = R - sim.state.pos[0, 1]
    assert abs(overlap / (M * G / KN) - 1) < 0.01, overlap / (M * G / KN)
    assert sim.kinetic_energy() < 1e-12 * M * G * R


def _incline(theta_deg, mu, rotate, t_end=0.05):
    """A disk on a rigid flat base with gravity tilted by theta (the same as an
    incline).  Returns displacement along the slope, slip velocity and speed."""
    mats = table(e=0.5, mu=mu)
    th = math.radians(theta_deg)
    st = ParticleState.create([[0.0, R - M * G * math.cos(th) / KN]], R, mats.densities)
    if not rotate:
        st.inertia[:] = np.inf        # rotation suppressed: a sliding block
    sim = Simulation(st, mats, base(), gravity=(G * math.sin(th), -G * math.cos(th)), local_damping=0.0)
    x0 = sim.state.pos[0, 0]
    sim.run(int(t_end / sim.dt))
    v = sim.state.vel[0, 0]
    slip = v + sim.state.omega[0] * R   # contact point velocity
    return sim.state.pos[0, 0] - x0, slip, v, sim.time


@pytest.mark.parametrize("mu", [0.3, 0.5])
def test_block_slides_when_slope_exceeds_atan_mu(mu):
    crit = math.degrees(math.atan(mu))
    # one degree below: it sticks (only the elastic shear deflection, << radius)
    dx, slip, v, t = _incline(crit - 1.0, mu, rotate=False)
    assert abs(dx) < 1e-3 * R and abs(v) < 1e-3
    # one degree above: it slides with a = g (sin - mu cos)
    th = math.radians(crit + 1.0)
    dx, slip, v, t = _incline(crit + 1.0, mu, rotate=False)
    a = G * (math.sin(th) - mu * math.cos(th))
    assert abs(v / (a * t) - 1) < 0.03, v / (a * t)


def test_free_disk_rolls_below_atan_3mu_and_slides_above():
    mu = 0.2
    crit = math.degrees(math.atan(3 * mu))
    th = math.radians(crit - 1.0)
    dx, slip, v, t = _incline(crit - 1.0, mu, rotate=True)
    assert abs(v / (2 / 3 * G * math.sin(th) * t) - 1) < 0.01
    assert abs(slip) < 1e-3 * abs(v)
    th = math.radians(crit + 1.0)
    dx, slip, v, t = _incline(crit + 1.0, mu, rotate=True)
    assert abs(v / (G * (math.sin(th) - mu * math.cos(th)) * t) - 1) < 0.03
    assert slip > 0.05 * v


# ------------------------------------------------------------------------ bonds
def _bonded_pair(vel, strength_n, strength_s, gap=1e-6, dt_factor=0.05, rotate=True):
    mats = MaterialTable([Material("c", RHO, kn=KN, friction=0.5, restitution=1.0,
                                   bond_normal_strength=strength_n, bond_shear_strength=strength_s)])
    st = ParticleState.create([[0, 0], [2 * R + gap, 0]], R, mats.densities, vel=vel)
    if not rotate:
        st.inertia[:] = np.inf
    probe = Simulation(st.copy(), mats, local_damping=0.0)
    sim = Simulation(st, mats, local_damping=0.0, dt=dt_factor * probe.dt)
    assert sim.make_bonds(tolerance=0.01) == 1
    return sim, mats


def test_bonded_pair_breaks_in_tension_at_its_strength():
    s_n = 2.0   # N per m of thickness
    kb = MaterialTable([Material("c", RHO, kn=KN)]).kn[0, 0]
    # enough kinetic energy to reach the strength: 1/2 m_eff (2v)^2 > S^2 / (2 kb)
    v = 1.2 * s_n / math.sqrt(kb * M / 2) / 2
    sim, mats = _bonded_pair([[-v, 0], [v, 0]], s_n, 1e3 * s_n)
    b = sim.bonds
    kbn = mats.bond_kn[0, 0]
    last = None
    for _ in range(200_000):
        d_before = np.hypot(*(sim.state.pos[1] - sim.state.pos[0]))
        sim.run(1)
        if not b.intact[0]:
            break
        last = kbn * (d_before - b.d0[0])   # tensile force carried in this step
    else:
        pytest.fail("bond never broke")
    f_break = kbn * (d_before - b.d0[0])
    assert last < s_n <= f_break
    assert (f_break - s_n) < 0.01 * s_n and (s_n - last) < 0.01 * s_n
    assert len(sim.broken_bonds) == 1 and sim.broken_bonds[0].mode == "tension"
    assert sim.broken_bonds[0].step == sim.step
    assert abs(sim.broken_bonds[0].x - np.mean(sim.state.pos[:, 0])) < R


def test_bonded_pair_breaks_in_shear_at_its_strength():
    s_s = 1.0
    v = 0.03    # kinetic energy 2.5x the shear spring energy at the strength
    # rotation suppressed so that the relative motion all goes into shear
    sim, mats = _bonded_pair([[0, -v], [0, v]], 1e3 * s_s, s_s, dt_factor=0.02, rotate=False)
    b = sim.bonds
    kbs = mats.bond_ks[0, 0]
    seen = []
    for _ in range(200_000):
        sim.run(1)
        if not b.intact[0]:
            break
        seen.append(abs(kbs * b.xi[0]))
    else:
        pytest.fail("bond never broke")
    assert max(seen) < s_s and max(seen) > 0.99 * s_s
    assert sim.broken_bonds[0].mode == "shear"


# ------------------------------------------------------------------- stiffness
def _settle(kn, seed, n=72, nx=12, t_end=0.2):
    rng = np.random.default_rng(seed)
    r = rng.uniform(3e-4, 6e-4, n)
    w = nx * 1.2e-3
    k = np.arange(n)
    pos = np.c_[(k % nx + 0.5) * 1.2e-3, (k // nx + 0.5) * 1.2e-3] + rng.uniform(-5e-5, 5e-5, (n, 2))
    mats = MaterialTable([Material("s", RHO, kn=kn, friction=0.5, restitution=0.5),
                          Material("w", 0, kn=np.inf, friction=0.5)])
    sim = Simulation(ParticleState.create(pos, r, mats.densities), mats, box_walls(0, w, 0, 0.1, 1),
                     gravity=(0, -G))
    sim.run(int(round(t_end / sim.dt)))
    st = sim.state
    cnt = sim.contact_counts()
    top = np.sort(st.pos[:, 1] + st.radius)[-nx:].mean()
    phi = np.sum(np.pi * st.radius**2) / (top * w)
    ke = sim.kinetic_energy() / (st.mass.sum() * G * 1e-3)
    return sim.dt, phi, cnt[cnt >= 2].mean(), ke


def test_stiffness_x1e4_gives_100x_smaller_dt_and_the_same_packing():
    """72 disks (r 0.3-0.6 mm) settled 0.2 s under gravity with local damping.
    Soft: m g / (kn r) = 1e-3; stiff: 1e-7.  Tolerances: packing fraction 0.02
    and coordination (particles with >= 2 contacts) 0.3, about the spread
    between seeds of the soft packing (0.71-0.73 and 2.9-3.0)."""
    kn = M * G / (1e-3 * 4.5e-4)
    dt1, phi1, z1, ke1 = _settle(kn, seed=1)
    dt2, phi2, z2, ke2 = _settle(kn * 1e4, seed=1)
    assert dt1 / dt2 == pytest.approx(100.0, rel=1e-12)
    assert ke1 < 1e-5 and ke2 < 1e-3                 # settled (relative to m g 1 mm)
    assert abs(phi1 - phi2) < 0.02, (phi1, phi2)
    assert abs(z1 - z2) < 0.3, (z1, z2)


def test_unstable_user_time_step_is_refused():
    mats = table()
    st = ParticleState.create([[0, 0], [2 * R, 0]], R, mats.densities)
    limit = 2 * math.sqrt(M / mats.kn[0, 0])
    Simulation(st.copy(), mats, dt=0.99 * limit)
    with pytest.raises(ValueError, match="stable limit") as ei:
        Simulation(st.copy(), mats, dt=1.01 * limit)
    assert f"{limit:.6g}" in str(ei.value)


def test_instability_stops_with_simulation_error_naming_step_and_particle():
    """A dense, compressed packing with a user dt just below the single-contact
    limit blows up; the run stops with SimulationError before any callback sees
    the bad state."""
    rng = np.random.default_rng(0)
    n = 100
    k = np.arange(n)
    pos = np.c_[(k % 10) * 0.998e-3, (k // 10) * 0.998e-3]     # 2 um overlaps
    mats = table(e=1.0)
    st = ParticleState.create(pos, R, mats.densities, ids=k + 1000, vel=rng.normal(0, 1e-3, (n, 2)))
    Simulation(st.copy(), mats, local_damping=0.0).run(2000)    # stable at the default dt
    limit = 2 * math.sqrt(M / mats.kn[0, 0])
    sim = Simulation(st, mats, local_damping=0.0, dt=0.98 * limit)
    seen = []

    def cb(s):
        assert np.all(np.isfinite(s.state.vel)) and np.abs(s.state.vel).max() <= s.max_speed
        seen.append(s.step)

    with pytest.raises(SimulationError) as ei:
        sim.run(10_000, callback=cb)
    err = ei.value
    assert isinstance(err, RuntimeError)
    assert err.step == sim.step and f"step {err.step}" in str(err)
    assert err.particle_id in set(range(1000, 1100)) and f"particle id {err.particle_id}" in str(err)
    assert seen and seen[-1] == err.step - 1


def test_nan_stops_with_simulation_error():
    mats = table()
    st = ParticleState.create([[0, 0], [3 * R, 0], [6 * R, 0]], R, mats.densities, ids=[7, 8, 9])
    sim = Simulation(st, mats, local_damping=0.0)
    sim.run(3)
    row = int(np.flatnonzero(sim.state.ids == 8)[0])
    sim.state.vel[row, 1] = np.nan
    with pytest.raises(SimulationError, match="step 4: particle id 8") as ei:
        sim.run(5)
    assert ei.value.reason == "nan"


# ------------------------------------------------------------------ wall forces
def test_wall_forces_of_a_pile_at_rest_balance_its_weight():
    """72 disks settled in a box: the base and side walls together carry the
    weight (Newton's third law, static equilibrium: sum Fy = -M g), the side
    walls push outward equally (sum Fx = 0) and the base alone carries the
    weight less the side walls' friction (Janssen)."""
    rng = np.random.default_rng(3)
    n, nx = 72, 12
    r = rng.uniform(3e-4, 6e-4, n)
    w = nx * 1.2e-3
    k = np.arange(n)
    pos = np.c_[(k % nx + 0.5) * 1.2e-3, (k // nx + 0.5) * 1.2e-3] + rng.uniform(-5e-5, 5e-5, (n, 2))
    mats = MaterialTable([Material("s", RHO, kn=1e5, friction=0.5, restitution=0.5),
                          Material("w", 0, kn=np.inf, friction=0.5)])
    sim = Simulation(ParticleState.create(pos, r, mats.densities), mats, box_walls(0, w, 0, 0.1, 1),
                     gravity=(0, -G))
    sim.run(int(round(0.3 / sim.dt)))
    weight = float(sim.state.mass.sum()) * G
    f = {k: sim.wall_force(k) for k in ("base", "left", "right")}
    every = sim.wall_forces()   # all walls in one pass, rows in the walls' order
    assert every.shape == (len(sim.walls), 2)
    np.testing.assert_array_equal(every[[sim.walls.index(k) for k in f]], np.array(list(f.values())))
    total = sum(f.values())
    assert total[1] == pytest.approx(-weight, rel=1e-3)
    assert abs(total[0]) < 1e-3 * weight
    assert f["left"][0] < 0 < f["right"][0]          # pushed outward
    assert -f["base"][1] <= weight * (1 + 1e-3)
    # a lone disk: the base carries exactly its weight
    one = ParticleState.create([[0.0, R]], R, table().densities)
    sim1 = Simulation(one, table(), base(), gravity=(0, -G), local_damping=0.7)
    sim1.run(20_000)
    np.testing.assert_allclose(sim1.wall_force("base"), [0.0, -M * G], rtol=1e-6, atol=1e-12)
