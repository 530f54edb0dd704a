"""Geometry measures of dem.analysis on synthetic particle geometry with known answers."""
import math

import numpy as np
import pytest

from dem import analysis as A

R = 4e-4  # particle radius, m
T = 5e-3  # layer thickness, m


def _lattice(xlo, xhi, ylo, yhi, r=R, seed=0):
    """Hexagonal lattice of touching disks of radius r filling a rectangle, lightly jittered."""
    rng = np.random.default_rng(seed)
    dx, dy = 2 * r, np.sqrt(3) * r
    pts = []
    for j, y in enumerate(np.arange(ylo + r, yhi, dy)):
        xs = np.arange(xlo + r + (r if j % 2 else 0), xhi - r + 1e-12, dx)
        pts.append(np.column_stack([xs, np.full(len(xs), y)]))
    p = np.concatenate(pts)
    return p + rng.uniform(-0.05 * r, 0.05 * r, p.shape)


def _wedge(slope_deg, L=0.2, H=0.02, Lw=0.08):
    p = _lattice(0, L, 0, H + Lw * np.tan(np.radians(slope_deg)) + 2 * R)
    surf = H + np.clip(p[:, 0] - (L - Lw), 0, None) * np.tan(np.radians(slope_deg))
    return p[p[:, 1] <= surf - R * 0.999], L, H


def test_surface_profile_is_max_y_plus_r():
    p = np.array([[0.1e-3, 1e-3], [0.5e-3, 2e-3], [1.5e-3, 3e-3]])
    r = np.array([1e-4, 2e-4, 3e-4])
    x, top = A.surface_profile(p, r, bin_width=1e-3, x_range=(0, 2e-3))
    np.testing.assert_allclose(x, [0.5e-3, 1.5e-3])
    np.testing.assert_allclose(top, [2.2e-3, 3.3e-3])


@pytest.mark.parametrize("slope", [10.0, 20.0])
def test_surface_slope_of_triangular_wedge(slope):
    p, L, H = _wedge(slope)
    fit = A.fit_surface_slope(p, R, wall_x=L, layer_top=H + R)
    assert abs(fit.slope_deg - slope) < 0.7
    # the toe lies where the wedge starts, shifted inward by threshold / tan(slope)
    expected_toe = L - 0.08 + fit.threshold / np.tan(np.radians(slope))
    # vertical uncertainty of a lattice surface: about a grain diameter
    assert abs(fit.toe_x - expected_toe) < 2 * (2 * R) / np.tan(np.radians(slope))


def test_flat_layer_has_no_slope():
    p = _lattice(0, 0.1, 0, 0.02)
    assert np.isnan(A.surface_slope(p, R, wall_x=0.1, layer_top=0.02))


def _faulted_block(fault_x, dip_deg=30.0, slip=8e-3, back=False, L=0.3, H=0.03):
    """Layered block cut by planar thrusts reaching the surface at fault_x.

    Forward thrust: plane dips toward +x (the wall); hanging wall (above the
    plane) moves up-dip toward -x. Back thrust: mirror image.
    """
    p = _lattice(0, L, 0, H)
    layer = np.floor(p[:, 1] / T).astype(int)
    t = np.tan(np.radians(dip_deg))
    c, s = np.cos(np.radians(dip_deg)), np.sin(np.radians(dip_deg))
    order = sorted(fault_x, reverse=not back)  # hinterland-most first
    for xf in order:
        if not back:
            plane = H - (p[:, 0] - xf) * t
            hw = p[:, 1] > plane
            p[hw] += slip * np.array([-c, s])
        else:
            plane = H + (p[:, 0] - xf) * t
            hw = p[:, 1] > plane
            p[hw] += slip * np.array([c, s])
    return p, layer, L, H


def test_two_forward_thrusts_from_layer_offsets():
    p, layer, L, H = _faulted_block([0.10, 0.16])
    res = A.forward_thrusts(p, R, layer, wall_x=L, layer_thickness=T)
    assert res.count == 2
    # the 0.16 thrust rides in the hanging wall of the 0.10 one, which carries it
    # slip * cos(dip) toward the foreland; the top band (centre T/2 below the
    # surface) crosses each fault 0.5 T / tan(dip) behind its surface trace
    traces = np.array([0.10, 0.16 - 8e-3 * np.cos(np.radians(30))])
    expected = traces + 0.5 * T / np.tan(np.radians(30))
    assert np.all(np.abs(res.x - expected) < 3e-3)
    assert abs(res.spacing_m - np.diff(traces)[0]) < 2e-3


def test_back_thrust_is_not_counted():
    p, layer, L, H = _faulted_block([0.15], back=True)
    res = A.forward_thrusts(p, R, layer, wall_x=L, layer_thickness=T)
    assert res.count == 0
    assert len(res.back_x) == 1


