"""The strain measures against independent closed forms (numpy linear algebra, textbook identities)."""
import numpy as np
import pytest

from fem_strain import InputError
from fem_strain.measures import DEFAULT_FIELDS, FIELDS, evaluate, public_fields, resolve_fields
from naive import green_lagrange

rng = np.random.default_rng(42)


def random_F(n=500):
    F = np.eye(2) + rng.normal(scale=0.4, size=(n, 2, 2))
    F = F[np.linalg.det(F) > 0.05]
    return F


def test_against_numpy_linear_algebra():
    F = random_F()
    H = F - np.eye(2)
    v = evaluate(H, public_fields("fem"))
    E = green_lagrange(F)
    np.testing.assert_allclose(v["F"], F, atol=1e-15)
    np.testing.assert_allclose(v["E"], E, atol=1e-13)
    np.testing.assert_allclose(v["E11"], E[:, 0, 0], atol=1e-13)
    np.testing.assert_allclose(v["E22"], E[:, 1, 1], atol=1e-13)
    np.testing.assert_allclose(v["E12"], E[:, 0, 1], atol=1e-13)
    np.testing.assert_allclose(v["J"], np.linalg.det(F), atol=1e-13)
    dev = E - 0.5 * np.trace(E, axis1=1, axis2=2)[:, None, None] * np.eye(2)
    np.testing.assert_allclose(v["E_dev"], dev, atol=1e-13)
    # II of the deviator, both textbook forms
    tr = np.trace(dev, axis1=1, axis2=2)
    tr2 = np.trace(dev @ dev, axis1=1, axis2=2)
    np.testing.assert_allclose(v["distortion"], 0.5 * (tr ** 2 - tr2), atol=1e-13)
    assert (v["distortion"] <= 0).all()
    np.testing.assert_allclose(v["eps"], 0.5 * (H + H.transpose(0, 2, 1)), atol=1e-15)
    Finv = np.linalg.inv(F)
    alm = 0.5 * (np.eye(2) - np.einsum("nki,nkj->nij", Finv, Finv))
    np.testing.assert_allclose(v["almansi"], alm, atol=1e-12)
    # principal values and directions from eigh
    w, vec = np.linalg.eigh(E)
    np.testing.assert_allclose(v["E1"], w[:, 1], atol=1e-12)
    np.testing.assert_allclose(v["E2"], w[:, 0], atol=1e-12)
    d = np.column_stack([np.cos(v["theta1"]), np.sin(v["theta1"])])
    np.testing.assert_allclose(np.abs(np.einsum("ni,ni->n", d, vec[:, :, 1])), 1.0, atol=1e-9)
    # principal stretches = singular values of F
    s = np.linalg.svd(F, compute_uv=False)
    np.testing.assert_allclose(v["stretch1"], s[:, 0], atol=1e-12)
    np.testing.assert_allclose(v["stretch2"], s[:, 1], atol=1e-12)
    np.testing.assert_allclose(v["shear_max"], 0.5 * (w[:, 1] - w[:, 0]), atol=1e-12)
    np.testing.assert_allclose(v["shear_max"], np.sqrt(E[:, 0, 1] ** 2 + 0.25 * (E[:, 0, 0] - E[:, 1, 1]) ** 2), atol=1e-13)
    np.testing.assert_allclose(v["von_mises"], np.sqrt(E[:, 0, 1] ** 2 + 0.5 * (E[:, 0, 0] - E[:, 1, 1]) ** 2), atol=1e-13)
    # polar decomposition via SVD: R = U V^T
    U, _, Vt = np.linalg.svd(F)
    R = U @ Vt
    np.testing.assert_allclose(v["rotation"], np.arctan2(R[:, 1, 0], R[:, 0, 0]), atol=1e-12)


