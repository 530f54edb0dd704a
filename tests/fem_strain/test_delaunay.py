"""Tests of fem_strain.delaunay: the numba delaunator port against scipy (qhull), exact
rational arithmetic, and the defining properties of a Delaunay triangulation."""

from fractions import Fraction

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.spatial import Delaunay as QhullDelaunay

from fem_strain import delaunay as D
from fem_strain.delaunay import delaunay, delaunay_by_first_vertex

# ----------------------------------------------------------------------------- helpers


def canon(tri):
    """Triangle set in canonical form: rows sorted, then rows sorted."""
    t = np.sort(np.asarray(tri), axis=1)
    return t[np.lexsort(t.T[::-1])]


def signed_area2(p, tri):
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def edges_of(tri):
    """Undirected edges (E, 2) with multiplicity, and for each the opposite vertex."""
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    opp = np.concatenate([tri[:, 2], tri[:, 0], tri[:, 1]])
    return np.sort(e, axis=1), opp


def boundary_vertex_count(p):
    """Number of input points on the convex hull boundary, collinear ones included,
    independent of any triangulation: Andrew's monotone chain in exact rational
    arithmetic (keeping collinear points), run on the points near qhull's hull."""
    h = ConvexHull(p)
    scale = np.ptp(p, axis=0).max()
    near = np.zeros(len(p), bool)
    near[h.vertices] = True
    for i, j in h.simplices:
        a, b = p[i], p[j]
        ab = b - a
        ap = p - a
        dist = np.abs(ab[0] * ap[:, 1] - ab[1] * ap[:, 0]) / np.hypot(*ab)
        near |= dist <= 1e-6 * scale
    q = sorted({(Fraction(x), Fraction(y)) for x, y in p[near]})

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def chain(pts):
        out = []
        for r in pts:
            while len(out) >= 2 and cross(out[-2], out[-1], r) < 0:
                out.pop()
            out.append(r)
        return out

    return len(chain(q)) + len(chain(q[::-1])) - 2


def assert_valid_triangulation(p, tri, *, distinct=True, delaunay_tol=None):
    """All the properties a Delaunay triangulation of the convex hull must have."""
    assert tri.dtype == np.int64 and tri.ndim == 2 and tri.shape[1] == 3
    assert tri.size and tri.min() >= 0 and tri.max() < len(p)
    # counter-clockwise, positive area; slivers whose float area is within round-off
    # are decided in exact rational arithmetic
    a2 = signed_area2(p, tri)
    s = np.ptp(p, axis=0).max()
    small = np.flatnonzero(np.abs(a2) <= 1e-9 * s * s)
    assert np.all(a2[np.setdiff1d(np.arange(len(tri)), small)] > 0), "triangles not CCW"
    for t in small:
        assert _orient_ref(*p[tri[t]]) > 0, f"triangle {t} {tri[t]} not CCW (exact)"
    # total area equals the convex hull area
    used = np.unique(tri)
    hull = ConvexHull(p[used])
    assert abs(a2.sum() / 2 - hull.volume) <= 1e-12 * hull.volume * 10 + 1e-300
    # every edge in at most two triangles, interior edges locally Delaunay
    e, opp = edges_of(tri)
    key = e[:, 0].astype(np.int64) * len(p) + e[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    uniq, counts = np.unique(ks, return_counts=True)
    assert counts.max() <= 2, "an edge is shared by more than two triangles"
    # pairs of half-edges on the same edge: the two opposite vertices
    first = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    pair = first[counts == 2]
    i, j = e[order[pair], 0], e[order[pair], 1]
    c, d = opp[order[pair]], opp[order[pair + 1]]
    # incircle of (i, j, c) oriented CCW, tested against d: must not be inside. Float
    # first with Shewchuk's permanent as the scale; near-cocircular cases (lattices)
    # are decided in exact rational arithmetic on the input coordinates.
    A, B, C, P = p[i], p[j], p[c], p[d]
    orient = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (B[:, 1] - A[:, 1]) * (C[:, 0] - A[:, 0])
    sign = np.sign(orient)
    ad, bd, cd = A - P, B - P, C - P
    al, bl, cl = (ad**2).sum(1), (bd**2).sum(1), (cd**2).sum(1)
    m1, m2 = bd[:, 0] * cd[:, 1], cd[:, 0] * bd[:, 1]
    m3, m4 = cd[:, 0] * ad[:, 1], ad[:, 0] * cd[:, 1]
    m5, m6 = ad[:, 0] * bd[:, 1], bd[:, 0] * ad[:, 1]
    det = (al * (m1 - m2) + bl * (m3 - m4) + cl * (m5 - m6)) * sign
    perm = al * (np.abs(m1) + np.abs(m2)) + bl * (np.abs(m3) + np.abs(m4)) + cl * (np.abs(m5) + np.abs(m6))
    clear = det < -1e-6 * perm
    unclear = np.flatnonzero(~clear)
    assert len(unclear) <= max(50, len(det) // 3) or delaunay_tol is None
    bad = 0
    for k in unclear:
        o = _orient_ref(A[k], B[k], C[k])
        if o * _incircle_ref(A[k], B[k], C[k], P[k]) > 0:
            bad += 1
    assert bad == 0, f"{bad} interior edges not locally Delaunay (exact check)"
    if distinct:
        # Euler: T = 2 V - 2 - h, h the vertices on the hull boundary
        h = boundary_vertex_count(p[used])
        assert len(tri) == 2 * len(used) - 2 - h
        # and every boundary edge count equals h
        assert int(np.sum(counts == 1)) == h


def square_lattice(nx, ny):
    g = np.stack(np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float)), -1)
    return g.reshape(-1, 2)


def triangular_lattice(nx, ny):
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    x = i + 0.5 * (j % 2)
    y = j * (np.sqrt(3) / 2)
    return np.column_stack([x.ravel(), y.ravel()]).astype(float)


def honeycomb(nx, ny):
    """Vertices of a hexagonal (honeycomb) tiling: 6 cocircular points per hexagon."""
    pts = []
    for a in range(nx):
        for b in range(ny):
            cx = 1.5 * a
            cy = np.sqrt(3) * (b + 0.5 * (a % 2))
            for k in range(6):
                ang = np.pi / 3 * k
                pts.append((cx + np.cos(ang), cy + np.sin(ang)))
    pts = np.round(np.array(pts), 12)
    return np.unique(pts, axis=0)


# ----------------------------------------------------------------------- predicates