def test_undeformed_and_tilted_blocks_have_no_thrusts():
    p, layer, L, H = _faulted_block([])
    assert A.forward_thrusts(p, R, layer, wall_x=L, layer_thickness=T).count == 0
    # a uniform 15 deg tilt (a wedge limb) is not a fault step
    q = p.copy()
    q[:, 1] += np.tan(np.radians(15)) * q[:, 0]
    assert A.forward_thrusts(q, R, layer, wall_x=L, layer_thickness=T).count == 0


def test_thrusts_from_broken_bond_lines():
    H, L = 0.03, 0.3
    p = _lattice(0, L, 0, H)
    rng = np.random.default_rng(1)
    pts = []
    for xf, sign in [(0.08, -1), (0.14, -1), (0.22, +1)]:  # two forward, one back thrust
        d = np.linspace(0, H, 90) + rng.uniform(-2e-4, 2e-4, 90)  # depth along the fault
        pts.append(np.column_stack([xf - sign * d / np.tan(np.radians(30)), H - d]))
    b = np.concatenate(pts)
    res = A.forward_thrusts(p, R, np.zeros(len(p), int), wall_x=L,
                            layer_thickness=T, broken_xy=b, method="bonds")
    assert res.count == 2
    assert abs(res.spacing_m - 0.06) < 3e-3
    assert len(res.back_x) == 1


def test_thrusts_from_strain_ridges():
    H, L = 0.03, 0.3
    p = _lattice(0, L, 0, H)
    shear = np.zeros(len(p))
    for xf in (0.09, 0.19):
        dist = np.abs((p[:, 1] - H) + (p[:, 0] - xf) * np.tan(np.radians(30))) * np.cos(np.radians(30))
        shear = np.maximum(shear, 0.5 * np.exp(-(dist / 1e-3) ** 2))
    res = A.forward_thrusts(p, R, np.zeros(len(p), int), wall_x=L, layer_thickness=T,
                            shear_max=shear, method="strain")
    assert res.count == 2
    assert abs(res.spacing_m - 0.10) < 3e-3


def test_inertial_number_closed_form():
    # I = (v/h) d sqrt(rho / (rho g h / 2)) = v d sqrt(2 / (g h)) / h
    v, h, d = 1e-3, 0.05, 9e-4
    assert A.inertial_number(v, h, d, 1560.0) == pytest.approx(v * d * np.sqrt(2 / (9.81 * h)) / h)


def test_bad_input_is_refused():
    with pytest.raises(ValueError):
        A.surface_profile(np.zeros((3, 3)), 1e-3)
    with pytest.raises(ValueError):
        A.forward_thrusts(np.zeros((3, 2)), 1e-3, np.zeros(3, int), 0.1, T, method="nope")


# ------------------------------------------------- structures over time (issue 11 item 5)
def _pop_up_block(x_forward, x_back, slip=8e-3, L=0.3, H=0.03, dip_deg=30.0):
    """A pop-up: a forward thrust reaching the surface at x_forward and a back
    thrust at x_back > x_forward; the block between the two planes is raised
    by slip * sin(dip) (both faults slip by ``slip``)."""
    p = _lattice(0, L, 0, H)
    layer = np.floor(p[:, 1] / T).astype(int)
    t = np.tan(np.radians(dip_deg))
    above_fwd = p[:, 1] > H - (p[:, 0] - x_forward) * t     # hanging wall of the forward thrust
    above_back = p[:, 1] > H + (p[:, 0] - x_back) * t       # hanging wall of the back thrust
    block = above_fwd & above_back
    p[block, 1] += slip * np.sin(np.radians(dip_deg))
    return p, layer, L


def test_pop_up_is_a_forward_and_a_back_thrust_bounding_a_raised_block():
    p, layer, L = _pop_up_block(0.10, 0.20)
    res = A.forward_thrusts(p, R, layer, wall_x=L, layer_thickness=T)
    assert res.count == 1 and len(res.back_x) == 1
    pops = A.pop_ups(res.x, res.back_x, max_width=4 * 0.03)
    assert len(pops) == 1
    # the top band crosses the faults half a band below the surface: the forward one
    # 0.5 T / tan(dip) on the wall side of its trace, the back one on the foreland side;
    # the block is lifted without the along-dip shift of _faulted_block, which moves
    # the detected step by up to two bands: 1 cm tolerance
    off = 0.5 * T / np.tan(np.radians(30))
    assert abs(pops[0].forward_x - (0.10 + off)) < 2 * T and abs(pops[0].back_x - (0.20 - off)) < 2 * T
    assert pops[0].width > 0.07
    # a lone back thrust, or a forward thrust with the back thrust on its foreland side, is no pop-up
    assert A.pop_ups([0.20], [0.10], max_width=0.12) == []
    assert A.pop_ups([0.10], [0.30], max_width=0.12) == []
    # a thrust between the two breaks the pair; only the adjacent forward thrust pairs
    assert A.pop_ups([0.10, 0.12], [0.14], max_width=0.12)[0].forward_x == 0.12
    assert A.pop_ups([0.10, 0.16], [0.14], max_width=0.12)[0].forward_x == 0.10
    assert len(A.pop_ups([0.10], [0.12, 0.14], max_width=0.12)) == 1