def test_von_mises_is_ovitos_2d_shear_strain():
    """OVITO 3.17's AtomicStrainModifier "Shear Strain" in a 2D cell on an affine map (where its F is exact)."""
    pytest.importorskip("ovito")
    from fem_strain.benchmark.ovito_reference import pipeline_factory
    from fem_strain.strain import compute_strain

    g = np.arange(12.0)
    X = np.column_stack([np.tile(g, 12), np.repeat(g, 12)])
    X = X + 0.2 * np.random.default_rng(3).uniform(-1.0, 1.0, X.shape)
    A = np.array([[1.25, 0.3], [0.05, 0.9]])  # E11 - E22 far from 0, so /2 and /4 differ clearly
    x = X @ A.T + [0.7, -0.4]
    out = pipeline_factory(X, x, 2.5)()
    data = out.compute()
    ovito_shear = np.asarray(data.particles["Shear Strain"])
    ok = ~np.asarray(data.particles["Selection"]).astype(bool)
    assert ok.all()
    r = compute_strain(X, x, method="lsq", fields=("von_mises", "shear_max"), cutoff=2.5, warn=False)
    np.testing.assert_allclose(r["von_mises"], ovito_shear, rtol=1e-10, atol=0)
    # shear_max (the Mohr radius) is a different, smaller number whenever E11 != E22
    assert np.all(r["von_mises"] - r["shear_max"] > 0.01)


@pytest.mark.parametrize("angle", [0.0, 30.0, 90.0, 179.0, 180.0, -135.0])
def test_rigid_rotation_is_strain_free(angle):
    t = np.deg2rad(angle)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    H = np.broadcast_to(R - np.eye(2), (4, 2, 2)).copy()
    v = evaluate(H, ("E", "J", "distortion", "rotation", "almansi"))
    assert np.abs(v["E"]).max() < 1e-15
    assert np.abs(v["almansi"]).max() < 1e-15
    np.testing.assert_allclose(v["J"], 1.0, atol=1e-15)
    expect = np.arctan2(np.sin(t), np.cos(t))
    got = v["rotation"]
    assert np.allclose(np.abs(got), abs(expect)) if abs(angle) == 180 else np.allclose(got, expect, atol=1e-14)
    # the infinitesimal strain does not vanish for a finite rotation: that is the point of E
    if angle in (90.0, 180.0):
        assert np.abs(evaluate(H, ("eps",))["eps"]).max() > 0.5


def test_tiny_strain_keeps_its_digits():
    H = np.zeros((1, 2, 2))
    H[0, 0, 0] = 1e-13
    v = evaluate(H, ("E11", "J"))
    assert v["E11"][0] == pytest.approx(1e-13, rel=1e-9)
    assert v["J"][0] - 1.0 == pytest.approx(1e-13, rel=1e-3)


def test_only_requested_fields_are_computed(monkeypatch):
    import fem_strain.measures as m

    called = []
    for name in ("rotation", "theta1", "_mohr_radius", "almansi", "E"):
        f = m.FIELDS[name]
        orig = f.compute

        def spy(v, _orig=orig, _name=name):
            called.append(_name)
            return _orig(v)

        monkeypatch.setitem(m.FIELDS, name, m.Field(f.name, f.kind, f.description, f.needs, spy, f.methods))
    out = m.evaluate(random_F(10) - np.eye(2), ("J",))
    assert list(out) == ["J"] and called == []
    m.evaluate(random_F(10) - np.eye(2), ("distortion",))
    assert called == ["E"]


def test_resolve_fields():
    assert resolve_fields(None) == DEFAULT_FIELDS
    assert resolve_fields("J, E12,J") == ("J", "E12")
    with pytest.raises(InputError, match="unknown field 'bogus'.*valid fields"):
        resolve_fields(("bogus",))
    with pytest.raises(InputError, match="only available with method"):
        resolve_fields(("d2min",), "fem")
    assert resolve_fields(("d2min",), "lsq") == ("d2min",)
    # every problem at once, each unknown name with its closest valid name
    with pytest.raises(InputError) as e:
        resolve_fields("E12,E13,e22,vonmises,d2min,shearmax", "fem")
    msg = str(e.value)
    for part in ("unknown fields", "'E13' (did you mean 'E1' or 'E12' or 'E11'?)", "'e22' (did you mean 'E22'?)",
                 "'vonmises' (did you mean 'von_mises'?)", "'shearmax' (did you mean 'shear_max'?)",
                 "field 'd2min' is only available with method(s) lsq, not 'fem'"):
        assert part in msg, (part, msg)
    with pytest.raises(InputError):
        resolve_fields(())
    assert all(not n.startswith("_") for n in public_fields())
    assert set(DEFAULT_FIELDS) <= set(FIELDS)
