"""Slip-softening contact friction (opt-in): the friction law in closed form, the
pair kernel against it, the simulation's switch, checkpoints."""
import numpy as np
import pytest

from dem.contact import softened_friction
from dem.integrate import step_loop
from dem.materials import Material, MaterialTable
from dem.simulation import Simulation
from dem.state import ParticleState
from dem.walls import box_walls
from fem_strain.errors import InputError


@pytest.mark.parametrize("slip, expected", [(0.0, 0.6), (0.25e-4, 0.55), (0.5e-4, 0.5), (1e-4, 0.4),
                                            (3e-4, 0.4)])
def test_friction_falls_linearly_from_peak_to_residual(slip, expected):
    assert softened_friction(0.6, 0.4, slip, 1e-4) == pytest.approx(expected, abs=1e-15)


def test_sliding_contact_follows_the_law_until_the_residual():
    """Two disks in contact, one sliding past the other at constant speed: the
    tangential force is capped at mu(s) Fn with s the plastic slip, which is
    the tangential travel minus the elastic spring (s + mu(s) Fn / ks = u)."""
    r, delta = 5e-4, 1e-6
    vt = 1e-3
    kn, ks, mu, mu_res, s_c, dt = 1e5, 5e4, 0.6, 0.4, 2e-6, 1e-5
    # restitution 1: no dashpots; j moves along t = (-ny, nx) = (0, 1) and nothing integrates;
    # a pair's springs are the two disks' in series (materials.py): each disk 2 kn, 2 ks
    mats = MaterialTable([Material("sand", 1560.0, kn=2 * kn, ks_ratio=ks / kn, friction=mu, restitution=1.0,
                                   residual_friction=mu_res)])
    st = ParticleState.create(np.array([[0.0, 0.0], [2 * r - delta, 0.0]]), r, mats.densities,
                              vel=np.array([[0.0, 0.0], [0.0, vt]]))
    sim = Simulation(st, mats, dt=dt, softening_slip=s_c, parallel=False)
    sim._rebuild()
    assert list(sim.state.ids) == [0, 1]
    groups = sim._kernel_groups()
    pos, (xi, slip, f) = sim.state.pos, (groups[1].xi, groups[1].slip, groups[1].f)
    assert xi.shape == slip.shape == (1,) and groups[2].kn[0] == kn and groups[2].ks[0] == ks
    forces_only = step_loop(False, True, False, update=False)   # the run's own loop, contact forces alone

    def pair_step():
        forces_only(1, 0, 0.0, 0.0, *groups)
    fn = kn * delta
    got, want = [], []
    for step in range(1, 801):
        pair_step()
        ft = f[0, 1]                      # force on i along y = t: ft
        u = step * vt * dt
        # closed form of s + mu(s) fn / ks = u on the softening branch, then the residual
        s = (u - mu * fn / ks) / (1 - (mu - mu_res) * fn / (ks * s_c))
        if s <= 0:
            want.append(ks * u)           # still sticking: the spring
        elif s >= s_c:
            want.append(mu_res * fn)
        else:
            want.append(softened_friction(mu, mu_res, s, s_c) * fn)
        got.append(ft)
    got, want = np.array(got), np.array(want)
    assert np.allclose(got, want, rtol=0, atol=5e-3 * mu * fn)   # explicit update: O(vt dt) lag
    assert got.max() == pytest.approx(mu * fn, rel=1e-3) and got[-1] == pytest.approx(mu_res * fn, rel=1e-12)
    assert slip[0] == pytest.approx(800 * vt * dt - mu_res * fn / ks, rel=1e-9)
    # the contact opens: the slip is forgotten (a new contact starts at the peak)
    pos[1, 0] = 2 * r + 1e-6
    pair_step()
    assert slip[0] == 0.0 and xi[0] == 0.0


def _pile(softening_slip, residual=0.3):
    mats = MaterialTable([Material("sand", 1560.0, kn=1e5, friction=0.5, restitution=0.5,
                                   rolling_friction=0.1, residual_friction=residual),
                          Material("wall", 0.0, kn=np.inf, friction=0.3, restitution=0.5)])
    rng = np.random.default_rng(4)
    x, y = np.meshgrid(np.arange(8) * 1.05e-3 + 1e-3, np.arange(6) * 1.05e-3 + 0.6e-3)
    pos = np.c_[x.ravel(), y.ravel()] + rng.uniform(-2e-5, 2e-5, (48, 2))
    st = ParticleState.create(pos, 5e-4, mats.densities)
    return Simulation(st, mats, box_walls(0.0, 1e-2, 0.0, 2e-2, 1), gravity=(0, -9.81),
                      softening_slip=softening_slip)


def test_softening_is_off_unless_asked_and_changes_the_run_when_on():
    off, no_residual, on = _pile(0.0), _pile(1e-5, residual=None), _pile(1e-5)
    assert not off.softening and not no_residual.softening and on.softening
    for s in (off, no_residual, on):
        s.run(3000)
    np.testing.assert_array_equal(off.state.pos, no_residual.state.pos)   # the same kernels, bit for bit
    assert not np.array_equal(off.state.pos, on.state.pos)
    assert on._nl["slip"].shape == on._nl["xi"].shape and off._nl["slip"].shape == (0,)
    with pytest.raises(InputError, match="softening_slip"):
        _pile(-1.0)
    with pytest.raises(InputError, match="residual_friction"):
        Material("x", friction=0.3, residual_friction=0.5)


def test_softening_run_resumes_bit_for_bit():
    a = _pile(1e-5)
    a.run(1500)
    b = Simulation.from_state_dict(a.state_dict())
    a.run(1500)
    b.run(1500)
    assert b.softening
    np.testing.assert_array_equal(a.state.pos, b.state.pos)
    np.testing.assert_array_equal(a._nl["slip"], b._nl["slip"])
