"""DEM engine: kernels against slow twins, neighbour lists, determinism, checkpoints,
and the "leave out what the scene does not need" guarantees."""
from __future__ import annotations

import io
import math

import numba
import numpy as np
import pytest

from dem import neighbors as nbl
from dem.materials import Material, MaterialTable
from dem.simulation import Simulation
from dem.state import ParticleState
from dem.walls import Wall, WallSet


# ------------------------------------------------------------- the Python twin
# Slow, obviously correct twin of one step (brute force O(N^2)), written from the
# documented laws (dem/contact.py, dem/integrate.py), not from the kernels: every
# pair is tested, contact history is a dict keyed by particle ids, walls are
# looped over for every particle.

def damping_ratio(e):
    le = math.log(e)
    return -le / math.sqrt(math.pi**2 + le**2)


class Twin:
    def __init__(self, sim):
        st = sim.state
        order = np.argsort(st.ids)
        self.ids = st.ids[order].copy()
        self.pos = st.pos[order].copy()
        self.vel = st.vel[order].copy()
        self.omega = st.omega[order].copy()
        self.radius = st.radius[order].copy()
        self.mass = st.mass[order].copy()
        self.inertia = st.inertia[order].copy()
        self.mat = st.material[order].copy()
        self.m = sim.materials
        self.wp0 = sim.walls.p0.copy()
        self.wp1 = sim.walls.p1.copy()
        self.wvel = sim.walls.velocity.copy()
        self.wmat = sim.walls.material.copy()
        self.g = sim.gravity.copy()
        self.alpha = sim.local_damping
        self.dt = sim.dt
        self.rolling = sim.rolling
        self.hist = {}    # (id_a, id_b), a < b -> [xi, theta]
        self.whist = {}   # (id, wall) -> [xi, theta]
        self.bonds = {}   # (id_a, id_b) -> [d0, xi, intact]
        self.step = 0
        self.broken = []
        if sim.bonds is not None:
            b = sim.bonds
            for k in range(len(b)):
                a, c = int(st.ids[b.bi[k]]), int(st.ids[b.bj[k]])
                key = (min(a, c), max(a, c))
                self.bonds[key] = [float(b.d0[k]), float(b.xi[k]), bool(b.intact[k])]

    def row(self, pid):
        return int(np.searchsorted(self.ids, pid))

    def _contact(self, i, x_j, v_j, w_j, r_j, kn, ks, mu, beta, mur, meff, key, hist, wall):
        """Force and torques of one contact; j may be a wall (r_j = 0, w_j = 0)."""
        d_vec = x_j - self.pos[i]
        d = math.hypot(*d_vec)
        ri = self.radius[i]
        rs = ri + r_j
        if d >= rs:
            hist.pop(key, None)
            return None
        n = d_vec / d
        t = np.array([-n[1], n[0]])
        delta = rs - d
        if wall:
            li, lj = d, 0.0
        else:
            li, lj = ri - delta / 2, r_j - delta / 2
        dv = v_j - self.vel[i]
        vn = dv @ n
        vt = dv @ t - (self.omega[i] * li + w_j * lj)
        cn = 2 * beta * math.sqrt(meff * kn)
        cs = 2 * beta * math.sqrt(meff * ks)
        fn = kn * delta - cn * vn
        h = hist.setdefault(key, [0.0, 0.0])
        xi = h[0] + vt * dt_of(self)
        ft = ks * xi + cs * vt
        cap = mu * max(fn, 0.0)
        if abs(ft) > cap:
            ft = math.copysign(cap, ft)
            xi = ft / ks
        h[0] = xi
        f_i = -fn * n + ft * t
        ti, tj = li * ft, lj * ft
        if self.rolling:
            reff = ri * r_j / rs if not wall else ri
            kr = ks * reff**2
            theta = h[1] + (self.omega[i] - w_j) * dt_of(self)
            mr = kr * theta
            mmax = mur * reff * max(fn, 0.0)
            if abs(mr) > mmax:
                mr = math.copysign(mmax, mr)
                theta = mr / kr
            h[1] = theta
            ti -= mr
            tj += mr
        return f_i, ti, tj

    def forces(self):
        n = len(self.ids)
        F = np.zeros((n, 2))
        T = np.zeros(n)
        M = self.m
        for i in range(n):
            for j in range(i + 1, n):
                a, b = self.mat[i], self.mat[j]
                meff = self.mass[i] * self.mass[j] / (self.mass[i] + self.mass[j])
                out = self._contact(i, self.pos[j], self.vel[j], self.omega[j], self.radius[j],
                                    M.kn[a, b], M.ks[a, b], M.mu[a, b], M.beta[a, b], M.mur[a, b],
                                    meff, (self.ids[i], self.ids[j]), self.hist, False)
                if out is not None:
                    f, ti, tj = out
                    F[i] += f
                    F[j] -= f
                    T[i] += ti
                    T[j] += tj
        for i in range(n):
            for w in range(len(self.wp0)):
                e = self.wp1[w] - self.wp0[w]
                s = np.clip((self.pos[i] - self.wp0[w]) @ e / (e @ e), 0, 1)
                c = self.wp0[w] + s * e
                a, b = self.wmat[w], self.mat[i]
                out = self._contact(i, c, self.wvel[w], 0.0, 0.0, M.kn[a, b], M.ks[a, b], M.mu[a, b],
                                    M.beta[a, b], M.mur[a, b], self.mass[i], (self.ids[i], w),
                                    self.whist, True)
                if out is not None:
                    F[i] += out[0]
                    T[i] += out[1]
        for (ia, ib), bd in self.bonds.items():
            if not bd[2]:
                continue
            i, j = self.row(ia), self.row(ib)
            d_vec = self.pos[j] - self.pos[i]
            d = math.hypot(*d_vec)
            n_ = d_vec / d
            t = np.array([-n_[1], n_[0]])
            ri, rj = self.radius[i], self.radius[j]
            li = 0.5 * (d + ri - rj)
            lj = d - li
            dv = self.vel[j] - self.vel[i]
            vn = dv @ n_
            vt = dv @ t - (self.omega[i] * li + self.omega[j] * lj)
            a, b = self.mat[i], self.mat[j]
            meff = self.mass[i] * self.mass[j] / (self.mass[i] + self.mass[j])
            kbn, kbs = M.bond_kn[a, b], M.bond_ks[a, b]
            beta = M.beta[a, b]
            xi = bd[1] + vt * self.dt
            fn_el = kbn * (bd[0] - d)
            ft_el = kbs * xi
            if -fn_el > M.bond_sn[a, b]:
                bd[1], bd[2] = 0.0, False
                self.broken.append((self.step + 1, ia, ib, "tension"))
                continue
            if abs(ft_el) > M.bond_ss[a, b]:
                bd[1], bd[2] = 0.0, False
                self.broken.append((self.step + 1, ia, ib, "shear"))
                continue
            bd[1] = xi
            fn = fn_el - 2 * beta * math.sqrt(meff * kbn) * vn
            ft = ft_el + 2 * beta * math.sqrt(meff * kbs) * vt
            f = -fn * n_ + ft * t
            F[i] += f
            F[j] -= f
            T[i] += li * ft
            T[j] += lj * ft
        F += self.mass[:, None] * self.g
        return F, T

    def step_once(self):
        F, T = self.forces()
        if self.alpha > 0:
            F = F - self.alpha * np.abs(F) * np.sign(self.vel)
            T = T - self.alpha * np.abs(T) * np.sign(self.omega)
        self.vel = self.vel + F / self.mass[:, None] * self.dt
        inv_i = np.where(np.isinf(self.inertia), 0.0, 1.0 / self.inertia)
        self.omega = self.omega + T * inv_i * self.dt
        self.pos = self.pos + self.vel * self.dt
        self.wp0 = self.wp0 + self.wvel * self.dt
        self.wp1 = self.wp1 + self.wvel * self.dt
        self.step += 1