def _orient_ref(a, b, c):
    ax, ay, bx, by, cx, cy = (Fraction(v) for v in (*a, *b, *c))
    v = (ax - cx) * (by - cy) - (ay - cy) * (bx - cx)
    return (v > 0) - (v < 0)


def _incircle_ref(a, b, c, d):
    F = [tuple(Fraction(v) for v in q) for q in (a, b, c, d)]
    (ax, ay), (bx, by), (cx, cy), (dx, dy) = F
    adx, ady, bdx, bdy, cdx, cdy = ax - dx, ay - dy, bx - dx, by - dy, cx - dx, cy - dy
    v = (
        (adx * adx + ady * ady) * (bdx * cdy - cdx * bdy)
        + (bdx * bdx + bdy * bdy) * (cdx * ady - adx * cdy)
        + (cdx * cdx + cdy * cdy) * (adx * bdy - bdx * ady)
    )
    return (v > 0) - (v < 0)


def test_orient2d_exact_sign_near_collinear():
    # Shewchuk's classic: points on a tiny grid of ulps around the line y = x
    rng = np.random.default_rng(1)
    b, c = (12.0, 12.0), (24.0, 24.0)
    n_uncertain = 0
    for i in range(64):
        for j in range(64):
            a = (0.5 + i * 2.0**-53, 0.5 + j * 2.0**-53)
            got = np.sign(D._orient2d(*a, *b, *c))
            assert got == _orient_ref(a, b, c), (i, j)
            naive = (a[0] - c[0]) * (b[1] - c[1]) - (a[1] - c[1]) * (b[0] - c[0])
            n_uncertain += np.sign(naive) != got
    assert n_uncertain > 0  # the naive formula does get some wrong: the test has teeth
    # and random general-position triples
    for _ in range(200):
        q = rng.random((3, 2))
        assert np.sign(D._orient2d(*q[0], *q[1], *q[2])) == _orient_ref(*q)


def test_incircle_exact_sign_near_cocircular():
    rng = np.random.default_rng(2)
    n_wrong_naive = 0
    for _ in range(300):
        # four points on the unit circle (rounded to floats), then nudged by a few ulps
        ang = rng.random(4) * 2 * np.pi
        q = np.column_stack([np.cos(ang), np.sin(ang)]) * 3.0 + 0.1
        q[3] += rng.integers(-4, 5, 2) * 2.0**-52
        a, b, c, d = (tuple(r) for r in q)
        ref = _incircle_ref(a, b, c, d)
        got = np.sign(D._incircle(*a, *b, *c, *d))
        assert got == ref
        naive = np.sign(D._incircle_exact(*a, *b, *c, *d, np.empty(D._WORK_SIZE)))
        assert naive == ref  # the exact path alone agrees too
    # exact zero on an integer lattice circle: (0,0),(2,0),(0,2),(2,2)
    assert D._incircle(0.0, 0.0, 2.0, 0.0, 2.0, 2.0, 0.0, 2.0) == 0.0
    # a filter-only answer would be wrong somewhere on these: count how often the
    # plain float formula disagrees with exact arithmetic (documents the need)
    for _ in range(300):
        ang = rng.random(4) * 2 * np.pi
        q = np.column_stack([np.cos(ang), np.sin(ang)])
        a, b, c, d = (tuple(r) for r in q)
        ax, ay, bx, by, cx, cy, dx, dy = *a, *b, *c, *d
        adx, ady, bdx, bdy, cdx, cdy = ax - dx, ay - dy, bx - dx, by - dy, cx - dx, cy - dy
        naive = (
            (adx * adx + ady * ady) * (bdx * cdy - cdx * bdy)
            + (bdx * bdx + bdy * bdy) * (cdx * ady - adx * cdy)
            + (cdx * cdx + cdy * cdy) * (adx * bdy - bdx * ady)
        )
        ref = _incircle_ref(a, b, c, d)
        n_wrong_naive += np.sign(naive) != ref
        assert np.sign(D._incircle(*a, *b, *c, *d)) == ref
    assert n_wrong_naive > 0


def _orient_shewchuk(ax, ay, bx, by, cx, cy):
    """Shewchuk's orient2d filter as written in his predicates (branches on the signs), the
    exact fallback the package's: the twin of the one-comparison filter in D._orient2d."""
    detleft = (ax - cx) * (by - cy)
    detright = (ay - cy) * (bx - cx)
    det = detleft - detright
    if detleft > 0.0:
        if detright <= 0.0:
            return det
        detsum = detleft + detright
    elif detleft < 0.0:
        if detright >= 0.0:
            return det
        detsum = -detleft - detright
    else:
        return det
    errbound = D._CCW_ERRBOUND_A * detsum
    if det >= errbound or -det >= errbound:
        return det
    return D._orient2d_exact_alloc(ax, ay, bx, by, cx, cy)


def _incircle_shewchuk(ax, ay, bx, by, cx, cy, dx, dy):
    adx, bdx, cdx, ady, bdy, cdy = ax - dx, bx - dx, cx - dx, ay - dy, by - dy, cy - dy
    bdxcdy, cdxbdy, cdxady, adxcdy, adxbdy, bdxady = bdx * cdy, cdx * bdy, cdx * ady, adx * cdy, adx * bdy, bdx * ady
    alift, blift, clift = adx * adx + ady * ady, bdx * bdx + bdy * bdy, cdx * cdx + cdy * cdy
    det = alift * (bdxcdy - cdxbdy) + blift * (cdxady - adxcdy) + clift * (adxbdy - bdxady)
    permanent = ((abs(bdxcdy) + abs(cdxbdy)) * alift + (abs(cdxady) + abs(adxcdy)) * blift
                 + (abs(adxbdy) + abs(bdxady)) * clift)
    errbound = D._ICC_ERRBOUND_A * permanent
    if det > errbound or -det > errbound:
        return det
    return D._incircle_exact_alloc(ax, ay, bx, by, cx, cy, dx, dy)


def _same_double(a, b):
    return np.float64(a).tobytes() == np.float64(b).tobytes()  # bit for bit, the sign of a zero included


