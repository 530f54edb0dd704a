"""The named argument groups of the compiled step loop (dem/kernel_args.py): a
mis-shaped, mis-typed or mis-ordered group is refused with a clear error before
numba sees it (no new specialisation is compiled), and the groups built by the
simulation pass."""
from __future__ import annotations

import numpy as np
import pytest

from dem import kernel_args as ka
from dem.integrate import compiled_step_loops
from dem.materials import Material, MaterialTable
from dem.simulation import Simulation
from dem.state import ParticleState
from dem.walls import box_walls
from fem_strain.errors import InputError


def _sim(bonds=False, rolling=True):
    mats = MaterialTable([Material("sand", 1560.0, kn=1e5, friction=0.5, restitution=0.5,
                                   rolling_friction=0.1 if rolling else 0.0,
                                   bond_normal_strength=1e3 if bonds else 0.0,
                                   bond_shear_strength=1e3 if bonds else 0.0),
                          Material("wall", 0.0, kn=np.inf, friction=0.3, restitution=0.5)])
    x, y = np.meshgrid(np.arange(6) * 1e-3 + 1e-3, np.arange(4) * 1e-3 + 0.6e-3)
    st = ParticleState.create(np.c_[x.ravel(), y.ravel()], 5e-4, mats.densities)
    sim = Simulation(st, mats, box_walls(0.0, 8e-3, 0.0, 1e-2, 1), gravity=(0, -9.81))
    if bonds:
        sim.make_bonds()
    sim.run(5)
    return sim


def _expect_refused(groups, match):
    n_sigs = compiled_step_loops()
    with pytest.raises(InputError, match=match):
        ka.check_groups(*groups)
    assert compiled_step_loops() == n_sigs


@pytest.mark.parametrize("bonds,rolling", [(False, True), (True, False)])
def test_simulation_groups_pass_and_run(bonds, rolling):
    sim = _sim(bonds, rolling)
    groups = sim._kernel_groups()
    ka.check_groups(*groups)   # no error
    assert [type(g) for g in groups] == list(ka.GROUPS)
    assert groups[5].has_bonds is bonds and groups[5].rolling is rolling


def test_mis_typed_fields_are_refused():
    g = list(_sim()._kernel_groups())
    p = g[0]
    _expect_refused([p._replace(pos=p.pos.astype(np.float32))] + g[1:],
                    r"ParticleArrays\.pos must be a C-contiguous float64 array of shape \(N=24, 2\), got float32")
    _expect_refused([p._replace(material=p.material.astype(np.int64))] + g[1:],
                    r"ParticleArrays\.material must be a C-contiguous int32")
    _expect_refused([p._replace(vel=np.zeros((48, 2))[::2])] + g[1:],
                    r"ParticleArrays\.vel .*not C-contiguous")
    _expect_refused([p._replace(omega=list(p.omega))] + g[1:], r"ParticleArrays\.omega must be a numpy array")
    s = g[5]
    _expect_refused(g[:5] + [s._replace(dt=1)], r"StepParams\.dt must be a Python float .*got int")
    _expect_refused(g[:5] + [s._replace(rolling=np.bool_(True))], r"StepParams\.rolling must be a Python bool")
    _expect_refused(g[:2] + [g[2]._replace(nmat=2.0)] + g[3:], r"PairTables\.nmat must be a positive int")


def test_mis_shaped_fields_are_refused():
    sim = _sim(bonds=True)
    g = list(sim._kernel_groups())
    c, b, w = g[1], g[3], g[4]
    n_pairs = c.pj.shape[0]
    _expect_refused([g[0], c._replace(xi=c.xi[:-1])] + g[2:],
                    rf"ContactArrays\.xi must be .* shape \(P={n_pairs},\), got float64 \({n_pairs - 1},\)")
    _expect_refused([g[0], c._replace(near=c.near[:-1])] + g[2:], r"ContactArrays\.near .*\(N=24,\)")
    _expect_refused(g[:3] + [b._replace(intact=b.intact[:-1])] + g[4:], r"BondArrays\.intact .*\(B=")
    _expect_refused(g[:4] + [w._replace(xi=np.zeros((24, 5)))] + g[5:],
                    r"WallArrays\.xi .*shape \(N=24, W=3\), got float64 \(24, 5\)")
    # the rolling flag must agree with the shapes of the rolling histories
    _expect_refused(g[:5] + [g[5]._replace(rolling=False)], r"ContactArrays\.theta .*\(P_rolling=0,\)")
    _expect_refused([g[0], c._replace(reff=c.reff[:0])] + g[2:5] + [g[5]._replace(rolling=False)],
                    r"ContactArrays\.theta .*\(P_rolling=0,\)")
    _expect_refused([g[0], c._replace(theta=c.theta[:0])] + g[2:5] + [g[5]._replace(rolling=False)],
                    r"ContactArrays\.reff .*\(P_rolling=0,\), got float64 \(" + str(n_pairs) + r",\)")
    _expect_refused([g[0], c._replace(theta=c.theta[:0], reff=c.reff[:0])] + g[2:4] + [g[4], g[5]._replace(rolling=False)],
                    r"WallArrays\.theta .*\(N_rolling=0, W=3\), got float64 \(24, 3\)")
    _expect_refused(g[:2] + [g[2]._replace(kn=g[2].kn[:1])] + g[3:], r"PairTables\.kn .*\(M\*M=4,\)")
    _expect_refused(g[:5] + [g[5]._replace(has_walls=False)], r"has_walls is False but there are 3 walls")


def test_mis_ordered_groups_are_refused():
    g = list(_sim(bonds=True)._kernel_groups())
    _expect_refused([g[0], g[3], g[2], g[1], g[4], g[5]], r"argument contacts must be a ContactArrays, got BondArrays")
    _expect_refused(g[:5] + [tuple(g[5])], r"argument params must be a StepParams, got tuple")


def test_simulation_refuses_a_corrupted_array_before_compiling():
    """A state array replaced by a wrong dtype stops the run with the field's name,
    not with a new compilation or garbage (setters need not reset anything)."""
    sim = _sim()
    sim.set_gravity((0.0, -1.0))   # picked up at the next entry, no cached argument tuple
    sim.run(1)
    assert sim._kernel_groups()[5].gy == -1.0
    sim.state.omega = sim.state.omega.astype(np.float32)
    n_sigs = compiled_step_loops()
    with pytest.raises(InputError, match=r"ParticleArrays\.omega"):
        sim.run(1)
    assert compiled_step_loops() == n_sigs