def test_persistent_thrusts_need_two_consecutive_snapshots():
    # snapshot k-1: thrusts at 0.10 and 0.16; the wall moved 0.01 since; a thrust is
    # carried toward the foreland by 0..0.01 and wanders by the tolerance 0.005
    keep = A.persistent([0.095, 0.152, 0.20], [0.10, 0.16], max_shift=0.01, tolerance=0.005)
    np.testing.assert_array_equal(keep, [True, True, False])
    # carried too far, or moved toward the wall beyond the tolerance: new
    np.testing.assert_array_equal(A.persistent([0.08, 0.107], [0.10], 0.01, 0.005), [False, False])
    # one old thrust cannot make two new ones persistent (the nearer one wins)
    np.testing.assert_array_equal(A.persistent([0.094, 0.099], [0.10], 0.01, 0.005), [False, True])
    assert A.persistent([], [0.1], 0.01, 0.005).shape == (0,)
    assert not A.persistent([0.1], [], 0.01, 0.005).any()
    # on real layer geometry: the same faulted block in two snapshots, the second
    # shifted toward the foreland by 4 mm, and a new thrust that flickers in
    p1, layer, L, _ = _faulted_block([0.10, 0.20])
    p2, _, _, _ = _faulted_block([0.10 - 0.004, 0.20 - 0.004, 0.26])
    r1 = A.forward_thrusts(p1, R, layer, wall_x=L, layer_thickness=T)
    r2 = A.forward_thrusts(p2, R, layer, wall_x=L, layer_thickness=T)
    assert r1.count == 2 and r2.count == 3
    assert A.persistent(r2.x, r1.x, max_shift=0.006, tolerance=T).sum() == 2


def test_stack_top_is_the_measured_flat_height():
    p = _lattice(0, 0.1, 0, 0.0346)
    top = p[:, 1].max() + R
    assert A.stack_top(p, R, (0.0, 0.1)) == pytest.approx(top, abs=0.3 * R)
    p, L, H = _wedge(10.0)
    # the foreland only: the wedge does not raise it
    assert A.stack_top(p, R, (0.0, L - 0.08 - 0.01)) == pytest.approx(H, abs=2 * R)


def test_local_shear_rate_and_inertial_number_of_simple_shear():
    """v_x = gamma_dot (y - y0) on a lattice: the local shear rate is gamma_dot
    everywhere (a rigid rotation adds nothing), and I = gamma_dot d sqrt(rho / P)
    with P = phi rho g depth below the flat top."""
    p = _lattice(0, 0.05, 0, 0.02)
    gd = 0.3
    v = np.c_[gd * (p[:, 1] - 0.01), np.zeros(len(p))]
    w = 2.0   # rigid rotation rate
    v_rot = v + w * np.c_[-(p[:, 1] - 0.01), p[:, 0] - 0.025]
    for vel in (v, v_rot):
        rate = A.local_shear_rate(p, vel, 6 * R)
        assert np.nanmax(np.abs(rate - gd)) < 1e-9 and np.isfinite(rate).all()
    i_num = A.local_inertial_numbers(p, v, R, rho=1560.0, solid_fraction=0.85)
    top = p[:, 1].max() + R
    depth = np.maximum(top - p[:, 1], 4 * R)
    expected = gd * 2 * R * np.sqrt(1560.0 / (0.85 * 1560.0 * 9.81 * depth))
    inner = (p[:, 0] > 0.005) & (p[:, 0] < 0.045)   # away from the profile's end bins
    np.testing.assert_allclose(i_num[inner], expected[inner], rtol=0.05)
    # a localised band: the rate is high only there
    band = np.clip((p[:, 1] - 0.009) / 0.002, 0, 1)
    rate = A.local_shear_rate(p, np.c_[0.01 * band, 0 * band], 3 * R)
    assert np.nanmedian(rate[np.abs(p[:, 1] - 0.01) < 5e-4]) == pytest.approx(0.01 / 0.002, rel=0.1)
    assert np.nanmedian(rate[p[:, 1] > 0.015]) < 1e-9