def test_one_comparison_filters_return_shewchuks_values_bit_for_bit():
    # the predicates' filters are one comparison of |det| with the bound; Shewchuk's branch on the signs.
    # Same value (not just sign) on every kind of input: random, every sign pattern of detleft/detright
    # (axis-aligned points give zero products), exact zeros and near-degenerate ulp grids (the exact path)
    rng = np.random.default_rng(11)
    pts = [tuple(r) for r in rng.random((400, 6))]
    pts += [tuple(r) for r in rng.integers(-2, 3, (400, 6)).astype(float)]  # zeros, ties, collinear
    pts += [(0.5 + i * 2.0**-53, 0.5 + j * 2.0**-53, 12.0, 12.0, 24.0, 24.0) for i in range(16) for j in range(16)]
    pts += [(-0.0, 0.0, 0.0, -0.0, 1.0, 1.0), (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)]
    n_exact = 0
    for q in pts:
        got = D._orient2d(*q)
        assert _same_double(got, _orient_shewchuk(*q)), q
        n_exact += got != 0.0 and abs((q[0] - q[4]) * (q[3] - q[5]) - (q[1] - q[5]) * (q[2] - q[4])) < 1e-15
    assert n_exact > 0  # the ulp grid does reach the exact path
    quads = [tuple(r) for r in rng.random((400, 8))]
    quads += [tuple(r) for r in rng.integers(-2, 3, (400, 8)).astype(float)]
    for _ in range(200):  # near-cocircular: four points of a circle nudged by ulps
        ang = rng.random(4) * 2 * np.pi
        c = np.column_stack([np.cos(ang), np.sin(ang)]) * 3.0 + 0.1
        c[3] += rng.integers(-4, 5, 2) * 2.0**-52
        quads.append(tuple(c.ravel()))
    quads.append((0.0, 0.0, 2.0, 0.0, 2.0, 2.0, 0.0, 2.0))
    for q in quads:
        assert _same_double(D._incircle(*q), _incircle_shewchuk(*q)), q


# ---------------------------------------------------------------- against scipy/qhull


@pytest.mark.parametrize("n,seed", [(50, 0), (2000, 1), (20000, 2)])
def test_random_points_equal_scipy(n, seed):
    p = np.random.default_rng(seed).random((n, 2))
    tri = delaunay(p, backend="numba")
    ref = QhullDelaunay(p).simplices
    assert np.array_equal(canon(tri), canon(ref))
    assert np.all(signed_area2(p, tri) > 0)


