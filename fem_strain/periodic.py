"""Periodic boxes: unwrapping, minimum image, and ghost particles across the seams.

A periodic snapshot (``Snapshot.periodic``) holds positions wrapped into its cell
(as LAMMPS writes ``x y``), optionally with the image flags ``ix``, ``iy`` as
attributes. The cell has the origin ``(xlo, ylo)`` and the edge vectors
``a = (Lx, 0)`` and ``b = (tilt, Ly)`` (LAMMPS's restricted triclinic cell; an
orthogonal box has tilt 0); each snapshot has its own cell, so a deforming cell
(biaxial, simple shear with a tilting box) is handled.

:func:`prepare_pair` turns a periodic pair into one ordinary (non-periodic)
point cloud that every method can use unchanged:

1. true displacements: from the image flags of both snapshots along an axis
   (``x + ix a + iy b``), else by the minimum image convention in the current
   cell, refused with an InputError when a displacement comes so close to half
   the box (within :data:`MIN_IMAGE_MARGIN` mean spacings) that it cannot be
   told from its periodic image;
2. the canonical image: every particle's reference position wrapped into the
   reference cell, and its current position moved by the same integer cell
   vectors of the *current* cell (the same periodic image in both);
3. ghost particles: copies of the particles within a boundary layer of each
   periodic edge, shifted by the reference cell's vectors in the reference and
   by the current cell's vectors in the current configuration, so that the
   Delaunay mesh, neighbour searches and grids see across the seam. The current
   vector matching the reference ``b`` is chosen with the mean deformation
   gradient: after LAMMPS flips a sheared cell's tilt (``b_c`` becomes
   ``F b - a``), the ghosts still sit where the lattice puts them.

After the method ran, :func:`drop_ghosts` keeps the real particles' values (and
the triangles between real particles) only.
"""
from __future__ import annotations

import math
import re

import numpy as np

from .errors import InputError

__all__ = ["wrap_positions", "unwrapped", "prepare_pair", "drop_ghosts", "PeriodicPair", "MIN_IMAGE_MARGIN"]

#: Without image flags, a minimum-image displacement within this many mean
#: particle spacings of half the box length (along a periodic axis) is refused:
#: near a wrap of the displacement field, particles sit there.
MIN_IMAGE_MARGIN = 3.0

#: Ghost layer thickness in mean particle spacings (at least; longer method
#: length scales such as an LSQ cutoff or an FD grid spacing widen it).
GHOST_LAYERS = 4.0

_SEAM = 1e-9  # fractional tolerance of the seam (see prepare_pair)


def _cell(snapshot):
    o, a, b = snapshot.cell()
    return o, a, b


def _fractional(P, o, a, b):
    """Fractional coordinates ``(fa, fb)`` of points ``P`` (N, 2) in the cell ``o + fa a + fb b``."""
    fb = (P[:, 1] - o[1]) / b[1]
    fa = (P[:, 0] - o[0] - fb * b[0]) / a[0]
    return fa, fb


