"""Geometry of a shortened sandbox: top surface, wedge slope, forward thrusts.

Coordinates follow the sandbox scene: x horizontal (m), y vertical up (m),
base at y = 0, the mobile wall on the right at ``wall_x`` moving toward
x = 0, so the *foreland* is at small x and the *hinterland* at the wall.
All lengths are in metres, angles in degrees.

Every number is taken by a fixed, documented procedure so that a geologist
can redo it by hand on a picture of the snapshot:

* :func:`surface_profile` - the top surface, one value per x-bin.
* :func:`fit_surface_slope` / :func:`surface_slope` - the surface slope of the
  wedge (the inset of the paper's Fig. 8a).
* :func:`decollement_uplift` - how far a layer (the microbead décollement) is
  carried up above its reference height, inside and outside the pop-ups.
* :func:`critical_taper` - Dahlen's (1984) minimum stable surface slope of a dry,
  cohesionless wedge on a flat base: what a slope should be compared with.
* :func:`forward_thrusts` - forward (foreland-vergent) thrusts reaching the
  surface, their count and mean spacing (Buiter et al. 2006 count forward
  thrusts only), from layer offsets (always available), from the map of
  broken bonds, or from a per-particle strain indicator (``fem_strain``).

A forward thrust here is a shear zone whose hanging wall moves up and toward
the foreland; its plane therefore dips toward the mobile wall (it goes deeper
as x increases).  A back thrust dips toward the foreland.  A pop-up is a
forward thrust plus a back thrust bounding a raised block.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

__all__ = [
    "critical_taper",
    "surface_profile",
    "SlopeFit",
    "fit_surface_slope",
    "surface_slope",
    "ThrustResult",
    "layer_interfaces",
    "forward_thrusts",
    "forward_thrusts_from_layers",
    "forward_thrusts_from_points",
    "strain_indicator",
    "inertial_number",
    "stack_top",
    "PopUp",
    "pop_ups",
    "DecollementUplift",
    "decollement_uplift",
    "persistent",
    "local_shear_rate",
    "local_inertial_numbers",
]


# --------------------------------------------------------------------------- helpers
def _as_xy(positions) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"positions must have shape (N, 2), got {p.shape}")
    return p


def _as_radius(radius, n: int) -> np.ndarray:
    r = np.asarray(radius, dtype=np.float64)
    if r.ndim == 0:
        r = np.full(n, float(r))
    if r.shape != (n,):
        raise ValueError(f"radius must have shape ({n},), got {r.shape}")
    return r


def _bin_edges(lo: float, hi: float, width: float) -> np.ndarray:
    if not (np.isfinite(width) and width > 0):
        raise ValueError(f"bin width must be a positive number, got {width!r}")
    if not hi > lo:
        raise ValueError(f"empty x range [{lo}, {hi}]")
    n = max(1, int(np.ceil((hi - lo) / width - 1e-9)))
    return lo + width * np.arange(n + 1)


def _binned_max(x, v, edges) -> np.ndarray:
    idx = np.searchsorted(edges, x, side="right") - 1
    ok = (idx >= 0) & (idx < len(edges) - 1)
    out = np.full(len(edges) - 1, -np.inf)
    np.maximum.at(out, idx[ok], v[ok])
    out[~np.isfinite(out)] = np.nan
    return out


def _binned_median(x, v, edges) -> tuple[np.ndarray, np.ndarray]:
    """Median of ``v`` per x-bin (NaN where empty) and the count per bin."""
    nb = len(edges) - 1
    idx = np.searchsorted(edges, x, side="right") - 1
    ok = (idx >= 0) & (idx < nb)
    idx, v = idx[ok], np.asarray(v, dtype=np.float64)[ok]
    order = np.lexsort((v, idx))
    idx, v = idx[order], v[order]
    counts = np.bincount(idx, minlength=nb)
    start = np.concatenate(([0], np.cumsum(counts)[:-1]))
    med = np.full(nb, np.nan)
    has = counts > 0
    lo = start[has] + (counts[has] - 1) // 2
    hi = start[has] + counts[has] // 2
    med[has] = 0.5 * (v[lo] + v[hi])
    return med, counts


# --------------------------------------------------------------------------- surface
def surface_profile(positions, radius, bin_width: float | None = None,
                    x_range: tuple[float, float] | None = None):
    """Top surface of the particle pile, one value per x-bin.

    Procedure: the x-range (default: min to max particle x) is cut into bins of
    ``bin_width`` (default: twice the largest radius, so a bin is never narrower
    than the largest grain and surface grains leave no spurious holes); in each
    bin the surface height is ``max(y + r)`` over the particles whose *centre*
    lies in the bin.

    Parameters
    ----------
    positions : (N, 2) array, m
    radius : (N,) array or scalar, m
    bin_width : float, m
    x_range : (xlo, xhi), m

    Returns
    -------
    x : (B,) bin centres, m
    top : (B,) surface height, m (NaN for empty bins)
    """
    p = _as_xy(positions)
    r = _as_radius(radius, len(p))
    if len(p) == 0:
        raise ValueError("surface_profile needs at least one particle")
    if bin_width is None:
        bin_width = 2.0 * float(r.max())
    lo, hi = x_range if x_range is not None else (float(p[:, 0].min()), float(p[:, 0].max()) + 1e-12)
    edges = _bin_edges(lo, hi, bin_width)
    top = _binned_max(p[:, 0], p[:, 1] + r, edges)
    return 0.5 * (edges[1:] + edges[:-1]), top


@dataclass
class SlopeFit:
    """Result of :func:`fit_surface_slope`.

    ``slope_deg`` is the angle of the least-squares line through the profile
    points ``(x, top)`` between ``toe_x`` and the wall; positive when the
    surface rises toward the mobile wall.  ``slope_deg`` is NaN when fewer than
    3 bins lie in the wedge (no wedge yet).
    """

    slope_deg: float
    toe_x: float
    wall_x: float
    intercept: float
    x: np.ndarray = field(repr=False)
    top: np.ndarray = field(repr=False)
    threshold: float = 0.0


def fit_surface_slope(positions, radius, wall_x: float, layer_top: float,
                      threshold: float | None = None, bin_width: float | None = None,
                      wall_margin: float | None = None, x_min: float = 0.0) -> SlopeFit:
    """Surface slope of the thrust wedge, in degrees.

    Procedure (the paper's Fig. 8a inset):

    1. Top-surface profile ``top(x)`` by :func:`surface_profile` on bins of
       ``bin_width`` (default 2 x largest radius) from ``x_min`` to ``wall_x``.
    2. The bins within ``wall_margin`` of the wall (default one bin) are left
       out: grains dragged along the wall are not the wedge surface.
    3. The *toe* is found walking from the wall toward the foreland: it is the
       foreland edge of the contiguous run of bins, starting at the wall,
       whose surface stands more than ``threshold`` above the undeformed layer
       top ``layer_top`` (default threshold: the mean grain diameter, i.e. about
       the roughness of a flat granular surface).  Empty bins stop the walk.
    4. An ordinary least-squares line ``top = a + b x`` is fitted through the
       bin centres between the toe and the wall; the slope is ``atan(b)`` in
       degrees (positive = surface rising toward the wall).

    Parameters
    ----------
    positions : (N, 2) m; radius : (N,) m
    wall_x : current x of the mobile wall, m
    layer_top : height of the undeformed layer top (3.5 cm x scale), m
    """
    p = _as_xy(positions)
    r = _as_radius(radius, len(p))
    if bin_width is None:
        bin_width = 2.0 * float(r.max())
    if threshold is None:
        threshold = 2.0 * float(r.mean())
    if wall_margin is None:
        wall_margin = bin_width
    # bins are laid out from the wall toward the foreland so the wall edge is exact
    n = max(1, int(np.floor((wall_x - x_min) / bin_width)))
    edges = wall_x - bin_width * np.arange(n, -1, -1)
    top = _binned_max(p[:, 0], p[:, 1] + r, edges)
    xc = 0.5 * (edges[1:] + edges[:-1])
    keep = xc < wall_x - wall_margin
    xc, top = xc[keep], top[keep]
    high = np.isfinite(top) & (top > layer_top + threshold)
    # contiguous run from the wall (last bin) toward the foreland
    i = len(xc) - 1
    while i >= 0 and high[i]:
        i -= 1
    first = i + 1
    sel = slice(first, len(xc))
    xs, ts = xc[sel], top[sel]
    if len(xs) < 3:
        return SlopeFit(float("nan"), float("nan"), float(wall_x), float("nan"), xs, ts, threshold)
    b, a = np.polyfit(xs, ts, 1)
    toe = float(edges[first])
    return SlopeFit(float(np.degrees(np.arctan(b))), toe, float(wall_x), float(a), xs, ts, threshold)


def surface_slope(positions, radius, wall_x: float, layer_top: float, **kw) -> float:
    """Surface slope in degrees; see :func:`fit_surface_slope` for the procedure."""
    return fit_surface_slope(positions, radius, wall_x, layer_top, **kw).slope_deg


# --------------------------------------------------------------------------- thrusts
@dataclass
class ThrustResult:
    """Forward thrusts found at the surface.

    ``x`` are the thrust positions (m), sorted from the foreland toward the
    wall; ``spacing_m`` is the mean distance between neighbouring thrusts
    (NaN for fewer than two); ``method`` says which indicator was used.
    ``back_x`` lists back thrusts found on the way (not counted).
    """

    x: np.ndarray
    method: str
    back_x: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def count(self) -> int:
        return int(len(self.x))

    @property
    def spacing_m(self) -> float:
        return float(np.mean(np.diff(self.x))) if len(self.x) >= 2 else float("nan")


def layer_interfaces(positions, layer, bin_width: float, x_range: tuple[float, float],
                     layers: list[int] | None = None):
    """Median centre height of each layer band per x-bin.

    Returns ``x`` (B,) bin centres and ``z`` (K, B) the median y (m) of the
    particles of layer ``layers[k]`` in each bin (NaN where empty).  The median
    of a band follows the band through folds and fault steps and ignores a few
    stray grains.
    """
    p = _as_xy(positions)
    layer = np.asarray(layer)
    if layer.shape != (len(p),):
        raise ValueError(f"layer must have shape ({len(p)},), got {layer.shape}")
    if layers is None:
        layers = sorted(int(k) for k in np.unique(layer))
    edges = _bin_edges(x_range[0], x_range[1], bin_width)
    z = np.full((len(layers), len(edges) - 1), np.nan)
    for k, lay in enumerate(layers):  # a handful of layers, vectorised inside
        m = layer == lay
        if m.any():
            z[k], _ = _binned_median(p[m, 0], p[m, 1], edges)
    return 0.5 * (edges[1:] + edges[:-1]), z


def _peaks(signal: np.ndarray, threshold: float, min_sep_bins: int) -> np.ndarray:
    """Indices of maxima of ``signal`` above ``threshold``, greedy non-maximum
    suppression keeping the highest peak within ``min_sep_bins``."""
    s = np.where(np.isfinite(signal), signal, -np.inf)
    cand = np.flatnonzero(s > threshold)
    cand = cand[np.argsort(-s[cand], kind="stable")]
    taken: list[int] = []
    for c in cand:  # peaks are few; this loop is over candidate bins, not particles
        if all(abs(c - t) >= min_sep_bins for t in taken):
            taken.append(int(c))
    return np.array(sorted(taken), dtype=np.int64)


def _rolling_nanmedian(v: np.ndarray, half: int) -> np.ndarray:
    pad = np.concatenate((np.full(half, np.nan), v, np.full(half, np.nan)))
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)
    with np.errstate(all="ignore"), _quiet():
        return np.nanmedian(win, axis=1)


class _quiet:
    """Silence numpy's 'All-NaN slice' RuntimeWarning (empty bins are expected)."""

    def __enter__(self):
        import warnings
        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


def _window_offsets(x: np.ndarray, z: np.ndarray, gap: int, w: int, tilt_half: int) -> np.ndarray:
    """Step of a profile ``z(x)`` at each bin, insensitive to a uniform tilt.

    step(i) = mean(z over the ``w`` bins on the wall side beyond ``gap`` bins)
    - mean(z over the ``w`` bins on the foreland side beyond ``gap`` bins)
    - tilt(i) * (distance between the two windows' mean x), where tilt(i) is
    the median, within ``tilt_half`` bins of i, of the gradient dz/dx taken
    over ``w`` bins (a median, so a fault ramp, a minority of the bins, does
    not bias it).
    Positive = the profile steps up toward the wall; a uniformly tilted
    profile gives 0; NaN where a side has fewer than half its bins (next to
    the wall or the box end, or over empty bins).  The gap skips the bins
    where a dipping fault mixes footwall and hanging-wall grains of a band.
    """
    nb = len(z)
    valid = np.isfinite(z)
    zz = np.where(valid, z, 0.0)
    xx = np.where(valid, x, 0.0)
    cs = [np.concatenate(([0.0], np.cumsum(a))) for a in (valid.astype(float), xx, zz)]
    i = np.arange(nb)

    def sums(a, b):
        a, b = np.clip(a, 0, nb), np.clip(b, 0, nb)
        return [c[b] - c[a] for c in cs]

    nf, sxf, szf = sums(i - gap - w, i - gap)
    nw, sxw, szw = sums(i + 1 + gap, i + 1 + gap + w)
    # gradients over a lag of w bins: grain-scale noise of single bins would
    # otherwise dominate the tilt, and the tilt is multiplied by the window distance
    lag = max(1, min(w, nb - 1))
    grad = np.full(nb, np.nan)
    grad[:nb - lag] = (z[lag:] - z[:-lag]) / (x[lag:] - x[:-lag])
    tilt = _rolling_nanmedian(grad, tilt_half)
    tilt = np.where(np.isfinite(tilt), tilt, 0.0)
    with np.errstate(all="ignore"):
        step = (szw / nw - szf / nf) - tilt * (sxw / nw - sxf / nf)
    # a window cut short by the wall, the box end or empty bins is noise: need half of it
    need = max(1, (w + 1) // 2)
    return np.where((nf >= need) & (nw >= need), step, np.nan)


def forward_thrusts_from_layers(positions, layer, wall_x: float, layer_thickness: float,
                                interfaces: list[int] | None = None,
                                bin_width: float | None = None, window: float | None = None,
                                min_offset: float | None = None,
                                min_separation: float | None = None,
                                gap: float | None = None,
                                x_min: float = 0.0,
                                grain_diameter: float = 0.0) -> ThrustResult:
    """Forward thrusts from the offsets of marker layers.

    Procedure:

    1. For each marker band ``k`` in ``interfaces`` (default: the top two bands
       of the undeformed stack found in the foreland, i.e. the bands a thrust
       crosses just before reaching the surface) take the median centre height
       ``z_k(x)`` on x-bins of ``bin_width`` (default ``layer_thickness / 4``,
       at least one ``grain_diameter``) between ``x_min`` and ``wall_x``.
    2. Step of each band at bin ``x``: ``z_k`` over a ``window`` (default one
       ``layer_thickness``, at least 3 ``grain_diameter``) on the wall side and
       over another on the foreland
       side, both beyond a ``gap``
       (default ``layer_thickness / tan 30deg``, the width over which a 30deg
       fault crosses a band; the band's median ramps up over that width plus
       the horizontal slip) from ``x``; the step is the mean of ``z_k`` in
       the wall-side window minus that in the foreland-side window, minus the
       local tilt times the distance between the windows.  The tilt is the
       median gradient of ``z_k`` (taken over one ``window``) within
       ``3 (gap + window)`` of ``x`` (a median, so the fault ramp itself does
       not bias it).  A forward
       thrust lifts its hanging wall, which lies on the wall side, so it shows
       as a *positive* step; a back thrust as a negative one.  A uniformly
       tilted band (a wedge limb) gives no step at all.
    3. The steps of the chosen bands are averaged (NaN-aware) and the maxima
       of ``|step|`` above ``min_offset`` (default 0.4 ``layer_thickness``,
       at least one ``grain_diameter``: a smaller step is grain-scale noise)
       are kept, at
       least ``min_separation`` apart (default ``2 gap + window``, 2.2 cm at
       full size; the
       highest wins).  A maximum with a positive step is one forward thrust
       at its bin centre; a negative one a back thrust (reported, not
       counted).

    Positions are reported at the top marker band, the nearest to the surface.
    """
    p = _as_xy(positions)
    layer = np.asarray(layer)
    if not layer_thickness > 0:
        raise ValueError(f"layer_thickness must be > 0, got {layer_thickness!r}")
    # a bin narrower than a grain holds 0 or 1 grain of a band: its median is noise
    bin_width = max(layer_thickness / 4, grain_diameter) if bin_width is None else bin_width
    window = max(layer_thickness, 3 * grain_diameter) if window is None else window
    min_offset = max(0.4 * layer_thickness, grain_diameter) if min_offset is None else min_offset
    gap = layer_thickness / np.tan(np.radians(30.0)) if gap is None else gap
    min_separation = 2 * gap + window if min_separation is None else min_separation
    if interfaces is None:
        # bands present in the foreland (first quarter of the box) are the undeformed stack
        fore = p[:, 0] < x_min + 0.25 * (wall_x - x_min)
        stack = np.unique(layer[fore]) if fore.any() else np.unique(layer)
        interfaces = [int(k) for k in stack[-2:]]
    x, z = layer_interfaces(p, layer, bin_width, (x_min, wall_x), interfaces)
    w = max(2, int(round(window / bin_width)))
    g = int(round(gap / bin_width))
    steps = np.array([_window_offsets(x, zk, g, w, 3 * (g + w)) for zk in z])
    with np.errstate(all="ignore"):
        valid = np.isfinite(steps)
        cnt = valid.sum(axis=0)
        mean_step = np.where(cnt > 0, np.where(valid, steps, 0).sum(axis=0) / np.maximum(cnt, 1), np.nan)
    sep = max(1, int(round(min_separation / bin_width)))
    # one non-maximum suppression on |step| so that the weaker, opposite-sign
    # side lobes a step leaves in the fit windows never count as faults
    pk = _peaks(np.abs(mean_step), min_offset, sep)
    fwd = pk[mean_step[pk] > 0]
    back = pk[mean_step[pk] < 0]
    return ThrustResult(x[fwd], "layers", x[back])


def forward_thrusts_from_points(x, y, weight, surface_x, surface_top, depth: float,
                                bin_width: float, min_weight: float,
                                min_separation: float, min_dip_deg: float = 10.0,
                                method: str = "points") -> ThrustResult:
    """Forward thrusts from a weighted point cloud (broken bonds or strained particles).

    Procedure:

    1. Keep the points less than ``depth`` below the local surface
       (``surface_top`` interpolated at the point's x): the shallow band the
       thrusts cross on their way to the surface.
    2. Sum their weights on x-bins of ``bin_width`` and then over a running
       window of ``depth / tan(30 deg)`` (the horizontal footprint, in that
       band, of a fault dipping 30 deg), so one fault gives one maximum, at
       about the x where it crosses the middle of the band.
    3. Keep the maxima whose windowed sum is at least ``min_weight``, at least
       ``min_separation`` apart (greedy, highest first).
    4. For each maximum, the weighted principal axis of the kept points within
       half a footprint of it gives the zone's orientation.  If it goes deeper
       as x increases (``dy/dx < -tan(min_dip_deg)``) it dips toward the mobile
       wall: a forward thrust.  The opposite sign is a back thrust (reported,
       not counted); flatter zones are not classified.
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    wgt = np.broadcast_to(np.asarray(weight, float), x.shape)
    st = np.asarray(surface_top, float)
    good = np.isfinite(st)
    if len(x) == 0 or good.sum() < 2:
        return ThrustResult(np.zeros(0), method)
    local_top = np.interp(x, np.asarray(surface_x, float)[good], st[good])
    sel = (local_top - y < depth) & (wgt > 0)
    x, y, wgt = x[sel], y[sel], wgt[sel]
    if len(x) < 3:
        return ThrustResult(np.zeros(0), method)
    footprint = depth / np.tan(np.radians(30.0))
    nwin = max(1, int(round(footprint / bin_width)))
    edges = _bin_edges(float(x.min()) - footprint, float(x.max()) + footprint, bin_width)
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2)
    hist = np.bincount(idx, weights=wgt, minlength=len(edges) - 1)
    windowed = np.convolve(hist, np.ones(nwin), mode="same")
    centres = 0.5 * (edges[1:] + edges[:-1])
    sep = max(1, int(round(min_separation / bin_width)))
    pk = _peaks(windowed, min_weight - 1e-12, sep)
    fwd, back = [], []
    tan_min = np.tan(np.radians(min_dip_deg))
    for k in pk:  # a few peaks, not particles
        xc = centres[k]
        m = np.abs(x - xc) <= 0.5 * footprint + bin_width
        if m.sum() < 3:
            continue
        ww = wgt[m] / wgt[m].sum()
        mx, my = (ww * x[m]).sum(), (ww * y[m]).sum()
        dx, dy = x[m] - mx, y[m] - my
        cov = np.array([[(ww * dx * dx).sum(), (ww * dx * dy).sum()],
                        [(ww * dx * dy).sum(), (ww * dy * dy).sum()]])
        _, evecs = np.linalg.eigh(cov)
        vx, vy = evecs[:, 1]
        if abs(vx) < 1e-12:
            continue
        slope = vy / vx
        if slope < -tan_min:
            fwd.append(xc)
        elif slope > tan_min:
            back.append(xc)
    return ThrustResult(np.array(sorted(fwd)), method, np.array(sorted(back)))


def strain_indicator(shear_max: np.ndarray, threshold: float = 0.1) -> np.ndarray:
    """Per-particle thrust weight from a strain field: ``shear_max`` where it
    exceeds ``threshold`` (localised shear), else 0."""
    s = np.asarray(shear_max, float)
    return np.where(np.isfinite(s) & (s > threshold), s, 0.0)


def forward_thrusts(positions, radius, layer, wall_x: float, layer_thickness: float,
                    broken_xy=None, shear_max=None, method: str = "auto",
                    **kw) -> ThrustResult:
    """Forward thrusts reaching the surface, by the best indicator available.

    ``method``:

    * ``"layers"``: :func:`forward_thrusts_from_layers` (marker-band offsets;
      needs only positions and the ``layer`` index, so it always works), with
      ``grain_diameter`` the mean particle diameter;
    * ``"bonds"``: :func:`forward_thrusts_from_points` on the broken-bond
      positions ``broken_xy`` (M, 2), weight 1 each, shallow band one layer
      thickness deep, bins of ``layer_thickness / 4``, at least 8 breaks in a
      fault's footprint, zones at least 2 layer thicknesses apart;
    * ``"strain"``: the same on particle centres weighted by
      :func:`strain_indicator` of ``shear_max`` (from ``fem_strain``); a zone
      needs a summed weight of 2 (e.g. 10 particles at shear_max 0.2);
    * ``"auto"`` (default): ``"layers"``.  Layer offsets are what the paper
      and Buiter et al. read off their pictures; the other two are there to
      cross-check it.
    """
    p = _as_xy(positions)
    r = _as_radius(radius, len(p))
    if method in ("auto", "layers"):
        kw.setdefault("grain_diameter", 2.0 * float(r.mean()))
        return forward_thrusts_from_layers(p, layer, wall_x, layer_thickness, **kw)
    sx, stop = surface_profile(p, r, x_range=(0.0, wall_x))
    common = dict(depth=layer_thickness, bin_width=layer_thickness / 4,
                  min_separation=2 * layer_thickness)
    common.update(kw)
    if method == "bonds":
        b = np.zeros((0, 2)) if broken_xy is None else np.asarray(broken_xy, float).reshape(-1, 2)
        common.setdefault("min_weight", 8.0)
        return forward_thrusts_from_points(b[:, 0], b[:, 1], 1.0, sx, stop, method="bonds", **common)
    if method == "strain":
        if shear_max is None:
            raise ValueError("method='strain' needs shear_max (per particle)")
        common.setdefault("min_weight", 2.0)
        return forward_thrusts_from_points(p[:, 0], p[:, 1], strain_indicator(shear_max),
                                           sx, stop, method="strain", **common)
    raise ValueError(f"unknown thrust method {method!r}; use auto, layers, bonds or strain")


# --------------------------------------------------------------------------- quasi-static check
def inertial_number(wall_speed: float, height: float, d_mean: float, rho: float,
                    g: float = 9.81, solid_fraction: float = 1.0) -> float:
    """Inertial number ``I = gamma_dot * d * sqrt(rho / P)`` of the wedge.

    Estimates: shear rate ``gamma_dot = wall_speed / height`` (the wall's speed
    spread over the wedge height at the wall), pressure
    ``P = solid_fraction * rho * g * height / 2`` (lithostatic at mid-height;
    ``rho`` the grain density, ``solid_fraction * rho`` the bulk density).
    ``I < 1e-3`` is quasi-static (GDR MiDi 2004).
    """
    if height <= 0 or d_mean <= 0 or rho <= 0 or solid_fraction <= 0:
        raise ValueError("height, d_mean, rho and solid_fraction must be > 0")
    gamma_dot = abs(wall_speed) / height
    pressure = solid_fraction * rho * g * height / 2
    return float(gamma_dot * d_mean * np.sqrt(rho / pressure))


# --------------------------------------------------------------------------- structures over time
def stack_top(positions, radius, x_range: tuple[float, float], bin_width: float | None = None) -> float:
    """Measured height of a flat layer top (m): the median of :func:`surface_profile`
    over ``x_range`` (the undeformed foreland of the reference).  The wedge toe is
    where the surface rises above this (plus a grain), so the toe follows the
    real packing, not the nominal 3.5 cm."""
    x, top = surface_profile(positions, radius, bin_width=bin_width, x_range=x_range)
    good = np.isfinite(top)
    if not good.any():
        raise ValueError(f"no particles in x range {x_range}")
    return float(np.median(top[good]))


@dataclass
class PopUp:
    """A raised block between a forward thrust (foreland side, ``forward_x``) and a
    back thrust (wall side, ``back_x``); ``x`` its centre (m)."""

    forward_x: float
    back_x: float

    @property
    def x(self) -> float:
        return 0.5 * (self.forward_x + self.back_x)

    @property
    def width(self) -> float:
        return self.back_x - self.forward_x


def pop_ups(forward_x, back_x, max_width: float) -> list[PopUp]:
    """Pop-ups: each back thrust paired with the nearest forward thrust on its
    foreland side (smaller x), when no other thrust lies between them and they are
    at most ``max_width`` apart (a pop-up of conjugate 30 deg faults through a
    stack of height H is about 2 H / tan 30 = 3.5 H wide at the surface).  The
    forward thrust of a pop-up is still a forward thrust (Buiter et al. count it);
    a forward thrust bounds at most one pop-up."""
    fx = np.sort(np.asarray(forward_x, float))
    bx = np.sort(np.asarray(back_x, float))
    events = sorted([(float(x), "f") for x in fx] + [(float(x), "b") for x in bx])
    out, used = [], set()
    for k in range(1, len(events)):
        (x0, t0), (x1, t1) = events[k - 1], events[k]
        if t0 == "f" and t1 == "b" and x1 - x0 <= max_width and (k - 1) not in used:
            out.append(PopUp(x0, x1))
            used.add(k - 1)
    return out


@dataclass
class DecollementUplift:
    """Height of a layer's centre line above its reference height, per x-bin.

    x: bin centres (m); uplift: median height of the layer's particles in each bin
    minus the reference height (m; NaN where the bin holds fewer than ``min_count``
    of them); inside: bins inside an excluded span (a pop-up).  ``max_m`` / ``x_max_m``
    over every bin, ``max_outside_m`` / ``x_max_outside_m`` over the bins outside the
    spans (NaN when there is none)."""

    x: np.ndarray
    uplift: np.ndarray
    inside: np.ndarray
    max_m: float
    x_max_m: float
    max_outside_m: float
    x_max_outside_m: float


def _nanargmax_or_nan(x, v):
    good = np.isfinite(v)
    if not good.any():
        return float("nan"), float("nan")
    k = int(np.argmax(np.where(good, v, -np.inf)))
    return float(v[k]), float(x[k])


def decollement_uplift(positions, in_layer, reference_height: float, x_range: tuple[float, float],
                       bin_width: float, exclude=(), min_count: int = 3) -> DecollementUplift:
    """How far a layer is carried up: the median height of its particles per x-bin
    minus ``reference_height`` (its median height on the flat reference).

    positions: (N, 2) m; in_layer: (N,) bool, the layer's particles (e.g. the
    microbeads); x_range: the bins' extent (m); exclude: spans ``(x0, x1)`` (m) whose
    bins count as *inside* (pop-ups: the issue's target is that the décollement is
    not carried up more than 1 cm outside them).  A bin is inside when its centre is
    in a span.  A detachment that works keeps the uplift near zero away from the
    pop-ups; a layer folded into a dome under the wedge shows the dome's height.
    """
    p = _as_xy(positions)
    m = np.asarray(in_layer, dtype=bool)
    if m.shape != (p.shape[0],):
        raise ValueError(f"in_layer must have shape ({p.shape[0]},), got {m.shape}")
    if not np.isfinite(reference_height):
        raise ValueError(f"reference_height must be finite, got {reference_height!r}")
    if min_count < 1:
        raise ValueError(f"min_count must be >= 1, got {min_count}")
    edges = _bin_edges(float(x_range[0]), float(x_range[1]), bin_width)
    med, counts = _binned_median(p[m, 0], p[m, 1], edges)
    up = np.where(counts >= min_count, med - reference_height, np.nan)
    xc = 0.5 * (edges[:-1] + edges[1:])
    inside = np.zeros(len(xc), bool)
    for x0, x1 in exclude:
        lo, hi = min(x0, x1), max(x0, x1)
        inside |= (xc >= lo) & (xc <= hi)
    mx, xm = _nanargmax_or_nan(xc, up)
    mo, xo = _nanargmax_or_nan(xc, np.where(inside, np.nan, up))
    return DecollementUplift(xc, up, inside, mx, xm, mo, xo)


def persistent(x_now, x_prev, max_shift: float, tolerance: float) -> np.ndarray:
    """Mask over ``x_now``: structures (e.g. thrusts at the surface) already present
    in the previous snapshot.  Between two snapshots a structure may be carried
    toward the foreland (smaller x) by at most the wall's displacement
    ``max_shift`` and may wander by ``tolerance`` either way (bin-scale noise),
    so ``x_now`` matches a previous ``x_p`` when ``x_p - max_shift - tolerance <=
    x_now <= x_p + tolerance``.  Matching is one-to-one (best first: inside the
    carried interval, then the smaller shift), so two new structures cannot both
    claim one old one."""
    xn = np.asarray(x_now, float)
    xp = np.asarray(x_prev, float)
    keep = np.zeros(len(xn), bool)
    if len(xn) == 0 or len(xp) == 0:
        return keep
    cand = []
    for i, a in enumerate(xn):   # a handful of thrusts per snapshot
        for j, b in enumerate(xp):
            if b - max_shift - tolerance <= a <= b + tolerance:
                # distance outside the interval of carried positions, then the shift
                cand.append((max(0.0, a - b, (b - max_shift) - a), abs(a - b), i, j))
    taken = set()
    for _, _, i, j in sorted(cand):
        if not keep[i] and j not in taken:
            keep[i] = True
            taken.add(j)
    return keep


# --------------------------------------------------------------------------- local rate
def local_shear_rate(positions, velocities, neighbourhood: float) -> np.ndarray:
    """Per-particle shear rate (1/s) from the velocities of the particles around it.

    The velocity gradient ``L`` at each particle is the least-squares fit of
    ``v_j - v_i = L (x_j - x_i)`` over the particles ``j`` within
    ``neighbourhood`` (m) of it; the shear rate is twice the maximum shear strain
    rate of its symmetric part ``D``: ``2 sqrt(((Dxx - Dyy) / 2)^2 + Dxy^2)``
    (``gamma_dot`` of simple shear ``v_x = gamma_dot y``; a rigid rotation gives
    0).  NaN where fewer than 3 neighbours or a degenerate neighbourhood."""
    from scipy.spatial import cKDTree
    p = _as_xy(positions)
    v = _as_xy(velocities)
    n = len(p)
    tree = cKDTree(p)
    pairs = tree.query_pairs(neighbourhood, output_type="ndarray")
    out = np.full(n, np.nan)
    if len(pairs) == 0:
        return out
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    dx = p[j] - p[i]
    dv = v[j] - v[i]
    # normal equations per particle: A = sum dx dx^T (2x2), B = sum dv dx^T (2x2), L = B A^-1
    a = np.zeros((n, 2, 2))
    b = np.zeros((n, 2, 2))
    np.add.at(a, i, dx[:, :, None] * dx[:, None, :])
    np.add.at(b, i, dv[:, :, None] * dx[:, None, :])
    cnt = np.bincount(i, minlength=n)
    det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
    scale = np.einsum("kii->k", a) ** 2
    ok = (cnt >= 3) & (det > 1e-6 * scale)
    inv = np.zeros_like(a)
    inv[ok, 0, 0] = a[ok, 1, 1] / det[ok]
    inv[ok, 1, 1] = a[ok, 0, 0] / det[ok]
    inv[ok, 0, 1] = -a[ok, 0, 1] / det[ok]
    inv[ok, 1, 0] = -a[ok, 1, 0] / det[ok]
    grad = b @ inv
    dxx, dyy = grad[:, 0, 0], grad[:, 1, 1]
    dxy = 0.5 * (grad[:, 0, 1] + grad[:, 1, 0])
    rate = 2.0 * np.sqrt((0.5 * (dxx - dyy)) ** 2 + dxy ** 2)
    out[ok] = rate[ok]
    return out


def local_inertial_numbers(positions, velocities, radius, rho: float, solid_fraction: float,
                           g: float = 9.81, neighbourhood: float | None = None,
                           min_depth: float | None = None, bin_width: float | None = None) -> np.ndarray:
    """Per-particle inertial number ``I = gamma_dot d sqrt(rho / P)``.

    ``gamma_dot``: :func:`local_shear_rate` over ``neighbourhood`` (default 3 mean
    diameters); ``d`` the mean diameter; ``P = solid_fraction rho g depth`` the
    lithostatic pressure at the particle's depth below the local top surface
    (:func:`surface_profile`), the depth floored at ``min_depth`` (default two mean
    diameters: the free surface has no pressure and would give infinite I).
    NaN where the shear rate is undefined."""
    p = _as_xy(positions)
    r = _as_radius(radius, len(p))
    d = 2.0 * float(r.mean())
    neighbourhood = 3.0 * d if neighbourhood is None else neighbourhood
    min_depth = 2.0 * d if min_depth is None else min_depth
    rate = local_shear_rate(p, velocities, neighbourhood)
    sx, top = surface_profile(p, r, bin_width=bin_width)
    good = np.isfinite(top)
    local_top = np.interp(p[:, 0], sx[good], top[good])
    depth = np.maximum(local_top - p[:, 1], min_depth)
    pressure = solid_fraction * rho * g * depth
    return rate * d * np.sqrt(rho / pressure)


def critical_taper(phi_deg: float, phi_base_deg: float, base_dip_deg: float = 0.0) -> float:
    """Minimum stable surface slope (deg) of a dry, cohesionless critical wedge.

    Dahlen's (1984) exact solution of the critical Coulomb wedge without pore
    fluid: internal friction ``phi_deg``, basal friction ``phi_base_deg`` (the
    décollement's, or the base's where the wedge slides on it), base dipping
    ``base_dip_deg`` toward the backstop.  The slope ``alpha`` solves
    ``alpha + beta = psi_b - psi_0(alpha)`` with ``psi_b = (asin(sin phi_b /
    sin phi) - phi_b) / 2`` and ``psi_0 = (asin(sin alpha / sin phi) - alpha) / 2``
    (the compressive, lower branch).  A growing wedge sits at this slope:
    weaker inside or stronger at the base makes it steeper.  Small angles give
    the linear theory's ``(beta + mu_b) / (1 + K)``, ``K = 2 sin phi / (1 - sin phi)``
    (Davis et al. 1983).  ``ValueError`` unless ``0 <= phi_base < phi < 90``.
    """
    phi, phib, beta = (np.radians(float(v)) for v in (phi_deg, phi_base_deg, base_dip_deg))
    if not (0.0 <= phib < phi < np.pi / 2) or not np.isfinite(beta):
        raise ValueError(f"critical_taper: needs 0 <= phi_base < phi < 90 deg, got phi {phi_deg!r}, "
                         f"phi_base {phi_base_deg!r}, base dip {base_dip_deg!r}")
    psi_b = 0.5 * (np.arcsin(np.sin(phib) / np.sin(phi)) - phib)

    def excess(alpha):
        return alpha + beta - psi_b + 0.5 * (np.arcsin(np.sin(alpha) / np.sin(phi)) - alpha)

    # excess rises monotonically in alpha on [0, phi] (d/d alpha > 1/2): bisection
    lo, hi = -beta if beta > 0 else 0.0, phi
    if excess(lo) > 0 or excess(hi) < 0:
        raise ValueError(f"critical_taper: no critical slope in [0, phi] for phi {phi_deg!r}, "
                         f"phi_base {phi_base_deg!r}, base dip {base_dip_deg!r}")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if excess(mid) > 0:
            hi = mid
        else:
            lo = mid
        if hi - lo < 1e-13:
            break
    return float(np.degrees(0.5 * (lo + hi)))