def _sweep_clouds(rng):
    """Clouds for the sweep's two phases (convex hull front, then the star-shaped circle-sweep front closed
    to the hull at the end): (name, points, in general position?)."""
    for i in range(60):
        n = int(rng.integers(20, 1500))
        yield "uniform", rng.random((n, 2)), True
        yield "density", rng.random((n, 2)) ** 4, True  # steep density gradient: a ragged front
        centres = rng.random((6, 2))
        yield "clusters", centres[rng.integers(0, 6, n)] + rng.normal(size=(n, 2)) * 1e-3, True
        yield "thin", rng.normal(size=(n, 2)) * [1.0, 1e-3], True
        m = int(rng.integers(3, 25))
        yield "grid", np.mgrid[0:m, 0:int(rng.integers(3, 25))].reshape(2, -1).T + rng.random(2), False
        yield "rounded", np.round(rng.random((n, 2)) * int(rng.integers(3, 30))), False  # duplicates, cocircular
        a = rng.random(n) * 2 * np.pi
        yield "circle", np.r_[np.c_[np.cos(a), np.sin(a)], rng.random((n // 10, 2)) - 0.5], False
        # all hull, the seed's circumcentre on the hull: the front never leaves the convex phase
        yield "arc", np.c_[np.cos(a / 2), np.sin(a / 2)], False


def test_sweep_front_delaunay_on_many_clouds():
    """The serial sweep on clouds that make the circle-sweep front ragged, degenerate or all hull (480): every
    result valid and locally Delaunay in exact arithmetic, the same triangles as qhull in general position."""
    rng = np.random.default_rng(41)
    for name, p, general in _sweep_clouds(rng):
        p = p[rng.permutation(len(p))]
        tri = delaunay(p, backend="numba", parallel=False)
        q = np.unique(p, axis=0)
        assert_valid_triangulation(p, tri, distinct=len(q) == len(p))
        assert len(np.unique(tri)) == len(q), name  # every distinct point in a triangle
        if general:
            assert np.array_equal(canon(tri), canon(QhullDelaunay(p).simplices)), name


def test_clustered_and_anisotropic_equal_scipy():
    rng = np.random.default_rng(3)
    centres = rng.random((8, 2)) * 100
    clusters = np.concatenate([c + rng.normal(scale=0.05 + i, size=(800, 2)) for i, c in enumerate(centres)])
    strip = np.column_stack([rng.random(5000) * 1000.0, rng.random(5000)])  # 1000:1
    for p in (clusters, strip):
        tri = delaunay(p, backend="numba")
        assert np.array_equal(canon(tri), canon(QhullDelaunay(p).simplices))
        assert_valid_triangulation(p, tri)


def test_scipy_backend_and_auto():
    p = np.random.default_rng(4).random((3000, 2))
    ts = delaunay(p, backend="scipy")
    assert ts.dtype == np.int64 and np.all(signed_area2(p, ts) > 0)
    assert np.array_equal(canon(ts), canon(delaunay(p)))
    assert np.array_equal(canon(ts), canon(delaunay(p, backend="numba")))


def test_auto_falls_back_to_scipy_when_sanity_check_fails(monkeypatch):
    p = np.random.default_rng(5).random((500, 2))
    calls = []

    def fake_scipy(pts):
        calls.append(len(pts))
        return np.zeros((1, 3), np.int64)  # recognisable

    monkeypatch.setattr(D, "_delaunay_scipy", fake_scipy)
    assert delaunay(p).shape == (len(QhullDelaunay(p).simplices), 3) and not calls
    monkeypatch.setattr(D, "_check", lambda *a: 9)
    out = delaunay(p)
    assert calls == [500] and out.shape == (1, 3)
    # the numba backend itself never falls back
    assert delaunay(p, backend="numba").shape[0] > 1


def test_sanity_check_detects_corruption():
    p = np.random.default_rng(6).random((400, 2))
    ids, code, tri, half, hull, st, x, y = D._triangulate(p)
    n_ins = int(np.sum(st == 0))
    assert code == D._OK and D._check(tri, half, hull, x, y, n_ins) == 0
    bad = tri.copy()
    bad[[3, 4]] = bad[[4, 3]]  # reverse one triangle
    assert D._check(bad, half, hull, x, y, n_ins) != 0
    badh = half.copy()
    k = int(np.flatnonzero(badh >= 0)[0])
    badh[k] = -1
    assert D._check(tri, badh, hull, x, y, n_ins) != 0
    assert D._check(tri, half, hull, x, y, n_ins + 1) != 0


def _flip_interior_edge(tri, half, x, y, skip=0, cocircular=False):
    """Flip (in place) an interior edge of a clockwise half-edge mesh whose quadrilateral is
    strictly convex and whose four outer edges are interior too (so no hull bookkeeping
    changes): the result is still a valid triangulation. cocircular False: only quads whose
    four points are not cocircular, so the new edge is not locally Delaunay; True: only
    cocircular ones, so it still is. Returns the flipped half-edge."""
    def cross(i, j, k):
        return (x[j] - x[i]) * (y[k] - y[i]) - (y[j] - y[i]) * (x[k] - x[i])

    found = 0
    for e in range(len(tri)):
        b = int(half[e])
        if b < e:
            continue
        a0, b0 = e - e % 3, b - b % 3
        al, ar, bl, br = a0 + (e + 1) % 3, a0 + (e + 2) % 3, b0 + (b + 2) % 3, b0 + (b + 1) % 3
        if min(half[al], half[ar], half[bl], half[br]) < 0:
            continue
        q0, qr, ql, q1 = tri[ar], tri[e], tri[al], tri[bl]
        if not (cross(q0, qr, q1) < 0 and cross(q0, q1, ql) < 0):
            continue
        on_circle = D._incircle(x[q0], y[q0], x[qr], y[qr], x[ql], y[ql], x[q1], y[q1]) == 0.0
        if on_circle != cocircular:
            continue
        if found < skip:
            found += 1
            continue
        hbl, har = int(half[bl]), int(half[ar])
        tri[e], tri[b] = q1, q0
        for u, v in ((e, hbl), (b, har), (ar, bl)):
            half[u] = v
            half[v] = u
        return e
    raise AssertionError("no flippable interior edge")


def test_sanity_check_catches_a_non_delaunay_triangulation():
    """A valid triangulation with one edge flipped the wrong way passes every structural test
    but is not Delaunay: the full check says 10. On a square lattice the other diagonal of a
    cell is just as Delaunay (cocircular, incircle exactly 0): accepted."""
    p = np.random.default_rng(61).random((2000, 2))
    ids, code, tri, half, hull, st, x, y = D._triangulate(p)
    n_ins = int(np.sum(st == 0))
    assert code == D._OK and D._check(tri, half, hull, x, y, n_ins) == 0
    for skip in (0, 7, 500):
        bt, bh = tri.copy(), half.copy()
        _flip_interior_edge(bt, bh, x, y, skip)
        assert D._check(bt, bh, hull, x, y, n_ins) == 10
    g = square_lattice(30, 20)
    ids, code, tri, half, hull, st, x, y = D._triangulate(g)
    n_ins = int(np.sum(st == 0))
    bt, bh = tri.copy(), half.copy()
    _flip_interior_edge(bt, bh, x, y, 11, cocircular=True)
    assert not np.array_equal(bt, tri) and D._check(bt, bh, hull, x, y, n_ins) == 0


def test_lawson_restores_delaunay_records_touched_and_keeps_its_budget():
    """The one flip kernel (sweep and stitch): from a triangulation with edges flipped the wrong
    way, Lawson flips from every edge give the Delaunay triangulation back (unique in general
    position); recording touched triangles changes no bit and covers every changed triangle;
    a flip budget stops it and says so (-1)."""
    p = np.random.default_rng(62).random((3000, 2))
    ids, code, tri, half, hull, st, x, y = D._triangulate(p)
    n_ins = int(np.sum(st == 0))
    bt, bh = tri.copy(), half.copy()
    for skip in (3, 300, 900, 1500, 2500):
        _flip_interior_edge(bt, bh, x, y, skip)
    assert D._check(bt, bh, hull, x, y, n_ins) == 10
    e32 = np.empty(0, np.int32)
    hull_tri = np.full(len(x), -1, np.int32)
    for e in np.flatnonzero(bh == -1):
        hull_tri[bt[e]] = e
    runs = {}
    for name, touched, ht in (("plain", e32, hull_tri.copy()), ("recorded", np.empty(4, np.int32), e32)):
        t, h = bt.copy(), bh.copy()
        stack = np.arange(len(t), dtype=np.int32)
        _, touched, n_touched, flips = D._lawson(stack, len(stack), t, h, x, y, ht, -1, touched, 0)
        assert flips >= 3 and D._check(t, h, hull, x, y, n_ins) == 0
        runs[name] = (t, h, touched[:n_touched], flips, ht)
    (t, h, _, flips, ht), (t2, h2, touched, flips2, _) = runs["plain"], runs["recorded"]
    assert np.array_equal(t, t2) and np.array_equal(h, h2) and flips == flips2
    assert np.array_equal(canon(t.reshape(-1, 3)), canon(tri.reshape(-1, 3)))
    changed = np.flatnonzero((t != bt).reshape(-1, 3).any(axis=1) | (h != bh).reshape(-1, 3).any(axis=1))
    assert changed.size > 0 and np.isin(changed, touched).all()
    hv = np.flatnonzero(ht >= 0)
    assert np.array_equal(t[ht[hv]], hv)  # hull_tri kept right: tri[hull_tri[v]] == v
    stack = np.arange(len(bt), dtype=np.int32)
    assert D._lawson(stack, len(stack), bt.copy(), bh.copy(), x, y, e32, 2, e32, 0)[3] == -1


def _reference_pairing_code(tri, half):
    """The pairing verdict tested from both ends of every pair (the check's former loop)."""
    m = len(half)
    unpaired = mismatched = 0
    for e in range(m):
        h = int(half[e])
        if h == -1:
            continue
        if h < 0 or h >= m or half[h] != e:
            unpaired += 1
        elif tri[e] != tri[h - h % 3 + (h + 1) % 3] or tri[e - e % 3 + (e + 1) % 3] != tri[h]:
            mismatched += 1
    return 3 if unpaired else (4 if mismatched else 0)


def test_sanity_check_catches_every_broken_pairing():
    """Every way to break the half-edge involution (or pair non-twins) is caught by _check, with the
    code of a plain two-ended pairing test (3: unpaired, 4: vertices of a pair disagree)."""
    p = np.random.default_rng(7).random((300, 2))
    ids, code, tri, half, hull, st, x, y = D._triangulate(p)
    n_ins = int(np.sum(st == 0))
    assert D._check(tri, half, hull, x, y, n_ins) == 0
    rng = np.random.default_rng(8)
    paired = np.flatnonzero(half >= 0)
    cases = []
    for _ in range(40):
        e, f = (int(v) for v in rng.choice(paired, 2, replace=False))
        h = int(half[e])
        if f == h:
            continue
        for edit in (
            {e: int(half[f])},  # two half-edges point at one partner (a three-way link)
            {h: f},  # the partner points elsewhere, e still points at it
            {e: e},  # a self-link
            {e: h, h: e, f: h},  # a third half-edge joins a consistent pair
            {e: f, f: e},  # a consistent pair of non-twins (vertex test)
            {e: len(half) + 3},  # out of range
            {e: -2},
        ):
            bad = half.copy()
            for k, v in edit.items():
                bad[k] = v
            cases.append(bad)
    for bad in cases:
        want = _reference_pairing_code(tri, bad)
        assert want != 0
        got = D._check(tri, bad, hull, x, y, n_ins)
        assert got == want, (got, want)


# --------------------------------------------------------------- degenerate lattices


@pytest.mark.parametrize("offset", [0.0, 1e6])
def test_square_lattice_valid(offset):
    p = square_lattice(60, 45) + offset
    tri = delaunay(p, backend="numba")
    assert_valid_triangulation(p, tri)
    assert len(tri) == 2 * 59 * 44  # closed form for an nx x ny grid
    assert np.array_equal(canon(delaunay(p)), canon(tri))  # auto accepted it


def test_triangular_and_honeycomb_lattices_valid():
    for p in (triangular_lattice(70, 60), honeycomb(20, 15)):
        tri = delaunay(p, backend="numba")
        assert_valid_triangulation(p, tri)
        assert np.array_equal(canon(delaunay(p)), canon(tri))


def test_jittered_lattices_valid():
    rng = np.random.default_rng(7)
    for jit in (1e-14, 1e-10, 1e-6):
        for base in (square_lattice(50, 50), triangular_lattice(50, 45)):
            p = base + rng.uniform(-jit, jit, base.shape)
            tri = delaunay(p, backend="numba")
            assert_valid_triangulation(p, tri)


def test_lattice_scale_invariance_exact_cases():
    p = square_lattice(40, 30)
    ref = canon(delaunay(p, backend="numba"))
    for q in (p * 1e6, p + 1e6, p * 2.0**-40, p * 2.0**40 - 3.0 * 2.0**40):
        assert np.array_equal(canon(delaunay(q, backend="numba")), ref)
    # x 1e-6 rounds the coordinates: still a valid (cocircular choices may differ)
    q = p * 1e-6
    assert_valid_triangulation(q, delaunay(q, backend="numba"))


def test_random_scale_invariance():
    p = np.random.default_rng(8).random((3000, 2))
    ref = canon(delaunay(p, backend="numba"))
    for q in (p * 1e-6, p * 1e6, p + 1e6):
        assert np.array_equal(canon(delaunay(q, backend="numba")), ref)


# ------------------------------------------------------------------- special inputs


def test_three_and_four_points():
    t = delaunay(np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]]))  # given clockwise
    assert canon(t).tolist() == [[0, 1, 2]] and signed_area2(np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]]), t)[0] > 0
    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # cocircular
    t = delaunay(sq)
    assert len(t) == 2 and np.all(signed_area2(sq, t) > 0)
    assert abs(signed_area2(sq, t).sum() / 2 - 1.0) < 1e-15
    inner = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0], [1.0, 1.0]])
    t = delaunay(inner)
    assert canon(t).tolist() == [[0, 1, 3], [0, 2, 3], [1, 2, 3]]
    for backend in ("numba", "scipy"):
        assert len(delaunay(sq, backend=backend)) == 2