def dt_of(tw):
    return tw.dt


def random_packing(n, seed, spacing=1.0e-3, rmin=3e-4, rmax=6e-4):
    """Disks on a jittered square lattice of the given spacing (m); about half of
    the lattice neighbours overlap."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(rmin, rmax, n)
    a = spacing
    nx = int(math.ceil(math.sqrt(n)))
    k = np.arange(n)
    pos = np.c_[(k % nx) * a + rmax, (k // nx) * a + rmax]
    pos += rng.uniform(-0.15, 0.15, (n, 2)) * rmax
    return pos, r, rng


def make_sim(n=60, seed=1, walls=True, bonds=False, rolling=False, gravity=(0.0, -9.81),
             alpha=0.0, skin=None, vel_scale=0.02, parallel=None, e=0.6, softening_slip=0.0):
    pos, r, rng = random_packing(n, seed)
    soft = softening_slip > 0
    mats = [Material("a", 2500.0, kn=1e6, ks_ratio=0.7, friction=0.4, restitution=e,
                     rolling_friction=0.1 if rolling else 0.0, residual_friction=0.25 if soft else None,
                     bond_normal_strength=0.5 if bonds else 0.0, bond_shear_strength=0.4 if bonds else 0.0),
            Material("b", 1500.0, kn=5e5, ks_ratio=1.0, friction=0.2, restitution=0.8,
                     rolling_friction=0.05 if rolling else 0.0, residual_friction=0.1 if soft else None,
                     bond_normal_strength=0.3 if bonds else 0.0, bond_shear_strength=0.3 if bonds else 0.0),
            Material("wall", 0.0, kn=np.inf, friction=0.3, restitution=0.5,
                     rolling_friction=0.1 if rolling else 0.0)]
    table = MaterialTable(mats)
    material = rng.integers(0, 2, n)
    st = ParticleState.create(pos, r, table.densities, material=material,
                              ids=rng.permutation(10 * n)[:n] + 5,
                              vel=rng.normal(0, vel_scale, (n, 2)), omega=rng.normal(0, 20.0, n),
                              attrs={"layer": rng.integers(0, 5, n)})
    ws = None
    if walls:
        lo = pos.min(axis=0) - r.max()
        hi = pos.max(axis=0) + r.max()
        ws = WallSet([Wall((lo[0] - 1e-4, lo[1] + 0.3e-3), (hi[0], lo[1] + 0.3e-3), 2, name="base"),
                      Wall((lo[0] + 0.2e-3, lo[1]), (lo[0] + 0.2e-3, hi[1]), 2, name="left"),
                      Wall((hi[0] - 0.2e-3, lo[1]), (hi[0] - 0.2e-3, hi[1]), 2, (-0.01, 0.0), name="right")])
    sim = Simulation(st, table, ws, gravity=gravity, local_damping=alpha, skin=skin, parallel=parallel,
                     softening_slip=softening_slip)
    if bonds:
        sim.make_bonds(tolerance=0.05)
    return sim


def by_id(sim):
    o = np.argsort(sim.state.ids)
    st = sim.state
    return st.pos[o], st.vel[o], st.omega[o]


# --------------------------------------------------------------- neighbour list
@pytest.mark.parametrize("cap,parallel", [(1, False), (8, False), (2, True)])
def test_verlet_list_equals_brute_force(cap, parallel):
    pos, r, rng = random_packing(300, 3)
    pos = pos[rng.permutation(300)]
    skin = 1e-4
    nl = nbl.build(pos, r, skin, cap, parallel=parallel)
    o = nl["order"]
    assert sorted(o.tolist()) == list(range(300))
    sp = pos[o]
    got = set()
    for i in range(300):
        for k in range(nl["start"][i], nl["start"][i + 1]):
            j = nl["pj"][k]
            assert j > i
            got.add((min(o[i], o[j]), max(o[i], o[j])))
    d = np.hypot(*(pos[:, None, :] - pos[None, :, :]).transpose(2, 0, 1))
    cut = r[:, None] + r[None, :] + skin
    ii, jj = np.nonzero(np.triu(d < cut, 1))
    assert got == set(zip(ii.tolist(), jj.tolist()))
    assert nl["cap"] >= max(1, cap)
    # reverse index: every pair once, on its j side
    rev = {}
    for j in range(300):
        for q in range(nl["rev_start"][j], nl["rev_start"][j + 1]):
            rev[nl["rev_k"][q]] = j
    assert len(rev) == len(nl["pj"]) and all(nl["pj"][k] == j for k, j in rev.items())
    assert np.allclose(sp, pos[o])


# --------------------------------------------------------------------- twins
@pytest.mark.parametrize("bonds,rolling,alpha", [(False, False, 0.0), (True, True, 0.7), (False, True, 0.0)])
def test_steps_match_python_twin(bonds, rolling, alpha):
    """Full steps (neighbours, history across rebuilds and reorderings, walls,
    bonds, rolling, damping, leapfrog) against the brute-force Python twin."""
    sim = make_sim(n=50, seed=7, bonds=bonds, rolling=rolling, alpha=alpha, skin=2e-6, vel_scale=0.05)
    twin = Twin(sim)
    rebuilds0 = sim.kernel_calls["rebuild"]
    for _ in range(40):
        sim.run(1)
        twin.step_once()
    assert sim.kernel_calls["rebuild"] - rebuilds0 > 5   # the tiny skin forces many rebuilds
    pos, vel, om = by_id(sim)
    dx = np.abs(pos - twin.pos).max() / np.abs(twin.pos).max()
    dv = np.abs(vel - twin.vel).max() / np.abs(twin.vel).max()
    dw = np.abs(om - twin.omega).max() / np.abs(twin.omega).max()
    assert dx < 1e-12 and dv < 1e-10 and dw < 1e-10, (dx, dv, dw)
    assert len(twin.hist) > 20    # there were contacts with history
    if bonds:
        assert len(sim.broken_bonds) == len(twin.broken)
        assert {(b.step, min(b.i_id, b.j_id), max(b.i_id, b.j_id), b.mode) for b in sim.broken_bonds} == \
            set(twin.broken)


def test_first_step_forces_match_twin_to_round_off():
    """One step from rest: dv * m / dt is the force; compare with the twin to 1e-12."""
    sim = make_sim(n=80, seed=11, vel_scale=0.0, gravity=(0.0, 0.0))
    sim.state.omega[:] = 0.0
    twin = Twin(sim)
    F, T = twin.forces()
    sim.run(1)
    _, vel, om = by_id(sim)
    f_kernel = vel * twin.mass[:, None] / sim.dt
    t_kernel = om * twin.inertia / sim.dt
    scale = np.abs(F).max()
    assert scale > 1e-3
    assert np.abs(f_kernel - F).max() / scale < 1e-12
    assert np.abs(t_kernel - T).max() / max(np.abs(T).max(), 1e-30) < 1e-12 or np.abs(T).max() == 0


# ----------------------------------------------------------- conservation laws
def test_free_cloud_conserves_momentum():
    """No walls, gravity or local damping (contact dashpots and friction on):
    linear and angular momentum constant to round-off."""
    sim = make_sim(n=120, seed=5, walls=False, gravity=(0, 0), alpha=0.0, vel_scale=0.05)

    def moments():
        st = sim.state
        p = (st.mass[:, None] * st.vel).sum(axis=0)
        L = (st.mass * (st.pos[:, 0] * st.vel[:, 1] - st.pos[:, 1] * st.vel[:, 0])).sum() + \
            (st.inertia * st.omega).sum()
        scale_p = (st.mass * np.hypot(*st.vel.T)).sum()
        return p, L, scale_p

    p0, L0, sp = moments()
    v0 = sim.state.vel[np.argsort(sim.state.ids)].copy()
    assert sim.contacts_per_particle() > 0.5
    sim.run(3000)
    p1, L1, _ = moments()
    # the contacts did change the individual momenta a lot
    assert np.abs(sim.state.vel[np.argsort(sim.state.ids)] - v0).max() > 0.05
    assert np.abs(p1 - p0).max() < 1e-13 * sp
    # angular momentum in the form sum m x_n x v_{n+1/2} is exactly conserved by
    # the leapfrog when contact torques balance (lever arms to the contact point)
    st = sim.state
    Lscale = (st.mass * np.hypot(*st.pos.T) * np.hypot(*st.vel.T)).sum() + np.abs(st.inertia * st.omega).sum()
    assert abs(L1 - L0) < 1e-11 * Lscale, (L1 - L0, Lscale)


# ------------------------------------------------------------------ determinism
def test_same_config_same_result_and_threads_do_not_matter():
    runs = []
    for par in (False, True, True):
        sim = make_sim(n=200, seed=3, bonds=True, rolling=True, alpha=0.7, parallel=par, skin=2e-5)
        sim.run(80)
        assert sim.kernel_calls["rebuild"] > 2
        runs.append(sim)
    for s in runs[1:]:
        for k, v in runs[0].state.arrays().items():
            assert np.array_equal(v, s.state.arrays()[k]), k
        assert np.array_equal(runs[0].bonds.intact, s.bonds.intact)


@pytest.mark.parametrize("rolling,softening", [(False, False), (True, False), (False, True), (True, True)])
def test_every_step_loop_variant_gives_the_same_bits_serial_and_parallel(rolling, softening):
    """Each variant of the one step loop (integrate.step_loop: rolling x softening) gives the
    same state to the last bit as its serial build, on one and on two threads, with bonds,
    walls and damping, across rebuilds; and the run used the variant of its flags."""
    from dem import integrate
    threads0 = numba.get_num_threads()
    runs = []
    try:
        for par, threads in ((False, 1), (True, 1), (True, min(2, numba.config.NUMBA_NUM_THREADS))):
            numba.set_num_threads(threads)
            sim = make_sim(n=200, seed=5, bonds=True, rolling=rolling, alpha=0.7, parallel=par, skin=2e-5,
                           softening_slip=2e-6 if softening else 0.0)
            sim.run(120)
            assert sim.kernel_calls["rebuild"] > 2 and sim.softening is softening and sim.rolling is rolling
            assert (rolling, softening, par, True, True) in integrate._STEP_LOOPS
            runs.append(sim)
    finally:
        numba.set_num_threads(threads0)
    for s in runs[1:]:
        for k, v in runs[0].state.arrays().items():
            assert np.array_equal(v, s.state.arrays()[k]), k
        assert runs[0].broken_bonds == s.broken_bonds
        if softening:
            assert np.array_equal(runs[0]._nl["slip"], s._nl["slip"]) and runs[0]._nl["slip"].any()


_SECOND_START = """
import json, sys
import numba
sys.path.insert(0, sys.argv[1])
from tests.dem.test_dem_engine import make_sim
from dem import integrate
from dem import neighbors
numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
for par in (False, True):
    for rolling in (False, True):
        sim = make_sim(n=60, seed=2, bonds=True, rolling=rolling, alpha=0.7, parallel=par)
        sim.run(20)
        sim._rebuild()   # a rebuild over an existing list: the history remap too
