"""Geometry measures of dem.analysis on synthetic particle geometry with known answers."""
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