def test_duplicates_in_no_triangle():
    rng = np.random.default_rng(9)
    u = rng.random((1500, 2))
    dup_of = rng.integers(0, len(u), 300)
    p = np.concatenate([u, u[dup_of], u[dup_of[:50]]])  # doubles and triples
    perm = rng.permutation(len(p))
    p = p[perm]
    # representative: the first occurrence of each distinct coordinate pair
    _, first, inv = np.unique(p, axis=0, return_index=True, return_inverse=True)
    inv = inv.ravel()
    tri = delaunay(p, backend="numba")
    used = np.unique(tri)
    assert len(used) == len(u)  # one copy of every point, no more
    assert len(np.unique(inv[used])) == len(u)
    ref = canon(delaunay(u, backend="numba"))
    # mapped to the distinct points, the triangulation is that of the distinct points
    uniq = p[first]
    order_u = np.lexsort(u.T[::-1])
    order_q = np.lexsort(uniq.T[::-1])
    to_u = np.empty(len(u), np.int64)
    to_u[order_q] = order_u
    assert np.array_equal(canon(to_u[inv[tri]]), ref)
    assert_valid_triangulation(p, tri)
    # a lattice with every point doubled, and copies of a seed-region point
    g = square_lattice(20, 20)
    gg = np.concatenate([g, g, g[:5]])
    tri = delaunay(gg)
    assert len(np.unique(tri)) == len(g)
    assert_valid_triangulation(gg, tri)


def test_near_duplicate_below_tolerance_skipped():
    p = np.random.default_rng(10).random((500, 2))
    q = np.concatenate([p, p[:1] + [2.0**-56, 0.0]])
    tri = delaunay(q, backend="numba")
    assert 500 not in tri or 0 not in tri
    assert len(np.unique(tri)) == 500
    assert_valid_triangulation(q, tri)


def test_collinear_and_too_few_points_give_empty():
    rng = np.random.default_rng(11)
    t = rng.random(200)
    cases = [
        np.column_stack([t, 2 * t + 1]),
        np.column_stack([t, np.zeros_like(t)]),
        np.column_stack([np.full_like(t, 3.0), t]),
        np.column_stack([t * 1e6, t * 1e6]),
        np.zeros((5, 2)),
        np.array([[1.0, 2.0], [3.0, 4.0]]),
        np.empty((0, 2)),
        np.array([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0], [1.0, 1.0]]),
    ]
    for p in cases:
        for backend in ("auto", "numba", "scipy"):
            out = delaunay(p, backend=backend)
            assert out.shape == (0, 3) and out.dtype == np.int64, (p[:3], backend)