out = {}
for name, fns in (("step_loops", integrate._STEP_LOOPS.values()), ("neighbors", neighbors._KERNELS.values())):
    out[name] = {"variants": len(fns), "hits": sum(sum(v.stats.cache_hits.values()) for v in fns),
                 "misses": sum(sum(v.stats.cache_misses.values()) for v in fns)}
print(json.dumps(out))
"""


def test_a_second_process_start_compiles_no_step_loop():
    """The factory-made step loops and neighbour kernels are cached on disk like module-level kernels
    (their closure cells are plain values, not jitted functions): after one process has used four
    variants of each, the next one loads each from the cache and compiles none (numba counts a miss
    per compile)."""
    import json
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    out = []
    for _ in range(2):
        p = subprocess.run([sys.executable, "-c", _SECOND_START, str(root)], capture_output=True, text=True,
                           timeout=900, env={**__import__("os").environ, "PYTHONPATH": str(root)})
        assert p.returncode == 0, p.stderr
        out.append(json.loads(p.stdout.strip().splitlines()[-1]))
    assert out[1]["step_loops"] == {"variants": 4, "hits": 4, "misses": 0}, out
    # the neighbour kernels' serial and parallel variants (half list, history remap) likewise
    assert out[1]["neighbors"] == {"variants": 4, "hits": 4, "misses": 0}, out


@pytest.mark.parametrize("rolling,bonds", [(True, True), (False, False)])
def test_checkpoint_round_trip_is_bit_for_bit(rolling, bonds):
    n_steps = 150
    a = make_sim(n=150, seed=9, bonds=bonds, rolling=rolling, alpha=0.3, skin=5e-5)
    a.run(2 * n_steps)
    b = make_sim(n=150, seed=9, bonds=bonds, rolling=rolling, alpha=0.3, skin=5e-5)
    b.run(n_steps)
    buf = io.BytesIO()
    np.savez(buf, **b.state_dict())
    buf.seek(0)
    with np.load(buf) as z:
        c = Simulation.from_state_dict(dict(z))
    del b
    c.run(n_steps)
    assert c.step == a.step and c.time == a.time
    for k, v in a.state.arrays().items():
        assert np.array_equal(v, c.state.arrays()[k]), k
    assert np.array_equal(a.walls.p0, c.walls.p0)
    sa, sc = a.state_dict(), c.state_dict()
    for k in sa:
        if isinstance(sa[k], np.ndarray):
            assert np.array_equal(sa[k], sc[k]), k
    if bonds:
        assert a.broken_bonds == c.broken_bonds and len(a.broken_bonds) > 0


def test_bond_breaks_do_not_stop_the_compiled_loop_and_are_recorded_in_order():
    """One long call and one call per step give the same state and the same break records
    (step, pair, mode and order), and the long call's compiled loop ran on past breaks;
    after a rebuild the broken bonds are out of the kernels' range."""
    sims = [make_sim(n=150, seed=9, bonds=True, rolling=True, alpha=0.3, skin=2e-4) for _ in range(2)]
    for sim in sims:   # stronger bonds: they break over several steps, not all at once
        for f in ("bond_sn_flat", "bond_ss_flat"):
            getattr(sim.materials, f)[:] *= 3.0
    a, b = sims
    returns = set()
    advance = a._advance

    def tracked(n):
        done = advance(n)
        returns.add(a.step)
        return done
    a._advance = tracked
    a.run(300)
    for _ in range(300):
        b.run(1)
    break_steps = {r.step for r in a.broken_bonds}
    assert len(break_steps) > 3 and break_steps - returns   # some breaks inside a compiled call
    assert a.broken_bonds == b.broken_bonds
    assert [r.step for r in a.broken_bonds] == sorted(r.step for r in a.broken_bonds)
    for k, v in a.state.arrays().items():
        assert np.array_equal(v, b.state.arrays()[k]), k
    a._rebuild()
    bd = a.bonds
    assert a._bond_active == bd.n_intact < len(bd) and not bd.intact[a._bond_active:].any()
    assert a._bstart[-1] == a._bond_active and a._brev_k.shape[0] == a._bond_active
    key = bd.bi[:a._bond_active] * a.state.n + bd.bj[:a._bond_active]
    assert np.all(np.diff(key) > 0)   # intact bonds still in (bi, bj) order