def wrap_positions(positions, box, tilt=0.0, periodic=(True, True)):
    """Wrap ``positions`` (N, 2) into the cell along the periodic axes.

    Returns ``(wrapped, ix, iy)`` with int64 image flags such that
    ``positions = wrapped + ix a + iy b`` (``a = (Lx, 0)``, ``b = (tilt, Ly)``);
    flags of non-periodic axes are 0. This is how unwrapped coordinates
    (``xu yu``) become the wrapped-plus-image-flags form snapshots hold.
    """
    P = np.asarray(positions, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    o = box[:, 0]
    a = np.array([box[0, 1] - box[0, 0], 0.0])
    b = np.array([float(tilt), box[1, 1] - box[1, 0]])
    n = P.shape[0]
    iy = np.zeros(n, dtype=np.int64)
    ix = np.zeros(n, dtype=np.int64)
    W = P.copy()
    if periodic[1]:
        iy = np.floor((W[:, 1] - o[1]) / b[1]).astype(np.int64)
        W -= iy[:, None] * b
    if periodic[0]:
        ix = np.floor((W[:, 0] - o[0] - (W[:, 1] - o[1]) / b[1] * b[0]) / a[0]).astype(np.int64)
        W -= ix[:, None] * a
    return W, ix, iy


def _image_flags(snapshot, axis_name):
    v = snapshot.attrs.get(axis_name)
    if v is None:
        return None
    if v.dtype.kind == "f":
        r = np.round(v)
        if not np.array_equal(r, v):
            return None  # not image flags (some other quantity named like them)
    return np.asarray(v, dtype=np.int64)


def unwrapped(snapshot):
    """Positions with the image flags applied, and which axes that made exact.

    Returns ``(positions (N, 2), known (bool, bool))``: ``known[k]`` is True when
    axis k is not periodic or the snapshot's image flags unwrap it (for a
    tilted cell, x also needs ``iy``).
    """
    P = snapshot.positions
    px, py = snapshot.periodic
    if not (px or py):
        return P, (True, True)
    _, a, b = _cell(snapshot)
    ix = _image_flags(snapshot, "ix") if px else None
    iy = _image_flags(snapshot, "iy") if py else None
    out = P
    if iy is not None:
        out = out + iy[:, None] * b
    if ix is not None:
        out = out + ix[:, None] * a
    known_y = (not py) or iy is not None
    known_x = (not px) or (ix is not None and (known_y or b[0] == 0.0))
    return out, (known_x, known_y)


class PeriodicPair:
    """The canonical, ghost-extended point cloud of a periodic pair.

    ``X``, ``x``: (n, 2) canonical reference / current positions of the real
    particles (reference wrapped into its cell); ``X_all``, ``x_all``,
    ``radius_all``: with the ghosts appended; ``source``: (n_ghost,) index of the
    real particle each ghost copies; ``info``: a dict for ``StrainResult.info``.
    """

    __slots__ = ("X", "x", "X_all", "x_all", "radius_all", "source", "n", "info")


def _min_image(d, a, b, axes, L, margin, ids):
    """Minimum-image displacements ``d`` (in place) along the unresolved periodic ``axes``."""
    if axes[1]:
        m = np.round(d[:, 1] / b[1])
        d -= m[:, None] * b
    if axes[0]:
        n = np.round(d[:, 0] / a[0])
        d -= n[:, None] * a
    for k, name in enumerate("xy"):
        if not axes[k]:
            continue
        limit = 0.5 * L[k] - margin
        bad = np.abs(d[:, k]) > limit
        if bad.any():
            from .snapshot import _first

            raise InputError(
                f"periodic {name} axis without image flags: {int(bad.sum())} particle(s) (ids {_first(ids[bad])}) "
                f"moved by up to {np.abs(d[:, k]).max():.6g} m along {name}, within {margin:.3g} m "
                f"({MIN_IMAGE_MARGIN:g} mean spacings) of half the box length {L[k]:.6g} m: the minimum image "
                f"convention cannot tell such a displacement from its periodic image. Dump the image flags "
                f"(dump custom ... ix iy) or unwrapped coordinates (xu yu), or compare closer snapshots")
    return d


def _matching_edges(X, x, a_r, b_r, a_c, b_c, periodic):
    """Current lattice vectors ``(a', b')`` that the reference edges ``a_r``, ``b_r`` map to.

    The current cell's own ``b_c`` may differ from the image of ``b_r`` by a multiple of
    ``a_c`` (a flipped tilt); the mean deformation gradient of the (unwrapped)
    displacements says which lattice vector ``b_c + k a_c`` is the image of ``b_r``.
    """
    if not periodic[0] or not periodic[1] or X.shape[0] < 3:
        return a_c, b_c
    dX = X - X.mean(axis=0)
    dx = x - x.mean(axis=0)
    G = dX.T @ dX
    if abs(np.linalg.det(G)) <= 1e-12 * max(np.trace(G) ** 2, 1e-300):
        return a_c, b_c
    F = (dx.T @ dX) @ np.linalg.inv(G)  # least-squares mean deformation gradient
    k = round(float((F @ b_r - b_c)[0] / a_c[0]))
    return a_c, b_c + k * a_c


def _shift(P, ka, kb, a, b):
    """``P - ka a - kb b`` (None: no shift along that edge)."""
    if ka is None and kb is None:
        return P
    out = P.copy()
    if ka is not None:
        out -= ka[:, None] * a
    if kb is not None:
        out -= kb[:, None] * b
    return out


def ghost_width(method: str, options: dict, spacing: float) -> float:
    """Boundary layer (metres, reference configuration) to replicate across each periodic edge.

    At least :data:`GHOST_LAYERS` mean spacings: the FEM mesh filter and patch
    recovery reach about two rings of neighbours; an LSQ cutoff or neighbour
    count, or an FD grid spacing, widen it so that every real particle sees its
    full neighbourhood.
    """
    w = GHOST_LAYERS * spacing
    if method == "lsq":
        cut = options.get("cutoff") or options.get("cutoff_factor", 2.0) * spacing
        if options.get("k"):
            cut = max(cut, 2.0 * math.sqrt(options["k"] / math.pi) * spacing)
        w = max(w, cut + 2.0 * spacing)
    elif method == "fd":
        h = options.get("grid_spacing") or spacing
        reach = max(options.get("mask_distance", 1.5) * spacing, 2.0 * math.sqrt(options.get("k", 8)) * spacing)
        w = max(w, reach + 4.0 * h)
    return w


def prepare_pair(ref, cur, ri, ci, ids, *, method: str, options: dict) -> PeriodicPair:
    """Canonical positions and ghosts of the paired particles ``ri`` / ``ci`` (see the module docstring)."""
    if ref.periodic != cur.periodic:
        raise InputError(f"reference and current snapshots disagree on the periodic axes "
                         f"({_axes(ref.periodic)} vs {_axes(cur.periodic)})")
    periodic = ref.periodic
    o_r, a_r, b_r = _cell(ref)
    o_c, a_c, b_c = _cell(cur)
    for snap, role in ((ref, "reference"), (cur, "current")):
        _, a, b = _cell(snap)
        if (periodic[0] and not a[0] > 0) or (periodic[1] and not b[1] > 0):
            raise InputError(f"{role} snapshot: a periodic axis has an empty box")
    PR, known_r = unwrapped(ref)
    PC, known_c = unwrapped(cur)
    X = np.ascontiguousarray(PR[ri])
    x_u = np.ascontiguousarray(PC[ci])
    d = x_u - X
    unresolved = tuple(periodic[k] and not (known_r[k] and known_c[k]) for k in range(2))

    # canonical image: reference wrapped into its cell; the same image in the current cell
    fa, fb = _fractional(X, o_r, a_r, b_r)
    # a particle on the seam may come as fa = -1e-17 in one file and 1 - 1e-17 in another: snap
    # both to the lo edge so that every representation picks the same image
    ka = np.floor(fa + _SEAM) if periodic[0] else None
    kb = np.floor(fb + _SEAM) if periodic[1] else None
    # the usual case (a wrapped reference) shifts nobody: skip the (N, 2) temporaries then
    ka = ka if ka is not None and ka.any() else None
    kb = kb if kb is not None and kb.any() else None
    Xc = _shift(X, ka, kb, a_r, b_r)
    if ka is not None:
        fa = fa - ka
    if kb is not None:
        fb = fb - kb
    from .methods.lsq import mean_spacing

    spacing = mean_spacing(Xc)
    if any(unresolved):
        L = (a_c[0], b_c[1])
        margin = min(MIN_IMAGE_MARGIN * spacing, 0.25 * min(L[k] for k in range(2) if unresolved[k]))
        d = _min_image(d, a_c, b_c, unresolved, L, margin, ids)
        x_u = X + d
    # the current cell's edge vectors that the reference edges became (LAMMPS flips a shearing
    # cell's tilt by Lx once it passes Lx/2: then b_c is F b_r - a_c, the same lattice)
    a_m, b_m = _matching_edges(X, x_u, a_r, b_r, a_c, b_c, periodic)
    xc = _shift(x_u, ka, kb, a_m, b_m)

    # ghosts: images whose reference position lies within w of the cell (perpendicular distance)
    w = ghost_width(method, options, spacing)
    area = a_r[0] * b_r[1]
    wa = w * math.hypot(b_r[0], b_r[1]) / area if periodic[0] else 0.0  # distance between the b-edges is area/|b|
    wb = w / b_r[1] if periodic[1] else 0.0
    ra = range(-math.ceil(wa), math.ceil(wa) + 1) if periodic[0] else range(0, 1)
    rb = range(-math.ceil(wb), math.ceil(wb) + 1) if periodic[1] else range(0, 1)
    # only particles within the layer of an edge have ghosts: select them once (a thin band of a big cloud)
    near = np.zeros(fa.shape[0], dtype=bool)
    if periodic[0]:
        near |= (fa < wa) | (fa >= 1.0 - wa)
    if periodic[1]:
        near |= (fb < wb) | (fb >= 1.0 - wb)
    cand = np.flatnonzero(near)
    ca, cb = fa[cand], fb[cand]
    gX, gx, src = [], [], []
    for na in ra:
        for nb in rb:
            if na == 0 and nb == 0:
                continue
            sel = np.ones(cand.shape[0], dtype=bool)
            if periodic[0]:
                sel &= (ca + na >= -wa) & (ca + na < 1.0 + wa)
            if periodic[1]:
                sel &= (cb + nb >= -wb) & (cb + nb < 1.0 + wb)
            idx = cand[sel]
            if idx.size == 0:
                continue
            gX.append(Xc[idx] + na * a_r + nb * b_r)
            gx.append(xc[idx] + na * a_m + nb * b_m)
            src.append(idx)
    out = PeriodicPair()
    out.n = Xc.shape[0]
    out.X, out.x = Xc, xc
    out.source = np.concatenate(src) if src else np.empty(0, dtype=np.intp)
    out.X_all = np.ascontiguousarray(np.vstack([Xc] + gX))
    out.x_all = np.ascontiguousarray(np.vstack([xc] + gx))
    r = None if ref.radius is None else ref.radius[ri]
    out.radius_all = None if r is None else np.ascontiguousarray(np.concatenate([r, r[out.source]]))
    out.info = {
        "periodic": {
            "axes": _axes(periodic),
            "unwrapped_by": {name: ("image flags" if not unresolved[k] else "minimum image")
                             for k, name in enumerate("xy") if periodic[k]},
            "ghosts": int(out.source.size),
            "ghost_width": float(w),
        }
    }
    return out


def _axes(periodic) -> str:
    return "".join(n for n, p in zip("xy", periodic) if p) or "none"


def drop_ghosts(out, n: int):
    """Restrict a method's output (``MethodOutput``) to the first ``n`` (real) particles, in place."""
    out.H = out.H[:n]
    out.flags = {k: v[:n] for k, v in out.flags.items()}
    out.warnings = [w for w in (_real_warning(w, out.flags) for w in out.warnings) if w]
    out.extra = {k: (v[:n] if isinstance(v, np.ndarray) and v.ndim >= 1 else v) for k, v in out.extra.items()}
    if out.triangles is not None:
        m = out.triangles.shape[0]
        keep = (out.triangles < n).all(axis=1)  # triangles across a seam join real particles to ghosts
        out.triangles = out.triangles[keep]
        if "n_triangles" in out.info:  # the mesh statistics of the method counted the ghosts' triangles
            out.info["n_triangles_with_ghosts"] = out.info["n_triangles"]
            out.info["n_triangles"] = int(keep.sum())
        if out.element is not None:
            out.element = {k: _rows(v, m, keep) for k, v in out.element.items()}
    return out


def _real_warning(message: str, flags: dict) -> str | None:
    """A method's warning restated for the real particles: dropped when only ghosts were
    flagged, its leading particle count corrected, otherwise marked as counting ghosts."""
    names = [k for k in re.findall(r"flags\['(\w+)'\]", message) if k in flags]
    if not names:
        return message
    count = int(np.logical_or.reduce([flags[k] for k in names]).sum())
    if count == 0:
        return None
    fixed, k = re.subn(r"^\d+ particle\(s\)", f"{count} particle(s)", message)
    return fixed if k else message + " (counts include the ghost copies across the periodic seams)"


class _DeferredRows:
    """The rows ``keep`` of an (m, ...) array evaluated on first use (a callable), themselves evaluated on first use;
    a class, not a closure, so results stay picklable (Dask ships them between processes)."""

    def __init__(self, value, m, keep):
        self._value, self._m, self._keep = value, m, keep

    def __call__(self):
        return _rows(self._value(), self._m, self._keep)


def _rows(value, m, keep):
    if isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == m:
        return value[keep]
    if callable(value):  # an array evaluated on first use (fem's element gradients): its rows when it is
        return _DeferredRows(value, m, keep)
    if isinstance(value, dict):
        return {k: _rows(v, m, keep) for k, v in value.items()}
    return value