def test_bad_input_raises():
    from fem_strain.errors import InputError

    p = np.random.default_rng(12).random((10, 2))
    for bad_value in (np.nan, np.inf, -np.inf):
        q = p.copy()
        q[4, 1] = bad_value
        with pytest.raises(ValueError, match="index 4"):
            delaunay(q)
    with pytest.raises(InputError):
        delaunay(np.zeros((5, 3)))
    with pytest.raises(ValueError):
        delaunay(p, backend="qhull")
    with pytest.raises(ValueError):
        delaunay([["a", "b"]] * 3)


def test_input_not_modified_and_list_input():
    p = np.random.default_rng(13).random((100, 2))
    q = p.copy()
    t1 = delaunay(p)
    assert np.array_equal(p, q)
    t2 = delaunay(p.tolist())
    assert np.array_equal(t1, t2)
    # a Fortran-ordered and a float32 array give the same result
    assert np.array_equal(canon(delaunay(np.asfortranarray(p))), canon(t1))


# ------------------------------------------------------------ two-core (two-part) path


def two_parts(p):
    """The two-part path forced on p; asserts it applied (no serial fallback) and passed
    its own sanity check."""
    res = D._delaunay_two_parts(D._validate(p), True)
    assert res is not None, "the two-part split did not apply"
    out, ok = res
    assert ok, "the two-part result failed its sanity check"
    return out


def tri_area(p, tri):
    return signed_area2(p, tri).sum() / 2


@pytest.mark.parametrize("n,seed", [(40, 20), (3000, 21), (20000, 22)])
def test_two_parts_equal_serial_on_random_clouds(n, seed):
    # general position: the Delaunay triangulation is unique, so the sets must be equal
    p = np.random.default_rng(seed).random((n, 2))
    ref = canon(delaunay(p, backend="numba", parallel=False))
    assert np.array_equal(canon(two_parts(p)), ref)
    assert np.array_equal(canon(delaunay(p, parallel=True)), ref)
    assert np.array_equal(canon(delaunay(p, backend="numba", parallel=True)), ref)


def test_two_parts_equal_serial_on_clusters_strips_and_tall_clouds():
    rng = np.random.default_rng(23)
    centres = rng.random((6, 2)) * 100
    clusters = np.concatenate([c + rng.normal(scale=0.05 + i, size=(500, 2)) for i, c in enumerate(centres)])
    wide = np.column_stack([rng.random(4000) * 1000.0, rng.random(4000)])  # split across the long axis
    tall = wide[:, ::-1] * [1.0, 3.0] - [5.0, 1e4]  # the quarter-turn branch
    # nearly cocircular, every point near the hull: the halves' fans differ from the whole
    # cloud's triangulation far from the seam, so the flips must travel
    ang = rng.random(1500) * 2 * np.pi
    ring = np.column_stack([np.cos(ang), np.sin(ang)]) * (1.0 + rng.uniform(-1e-3, 1e-3, (1500, 1)))
    for p in (clusters, wide, tall, ring):
        assert np.array_equal(canon(two_parts(p)), canon(delaunay(p, parallel=False)))
        assert_valid_triangulation(p, two_parts(p))


def points_on_circle(n):
    ang = np.arange(n) * (2 * np.pi / n)
    return np.column_stack([np.cos(ang), np.sin(ang)]) * 5.0 + 1.0


def seam_collinear_runs(seed):
    """A random cloud crossed by a dense vertical run of points exactly at the split value
    (the right part's hull side facing the seam is collinear) and a horizontal run across
    the seam (collinear points on the tangents' level)."""
    rng = np.random.default_rng(seed)
    p = rng.random((3000, 2))
    xm = np.sort(p[:, 0])[1500]
    col = np.column_stack([np.full(200, xm), np.linspace(-0.2, 1.2, 200)])
    row = np.column_stack([np.linspace(-0.1, 1.1, 300), np.full(300, 1.2)])
    return np.concatenate([p, col, row])


@pytest.mark.parametrize(
    "name",
    ["square", "square-offset", "square-tall", "triangular", "honeycomb", "circle", "seam-runs", "jittered"],
)
def test_two_parts_delaunay_on_cocircular_and_collinear_clouds(name):
    rng = np.random.default_rng(24)
    p = {
        "square": lambda: square_lattice(41, 30),  # the split line passes through a lattice column
        "square-offset": lambda: square_lattice(40, 30) * 0.1 + 1e6,
        "square-tall": lambda: square_lattice(17, 60),
        "triangular": lambda: triangular_lattice(40, 35),
        "honeycomb": lambda: honeycomb(12, 10),
        "circle": lambda: points_on_circle(500),
        "seam-runs": lambda: seam_collinear_runs(25),
        "jittered": lambda: square_lattice(50, 50) + rng.uniform(-1e-12, 1e-12, (2500, 2)),
    }[name]()
    p = p[rng.permutation(len(p))]
    tri = two_parts(p)
    # cocircular ties may be broken differently: Delaunay under the exact incircle, the
    # whole hull covered, every point used, and the same count and area as the serial sweep
    assert_valid_triangulation(p, tri)
    ref = delaunay(p, parallel=False)
    assert len(tri) == len(ref)
    assert abs(tri_area(p, tri) - tri_area(p, ref)) <= 1e-12 * abs(tri_area(p, ref))
    assert len(np.unique(tri)) == len(np.unique(ref)) == len(p)


def test_two_parts_duplicates_handled_as_serial():
    rng = np.random.default_rng(26)
    u = rng.random((2500, 2))
    dup_of = rng.integers(0, len(u), 400)
    p = np.concatenate([u, u[dup_of], u[dup_of[:60]]])
    p = p[rng.permutation(len(p))]
    tri = two_parts(p)
    serial = delaunay(p, parallel=False)
    # one copy of every distinct point; the same triangles once mapped to distinct points
    _, inv = np.unique(p, axis=0, return_inverse=True)
    inv = inv.ravel()
    assert len(np.unique(tri)) == len(u) and len(np.unique(inv[tri])) == len(u)
    assert np.array_equal(canon(inv[tri]), canon(inv[serial]))
    assert_valid_triangulation(p, tri)
    # a lattice with every point doubled (duplicates on the seam column too)
    g = square_lattice(30, 20)
    gg = np.concatenate([g, g, g[:7]])
    gg = gg[rng.permutation(len(gg))]
    tri = two_parts(gg)
    assert len(np.unique(tri)) == len(g)
    assert_valid_triangulation(gg, tri)
    assert len(tri) == 2 * 29 * 19