def test_all_bonds_broken_runs_no_bond_kernel():
    sim = make_sim(n=100, seed=2, bonds=True)
    sim.bonds.intact[:] = False
    sim.bonds.break_step[:] = 0
    sim._rebuild()
    calls = sim.kernel_calls["bond"]
    sim.run(20)
    assert sim._bond_active == 0 and sim.kernel_calls["bond"] == calls
    assert sim.broken_bonds == []   # breaks are recorded once, when they happen in a step


# ------------------------------------------------- leave out what is not needed
def test_bond_free_simulation_has_no_bond_arrays_and_runs_no_bond_kernel():
    sim = make_sim(n=100, seed=2, bonds=False)
    sim.run(50)
    assert sim.bonds is None
    assert sim.kernel_calls["bond"] == 0 and sim.kernel_calls["pair"] == 50
    assert not hasattr(sim, "_bf")
    assert sim.rolling is False and sim._theta_w.size == 0 and sim._nl["theta"].size == 0
    bonded = make_sim(n=100, seed=2, bonds=True)
    bonded.run(50)
    assert len(bonded.bonds) > 50 and bonded.kernel_calls["bond"] == 50


def test_make_bonds_only_touching_cohesive_pairs():
    sim = make_sim(n=100, seed=4, bonds=False)
    assert sim.make_bonds() == 0 and sim.bonds is None   # materials not cohesive
    sim = make_sim(n=100, seed=4, bonds=True)
    st = sim.state
    b = sim.bonds
    dx = st.pos[b.bj] - st.pos[b.bi]
    d = np.sqrt(dx[:, 0] * dx[:, 0] + dx[:, 1] * dx[:, 1])
    assert np.all(d < st.radius[b.bi] + st.radius[b.bj] + 0.05 * np.minimum(st.radius[b.bi], st.radius[b.bj]))
    assert np.array_equal(b.d0, d)
    # all touching pairs were bonded (brute force)
    dd = np.hypot(*(st.pos[:, None] - st.pos[None]).transpose(2, 0, 1))
    rr = st.radius[:, None] + st.radius[None] + 0.05 * np.minimum(st.radius[:, None], st.radius[None])
    assert np.triu(dd < rr, 1).sum() == len(b)