# ------------------------------------------------- the décollement (issue 11 target: a detachment)
def _microbead_band(lift, L=0.3, h0=0.0075, seed=3):
    """A 0.5 cm microbead band centred at h0 on a lattice, every particle raised by lift(x)."""
    p = _lattice(0, L, h0 - T / 2, h0 + T / 2, seed=seed)
    p[:, 1] += lift(p[:, 0])
    return p, np.median(_lattice(0, L, h0 - T / 2, h0 + T / 2, seed=seed)[:, 1])


def test_decollement_uplift_of_a_flat_band_is_zero():
    p, h0 = _microbead_band(lambda x: 0.0 * x)
    up = A.decollement_uplift(p, np.ones(len(p), bool), h0, (0.0, 0.3), T)
    assert np.nanmax(np.abs(up.uplift)) < R   # medians of a lattice band: within a grain
    assert len(up.x) == 60 and not up.inside.any()


def test_decollement_uplift_finds_the_dome_and_ignores_it_inside_a_pop_up():
    # a 2 cm dome (a block lifted over 0.18-0.22 m) and a 0.6 cm bump at 0.05-0.07 m; bins of one band
    dome = lambda x: 0.02 * ((x > 0.18) & (x < 0.22)) + 0.006 * ((x > 0.05) & (x < 0.07))
    p, h0 = _microbead_band(dome)
    sand = _lattice(0, 0.3, 0.0, 0.005, seed=9)          # other particles, not in the layer
    pos = np.concatenate([p, sand + [0.0, 0.03]])
    mask = np.r_[np.ones(len(p), bool), np.zeros(len(sand), bool)]
    free = A.decollement_uplift(pos, mask, h0, (0.0, 0.3), T)
    assert free.max_m == pytest.approx(0.02, abs=R) and 0.18 < free.x_max_m < 0.22
    assert free.max_outside_m == free.max_m           # nothing excluded
    popped = A.decollement_uplift(pos, mask, h0, (0.0, 0.3), T, exclude=[(0.17, 0.23)])
    assert popped.max_m == free.max_m
    assert popped.max_outside_m == pytest.approx(0.006, abs=R) and 0.05 < popped.x_max_outside_m < 0.07
    assert popped.inside.sum() == 12                  # bins centred in 0.17-0.23
    # a bin with fewer than min_count layer particles is not measured
    few = A.decollement_uplift(pos, mask, h0, (0.0, 0.3), T, min_count=10 ** 6)
    assert np.isnan(few.uplift).all() and np.isnan(few.max_m) and np.isnan(few.max_outside_m)


def test_decollement_uplift_refuses_bad_input():
    p, h0 = _microbead_band(lambda x: 0.0 * x)
    with pytest.raises(ValueError, match="in_layer"):
        A.decollement_uplift(p, np.ones(3, bool), h0, (0.0, 0.3), T)
    with pytest.raises(ValueError, match="reference_height"):
        A.decollement_uplift(p, np.ones(len(p), bool), float("nan"), (0.0, 0.3), T)
    with pytest.raises(ValueError, match="bin width"):
        A.decollement_uplift(p, np.ones(len(p), bool), h0, (0.0, 0.3), 0.0)


@pytest.mark.parametrize("phi", [25.0, 30.0, 36.0])
@pytest.mark.parametrize("beta", [0.0, 0.5])
def test_critical_taper_small_angles_are_the_linear_theory(phi, beta):
    """Dahlen's exact critical taper tends to the linear theory of Davis, Suppe & Dahlen (1983),
    alpha + beta = (beta + mu_b) / (1 + K), K = 2 sin phi / (1 - sin phi), as the angles go to zero."""
    phib = 0.5
    s = math.sin(math.radians(phi))
    linear = math.degrees((math.radians(beta) + math.tan(math.radians(phib))) / (1 + 2 * s / (1 - s))) - beta
    assert A.critical_taper(phi, phib, beta) == pytest.approx(linear, rel=0.01, abs=1e-3)


def test_critical_taper_values_and_trends():
    """The exact solution at the sandbox's angles (hand iteration of alpha = psi_b - psi_0(alpha): 7.2 deg
    at 30 / 19), steeper on a stronger base and on a weaker wedge, zero on a frictionless base; bad angles
    are a ValueError."""
    assert A.critical_taper(30.0, 19.0) == pytest.approx(7.17, abs=0.01)
    assert A.critical_taper(30.0, 0.0) == pytest.approx(0.0, abs=1e-9)
    base = [A.critical_taper(31.0, pb) for pb in (10, 19, 25, 30)]
    assert all(np.diff(base) > 0)
    inner = [A.critical_taper(p, 19.0) for p in (22, 26, 31, 36)]
    assert all(np.diff(inner) < 0)
    for bad in ((30, 30), (30, 35), (95, 19), (30, -1)):
        with pytest.raises(ValueError, match="critical_taper"):
            A.critical_taper(*bad)