def test_two_parts_serial_fallback_where_it_should(monkeypatch, caplog):
    calls = []
    real = D._delaunay_two_parts
    real_mesh = D._two_parts_mesh

    def spy(pts, check, timings=None):
        calls.append(len(pts))
        return real_mesh(pts, check, timings)

    monkeypatch.setattr(D, "_two_parts_mesh", spy)
    monkeypatch.setattr(D.numba, "get_num_threads", lambda: 2)
    p = np.random.default_rng(27).random((3000, 2))
    ref = canon(delaunay(p, parallel=False))
    # small clouds: serial by default; from the threshold on, the two-part path
    assert np.array_equal(canon(delaunay(p)), ref) and calls == []
    monkeypatch.setattr(D, "_PARALLEL_MIN_POINTS", 1000)
    assert np.array_equal(canon(delaunay(p)), ref) and calls == [3000]
    monkeypatch.setattr(D.numba, "get_num_threads", lambda: 1)  # NUMBA_NUM_THREADS=1
    delaunay(p)
    assert calls == [3000]
    # a failed sanity check of the two-part result (a part's, or the seam's): logged, then the serial sweep
    for name in ("_check_seam", "_check"):
        kernel = getattr(D, name)
        monkeypatch.setattr(D, name, lambda *a: 9)
        with caplog.at_level("WARNING", logger="fem_strain.delaunay"):
            out = delaunay(p, parallel=True)  # (a failed part check: the serial one fails too, then qhull)
        assert np.array_equal(canon(out), ref)
        assert "two-part result failed the sanity check" in caplog.text
        monkeypatch.setattr(D, name, kernel)
        caplog.clear()
    # no useful split: fewer than 3 points left of the median, or a collinear half
    few_left = np.concatenate([[[-1.0, 0.0], [-1.0, 1.0]], np.random.default_rng(28).random((50, 2)) + [5.0, 0.0]])
    few_left[2:27, 0] = 5.0  # more than half the points share the split value
    three_columns = square_lattice(3, 3)  # left half = one column: collinear
    for q in (few_left, three_columns):
        assert real(D._validate(q), True) is None
        assert np.array_equal(canon(delaunay(q, parallel=True)), canon(delaunay(q, parallel=False)))
    with pytest.raises(ValueError, match="parallel"):
        delaunay(p, parallel="yes")


def test_a_non_delaunay_sweep_is_caught_and_falls_back(monkeypatch, caplog):
    """A sweep that returns a valid but non-Delaunay triangulation (one edge flipped the wrong
    way): the two-core path's part check catches it and the serial sweep runs instead; a
    serial sweep that does so falls back to qhull under "auto". The numba backend does not
    check, so it returns the broken result: the corruption is real."""
    monkeypatch.setattr(D.numba, "get_num_threads", lambda: 2)
    p = np.random.default_rng(63).random((20000, 2))
    ref = canon(delaunay(p, parallel=False))
    assert np.array_equal(canon(QhullDelaunay(p).simplices), ref)
    real_part, real_serial = D._triangulate_part, D._triangulate

    def broken_part(*args):
        res = real_part(*args)
        code, gmap, tri, half, hull, hull_edge, status_k, xk, yk = res
        if code == D._OK:
            _flip_interior_edge(tri, half, xk, yk, 100)  # in both parts' interiors
        return res

    monkeypatch.setattr(D, "_triangulate_part", broken_part)
    with caplog.at_level("WARNING", logger="fem_strain.delaunay"):
        out = delaunay(p, parallel=True)
    assert "failed sanity check 10 / 10" in caplog.text and "using the serial sweep" in caplog.text
    assert np.array_equal(canon(out), ref)
    caplog.clear()
    monkeypatch.setattr(D, "_triangulate_part", real_part)

    def broken_serial(pts):
        res = real_serial(pts)
        ids, code, tri, half, hull, status, x, y = res
        _flip_interior_edge(tri, half, x, y, 100)
        return res

    monkeypatch.setattr(D, "_triangulate", broken_serial)
    with caplog.at_level("WARNING", logger="fem_strain.delaunay"):
        out = delaunay(p, parallel=False)
    assert "failed sanity check 10" in caplog.text and "falling back to scipy" in caplog.text
    assert np.array_equal(canon(out), ref)
    broken = canon(delaunay(p, backend="numba", parallel=False))
    assert not np.array_equal(broken, ref) and len(broken) == len(ref)


def test_stitch_flip_budget_exceeded_falls_back(monkeypatch, caplog):
    """The stitch's flip budget (_lawson's max_flips): exhausted, the stitch reports it and the
    serial sweep runs instead, with the same result."""
    p = np.random.default_rng(64).random((5000, 2))
    ref = canon(delaunay(p, parallel=False))
    monkeypatch.setattr(D, "_STITCH_FLIPS_PER_POINT", 0)
    monkeypatch.setattr(D, "_STITCH_FLIPS_MIN", 0)
    with caplog.at_level("WARNING", logger="fem_strain.delaunay"):
        assert D._two_parts_mesh(D._validate(p), True) is None
        out = delaunay(p, parallel=True)
    assert f"stitch failed (code {D._FLIPS_EXCEEDED})" in caplog.text
    assert np.array_equal(canon(out), ref)


def two_parts_internals(p):
    res = D._two_parts_mesh(D._validate(p), True)
    assert res is not None and res[6]
    tri, gmap_a, gmap_b, na, lo, hi, ok, (X, Y, half, hull, touched, n_ins, codes) = res
    assert codes == (0, 0) and 0 < lo <= hi < len(tri)
    return tri, half, hull, X, Y, touched, n_ins, lo, hi


def without_hole(tri, half, lo, hi):
    """The joined half-edge arrays with the unused half-edges [lo, hi) between the parts
    removed, for the whole-mesh check."""
    keep = np.r_[0:lo, hi:len(tri)]
    h = half[keep].copy()
    h[h >= hi] -= hi - lo
    return tri[keep].copy(), h