def test_remove_particles_keeps_ids_attrs_and_bonds_consistent():
    sim = make_sim(n=100, seed=6, bonds=True)
    sim.run(10)
    ids_before = set(sim.state.ids.tolist())
    layer = dict(zip(sim.state.ids.tolist(), sim.state.attrs["layer"].tolist()))
    mask = sim.state.pos[:, 1] > np.median(sim.state.pos[:, 1])
    gone = set(sim.state.ids[mask].tolist())
    nb = len(sim.bonds)
    sim.remove_particles(mask)
    assert set(sim.state.ids.tolist()) == ids_before - gone
    assert all(layer[i] == l for i, l in zip(sim.state.ids.tolist(), sim.state.attrs["layer"].tolist()))
    assert len(sim.bonds) < nb and sim.bonds.bj.max() < sim.state.n
    sim.run(20)
    assert np.all(np.isfinite(sim.state.pos))


def test_bond_sort_and_row_reordering_are_the_plain_numpy_twins():
    """The rebuild's faster forms (session 12) give the arrays of the plain ones, bit for bit: the bonds'
    single-key stable sort is np.lexsort((bj, bi, ~intact)), take_rows is fancy indexing, also for (N, k)."""
    from dem.state import take_rows
    rng = np.random.default_rng(4)
    for _ in range(5):
        sim = make_sim(n=200, seed=int(rng.integers(1, 50)), bonds=True)
        b = sim.bonds
        b.intact[rng.random(len(b)) < 0.7] = False
        perm = rng.permutation(sim.state.n)          # a reordering of the rows, as a rebuild's
        new_of_old = np.empty_like(perm)
        new_of_old[perm] = np.arange(perm.shape[0])
        bi, bj = new_of_old[b.bi], new_of_old[b.bj]
        b.bi, b.bj = np.minimum(bi, bj), np.maximum(bi, bj)
        plain = {f: getattr(b, f)[np.lexsort((b.bj, b.bi, ~b.intact))] for f in b.FIELDS}
        sim._sort_bonds()
        for f in b.FIELDS:
            assert getattr(b, f).tobytes() == plain[f].tobytes(), f
        assert b.intact[:b.n_intact].all() and not b.intact[b.n_intact:].any()
    a2, a1, order = rng.normal(size=(300, 2)), rng.integers(0, 9, 300), rng.permutation(300)
    for a in (a2, a1, rng.normal(size=(300, 3))):
        t = take_rows(a, order)
        assert t.flags.c_contiguous and t.dtype == a.dtype and t.tobytes() == a[order].tobytes()