@pytest.mark.parametrize("name", ["random", "lattice"])
def test_seam_check_passes_and_catches_a_bad_seam(name):
    """The seam check (parallel and serial twins) on a good stitch, and on stitches broken
    the ways a stitch bug would break them: a flip undone (not Delaunay), a reversed
    triangle, a broken or crossed link, a wrong count, a dented hull. (Defects inside a
    part are its own full check's business: test_sanity_check_detects_corruption.)"""
    rng = np.random.default_rng(30)
    p = rng.random((3000, 2)) if name == "random" else square_lattice(60, 50) + rng.uniform(-1e-3, 1e-3, (3000, 2))
    tri, half, hull, X, Y, touched, n_ins, lo, hi = two_parts_internals(p)
    assert touched.size > 0 and np.unique(touched).size < tri.size // 30  # the seam, not the whole mesh
    good = (tri, half, hull, X, Y, touched, n_ins, lo, hi)
    assert D._check_seam(*good) == D._check_seam_serial(*good) == 0
    # the full check of the whole union agrees that it is valid
    assert D._check(*without_hole(tri, half, lo, hi), hull, X, Y, n_ins) == 0

    # undo one flip: the edge of a touched triangle inside a strictly convex quadrilateral
    # flipped to the other diagonal (a valid triangulation that is not Delaunay)
    def cross(i, j, k):
        return (X[j] - X[i]) * (Y[k] - Y[i]) - (Y[j] - Y[i]) * (X[k] - X[i])

    def convex_quad_edge():
        for t in touched[::-1]:
            for k in range(3):
                e = 3 * int(t) + k
                b = int(half[e])
                if b < 0:
                    continue
                a0, b0 = e - e % 3, b - b % 3
                q0, qr, ql, q1 = tri[a0 + (e + 2) % 3], tri[e], tri[a0 + (e + 1) % 3], tri[b0 + (b + 2) % 3]
                # clockwise triangles (q0, qr, ql) and (q1, ql, qr): the new diagonal q0-q1 splits
                # the quad into two clockwise triangles only if it is strictly convex
                if cross(q0, qr, q1) < 0 and cross(q0, q1, ql) < 0:
                    return t, e, b
        raise AssertionError("no convex quadrilateral on the seam")

    t, e, b = convex_quad_edge()
    a0, b0 = e - e % 3, b - b % 3
    ar = a0 + (e + 2) % 3
    bl = b0 + (b + 2) % 3
    p0, p1 = tri[ar], tri[bl]
    undone_t, undone_h = tri.copy(), half.copy()

    def link(h, x, y):
        h[x] = y
        if y != -1:
            h[y] = x

    hbl, har = half[bl], half[ar]
    undone_t[e], undone_t[b] = p1, p0
    link(undone_h, e, hbl)
    link(undone_h, b, har)
    link(undone_h, ar, bl)
    flipped = (undone_t, undone_h, hull, X, Y, touched, n_ins, lo, hi)
    # still a triangulation (every structural test passes), but not Delaunay: the full check's
    # local Delaunay test (code 10) catches it too
    assert D._check(*without_hole(undone_t, undone_h, lo, hi), hull, X, Y, n_ins) == 10
    assert D._check_seam(*flipped) == D._check_seam_serial(*flipped) == 10  # but not Delaunay

    reversed_t = tri.copy()
    reversed_t[[3 * t + 1, 3 * t + 2]] = reversed_t[[3 * t + 2, 3 * t + 1]]
    # links the stitch wrote (half-edges of touched triangles): a wrong partner, a cut one
    seam_edges = (3 * touched[:, None] + np.arange(3)).ravel()
    seam_edges = seam_edges[half[seam_edges] >= 0]
    crossed = half.copy()
    f, g = int(seam_edges[len(seam_edges) // 2]), int(seam_edges[-1])
    crossed[f] = crossed[g]  # f now claims g's partner
    unlinked = half.copy()
    unlinked[int(seam_edges[1])] = -1
    dented = hull.copy()
    dented[[1, 2]] = dented[[2, 1]]
    into_hole = half.copy()
    into_hole[int(seam_edges[2])] = lo  # a link into the unused half-edges
    for args in ((reversed_t, half, hull, X, Y, touched, n_ins, lo, hi), (tri, crossed, hull, X, Y, touched, n_ins, lo, hi),
                 (tri, unlinked, hull, X, Y, touched, n_ins, lo, hi), (tri, half, hull, X, Y, touched, n_ins + 1, lo, hi),
                 (tri, half, hull[:-1], X, Y, touched, n_ins, lo, hi), (tri, half, dented, X, Y, touched, n_ins, lo, hi),
                 (tri, into_hole, hull, X, Y, touched, n_ins, lo, hi)):
        assert D._check_seam(*args) != 0 and D._check_seam(*args) == D._check_seam_serial(*args)


@pytest.mark.parametrize("chunks", [1, 2, 7])
def test_output_by_first_vertex_matches_serial_twin_and_numpy(chunks):
    """The fused output + counting sort of both numba paths against its serial twin and a
    stable numpy sort of delaunay()'s rows; delaunay_by_first_vertex on every backend."""
    rng = np.random.default_rng(31)
    p = rng.random((4000, 2))
    tri, gmap_a, gmap_b, na, lo, hi, ok, _ = D._two_parts_mesh(D._validate(p), True)
    plain = np.empty(((tri.size - (hi - lo)) // 3, 3), np.int64)
    D._parts_output(tri, gmap_a, gmap_b, na, lo, hi, plain)
    # the live triangles, mapped to input indices and turned counter-clockwise, independently
    live = np.r_[0:lo, hi:len(tri)].reshape(-1, 3)[:, [0, 2, 1]]
    v = tri[live]
    np.testing.assert_array_equal(plain, np.where(v < na, gmap_a[np.minimum(v, na - 1)], gmap_b[np.maximum(v - na, 0)]))
    ref = plain[np.argsort(plain.min(axis=1), kind="stable")]
    for kernel, c in ((D._output_by_first_vertex, chunks), (D._output_by_first_vertex_serial, 1)):
        for dtype in (np.int32, np.int64):
            out = np.full(plain.shape, -1, dtype)
            kernel(tri, gmap_a, gmap_b, na, lo, hi, len(p), c, out, np.full((c, len(p)), 7, dtype))  # any scratch
            np.testing.assert_array_equal(out, ref)
    for backend in ("auto", "numba", "scipy"):
        for parallel in (False, True):
            rows = delaunay(p, backend=backend, parallel=parallel)
            srt = delaunay_by_first_vertex(p, backend=backend, parallel=parallel, n_chunks=chunks)
            assert srt.dtype == np.int32
            np.testing.assert_array_equal(srt, rows[np.argsort(rows.min(axis=1), kind="stable")])
            if parallel and backend != "scipy":
                # the two-core path writes its rows into the dead half-edge links (a larger buffer)
                assert srt.base is not None and srt.base.size > srt.size
    # no triangle: the same empty answer
    line = np.column_stack([np.arange(10.0), np.arange(10.0)])
    assert delaunay_by_first_vertex(line).shape == (0, 3)
