"""Strain maps on the deformed (or reference) configuration, with matplotlib.

Signed fields (shear strain, rotation, normal strains) use a diverging map
centred on zero (``J`` and the stretches on 1), so shortening and extension or
the sense of shear read at a glance; magnitudes (``shear_max``, ``von_mises``,
``d2min``, ``distortion``) use a sequential map. Flagged particles without a
value are left blank, never painted as zero.

Colour limits
-------------
By default they are robust percentiles of the valid values (``percentile=99``:
the 1st and 99th percentiles; symmetric about the centre for signed fields;
magnitudes such as ``shear_max`` or ``distortion`` anchored at their natural 0;
particle attributes such as ``layer`` over their whole range), so a few extreme
particles do not wash the map out. The colour bar label says
which percentile was used, and when the limits clip the data the colour bar
gets extend arrows at the clipped end(s). Explicit ``vmin`` / ``vmax`` fix the
scale (a single bound of a signed field is mirrored about its centre).

One scale for several maps (two stages of a run, the frames of a movie):
pass the same explicit ``vmin`` / ``vmax`` to every call, or compute one
:class:`ColorScale` from all results with :func:`color_scale` and pass it as
``scale=``::

    s = color_scale([res_2cm, res_4cm], "E12")      # percentiles over both stages
    plot_field(res_2cm, "E12", "e12_2cm.png", scale=s)
    plot_field(res_4cm, "E12", "e12_4cm.png", scale=s)

For movies, :func:`render_frame` draws one frame into an RGB array of a fixed
size (fixed scale, fixed axes via :func:`common_extent`).
"""
from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from ._atomic import atomic_path
from .errors import InputError, did_you_mean
from .result import check_configuration

__all__ = [
    "ColorScale",
    "check_scale_options",
    "color_scale",
    "color_scale_from_percentiles",
    "common_extent",
    "draw_field",
    "plot_field",
    "plot_fields",
    "png_bytes",
    "render_frame",
]

# fields whose natural centre is not 0
_CENTRE = {"J": 1.0, "stretch1": 1.0, "stretch2": 1.0}
_SEQUENTIAL = {"distortion": "viridis", "shear_max": "magma", "von_mises": "magma", "d2min": "magma"}
# the bound a magnitude cannot cross: the automatic scale is anchored there (0 = undeformed)
_NATURAL_MAX = {"distortion": 0.0}
_NATURAL_MIN = {"shear_max": 0.0, "von_mises": 0.0, "d2min": 0.0}
_DIVERGING = "RdBu_r"


@dataclass(frozen=True)
class ColorScale:
    """A colour scale for one field: limits, colour map, colour-bar label and extend arrows.

    extend: ``"neither"``, ``"min"``, ``"max"`` or ``"both"``: which ends of the data the
    limits clip (over every result the scale was computed from).
    """

    name: str
    vmin: float
    vmax: float
    cmap: str
    label: str
    extend: str = "neither"


def _as_results(results):
    if hasattr(results, "fields") and hasattr(results, "valid"):
        return [results]
    out = list(results)
    if not out:
        raise InputError("color_scale: no result given")
    return out


def _is_attribute(result, name) -> bool:
    """A particle attribute carried from the snapshots (``layer``, ``type``, ``vx``...), not a field."""
    return name not in result.fields and name in (getattr(result, "attrs", None) or {})


def _scalar_values(result, name) -> np.ndarray:
    """The values of scalar field (or particle attribute) ``name`` (InputError if absent or a tensor)."""
    if _is_attribute(result, name):
        return np.asarray(result.attrs[name], dtype=float)
    if name not in result.fields:
        known = list(result.fields) + list(getattr(result, "attrs", None) or {})
        raise InputError(f"field {name!r} was not computed{did_you_mean(name, known)}; "
                         f"present: {', '.join(result.fields)}"
                         + (f"; particle attributes: {', '.join(result.attrs)}" if getattr(result, "attrs", None)
                            else ""))
    v = np.asarray(result[name], dtype=float)
    if v.ndim != 1:
        raise InputError(f"field {name!r} is a tensor; plot one of its components (e.g. E11, E12) or a scalar")
    return v


def _check_cmap(cmap):
    if cmap is None:
        return None
    import matplotlib

    if not isinstance(cmap, str) or cmap not in matplotlib.colormaps:
        raise InputError(f"unknown colour map {cmap!r}{did_you_mean(cmap, list(matplotlib.colormaps))}; "
                         "see matplotlib's colormap reference (e.g. RdBu_r, viridis, magma, coolwarm)")
    return cmap


def _check_limit(value, what):
    if value is None:
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a number, got {value!r}") from None
    if not np.isfinite(value):
        raise InputError(f"{what} must be finite, got {value!r}")
    return value


def _ordinal(p: float) -> str:
    """1 -> '1st', 99 -> '99th', 97.5 -> '97.5th'."""
    text = f"{p:g}"
    if not float(p).is_integer():
        return text + "th"
    k = int(p)
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return text + suffix


def check_scale_options(*, vmin=None, vmax=None, cmap=None, percentile=99.0):
    """Validate colour options before any work: ``(vmin, vmax, cmap, percentile)`` or InputError."""
    vmin = _check_limit(vmin, "vmin")
    vmax = _check_limit(vmax, "vmax")
    cmap = _check_cmap(cmap)
    if vmin is not None and vmax is not None and not vmin < vmax:
        raise InputError(f"vmin must be below vmax, got vmin={vmin:g}, vmax={vmax:g}")
    try:
        percentile = float(percentile)
    except (TypeError, ValueError):
        raise InputError(f"percentile must be a number in (50, 100], got {percentile!r}") from None
    if not 50.0 < percentile <= 100.0:
        raise InputError(f"percentile must be in (50, 100], got {percentile!r}")
    return vmin, vmax, cmap, percentile


def color_scale(results, name: str, *, vmin=None, vmax=None, cmap=None, percentile: float = 99.0) -> ColorScale:
    """One colour scale for field ``name`` over one :class:`~fem_strain.StrainResult` or several.

    results: a StrainResult, or an iterable of them (frames of a series, stages of a run):
        the percentiles are taken over the valid values of all of them together.
    vmin, vmax: explicit limits (either may be None: it then comes from the percentile;
        for a signed field a single given bound is mirrored about the field's centre).
    cmap: a matplotlib colour-map name (default: diverging ``RdBu_r`` for signed fields,
        ``viridis`` / ``magma`` for magnitudes).
    percentile: upper percentile of the automatic limits, in (50, 100]; the lower one is
        ``100 - percentile`` (default 99: the 1st and 99th percentiles).
    """
    results = _as_results(results)
    vmin, vmax, cmap, percentile = check_scale_options(vmin=vmin, vmax=vmax, cmap=cmap, percentile=percentile)
    values = []
    for r in results:
        v = _scalar_values(r, name)
        values.append(v[np.asarray(r.valid, dtype=bool) & np.isfinite(v)])
    v = np.concatenate(values) if values else np.empty(0)
    attribute = _is_attribute(results[0], name)
    if attribute:  # layer, type, velocity...: the whole range, no percentile clipping
        percentile = 100.0
    if v.size:
        low, high = (float(t) for t in np.percentile(v, [100.0 - percentile, percentile]))
        data_min, data_max = float(v.min()), float(v.max())
    else:
        low = high = data_min = data_max = None
    source = results[0].attr_sources.get(name, "current") if attribute else None
    return _make_scale(name, low, high, data_min, data_max, n_maps=len(results), attribute_source=source,
                       vmin=vmin, vmax=vmax, cmap=cmap, percentile=percentile)


def color_scale_from_percentiles(name: str, low, high, *, data_min=None, data_max=None, n_maps: int = 1,
                                 vmin=None, vmax=None, cmap=None, percentile: float = 99.0) -> ColorScale:
    """The :func:`color_scale` of field ``name`` from percentiles summarised elsewhere.

    For maps that are not all in memory at once (the frames of a series, read one at a
    time): ``low``/``high`` are the ``100 - percentile`` and ``percentile`` percentiles of the
    valid values (e.g. the smallest 1st and largest 99th percentile over the frames of
    ``summary.csv``), ``data_min``/``data_max`` the extreme values if known (for the colour
    bar's extend arrows; unknown extremes are taken as clipped, since percentile limits
    clip by construction). Same scale, label and colour map as :func:`color_scale`.
    """
    vmin, vmax, cmap, percentile = check_scale_options(vmin=vmin, vmax=vmax, cmap=cmap, percentile=percentile)
    low = _check_limit(low, "low percentile")
    high = _check_limit(high, "high percentile")
    return _make_scale(name, low, high, _check_limit(data_min, "data_min"), _check_limit(data_max, "data_max"),
                       n_maps=int(n_maps), attribute_source=None, vmin=vmin, vmax=vmax, cmap=cmap,
                       percentile=percentile)


def _make_scale(name, lo, hi, data_min, data_max, *, n_maps, attribute_source, vmin, vmax, cmap,
                percentile) -> ColorScale:
    """Limits, extend arrows and label from the percentiles ``lo``/``hi`` (None: no valid value)."""
    attribute = attribute_source is not None
    sequential = name in _SEQUENTIAL or attribute
    centre = _CENTRE.get(name, 0.0)
    low_p = 100.0 - percentile
    have_data = lo is not None and hi is not None
    p_lo, p_hi = lo, hi  # the percentiles themselves, before natural bounds replace them
    if not have_data:
        lo, hi = (0.0, 1.0) if sequential else (centre - 1.0, centre + 1.0)
    auto = vmin is None and vmax is None
    if sequential:
        lo = _NATURAL_MIN.get(name, lo)
        hi = _NATURAL_MAX.get(name, hi)
        lo_, hi_ = (lo if vmin is None else vmin), (hi if vmax is None else vmax)
    elif auto:
        r = max(abs(hi - centre), abs(centre - lo)) or 1e-12
        lo_, hi_ = centre - r, centre + r
    elif vmin is None:
        lo_, hi_ = 2.0 * centre - vmax, vmax
    elif vmax is None:
        lo_, hi_ = vmin, 2.0 * centre - vmin
    else:
        lo_, hi_ = vmin, vmax
    if not lo_ < hi_:
        if vmin is not None or vmax is not None:
            raise InputError(f"the colour limits of {name!r} are empty: [{lo_:g}, {hi_:g}] "
                             "(give both vmin and vmax)")
        hi_ = lo_ + max(abs(lo_) * 1e-9, 1e-12)  # a uniform field: any small range
    if have_data:
        # round-off beyond a natural bound (distortion = +1e-17) is not clipping
        tol = 1e-12 * max(abs(lo_), abs(hi_))
        if data_min is not None:
            below = data_min < lo_ - tol
        else:  # only percentiles known: a limit at or inside a percentile clips the data beyond it
            below = percentile < 100.0 and p_lo <= lo_ + tol and name not in _NATURAL_MIN
        if data_max is not None:
            above = data_max > hi_ + tol
        else:
            above = percentile < 100.0 and p_hi >= hi_ - tol and name not in _NATURAL_MAX
        below, above = bool(below), bool(above)
    else:
        below = above = False
    extend = {(False, False): "neither", (True, False): "min", (False, True): "max", (True, True): "both"}[
        (below, above)]
    frames = f", {n_maps} maps" if n_maps > 1 else ""
    if auto and attribute:
        how = f"particle attribute from the {attribute_source} snapshot, min-max"
    elif auto and sequential and (name in _NATURAL_MIN or name in _NATURAL_MAX):
        how = (f"0 to {_ordinal(percentile)} percentile" if name in _NATURAL_MIN
               else f"{_ordinal(low_p)} percentile to 0")
    elif auto:
        how = (f"{_ordinal(low_p)}-{_ordinal(percentile)} percentile"
               + ("" if sequential else f", symmetric about {centre:g}"))
    elif vmin is not None and vmax is not None:
        how = "fixed"
    else:
        how = "fixed " + ("max" if vmin is None else "min") + (
            f", mirrored about {centre:g}" if not sequential
            else f", other end {_ordinal(low_p)}-{_ordinal(percentile)} percentile")
    clipped = "; clipped" if extend != "neither" else ""
    label = f"{name} (scale: {how}{frames}{clipped})"
    default_cmap = "viridis" if attribute else _SEQUENTIAL.get(name, _DIVERGING)
    return ColorScale(name=name, vmin=float(lo_), vmax=float(hi_), cmap=cmap or default_cmap, label=label,
                      extend=extend)


def common_extent(results, configuration: str = "current", margin: float = 0.02):
    """(xmin, xmax, ymin, ymax) enclosing the particles of every result (for frames with fixed axes)."""
    _check_configuration(configuration)
    results = _as_results(results)
    pos = np.concatenate([_positions(r, configuration) for r in results])
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    pad = margin * float(np.max(hi - lo) or 1.0)
    return (float(lo[0] - pad), float(hi[0] + pad), float(lo[1] - pad), float(hi[1] + pad))


def _check_configuration(configuration):
    check_configuration(configuration)


def _positions(result, configuration):
    return result.current_positions if configuration == "current" else result.reference_positions


def draw_field(ax, result, name: str, *, scale: ColorScale | None = None, configuration: str = "current",
               title=None, colorbar: bool = True, extent=None, colorbar_orientation=None, **scale_options):
    """Draw scalar field ``name`` of a StrainResult on a matplotlib ``Axes``; returns the artist.

    ``name`` may also be a particle attribute carried by the result (``layer``, ``type``, ``vx``...:
    :attr:`StrainResult.attrs`), drawn over its whole range.

    scale: a :class:`ColorScale` (e.g. shared by several maps); without it one is computed
        from this result with ``scale_options`` (``vmin``, ``vmax``, ``cmap``, ``percentile``;
        see :func:`color_scale`).
    extent: fixed (xmin, xmax, ymin, ymax) axes limits, e.g. :func:`common_extent`.
    colorbar_orientation: ``"vertical"``, ``"horizontal"`` or None (horizontal under a wide,
        flat domain such as a sandbox, where a vertical bar would be too short for its label).
    """
    _check_configuration(configuration)
    v = _scalar_values(result, name)
    if scale is None:
        scale = color_scale(result, name, **scale_options)
    elif scale_options:
        raise InputError(f"give either scale= or {', '.join(scale_options)}, not both")
    pos = _positions(result, configuration)
    ok = np.asarray(result.valid, dtype=bool) & np.isfinite(v)
    if result.mesh is not None and len(result.mesh.triangles):
        import matplotlib.tri as mtri

        tri = result.mesh.triangles
        bad = ~ok[tri].all(axis=1)
        T = mtri.Triangulation(pos[:, 0], pos[:, 1], tri, mask=bad)
        vv = np.where(ok, v, 0.0)  # masked triangles are not drawn; the filler never shows
        art = ax.tripcolor(T, vv, shading="gouraud", cmap=scale.cmap, vmin=scale.vmin, vmax=scale.vmax,
                           rasterized=True)
    else:
        n = max(1, ok.sum())
        size = max(0.2, min(20.0, 2.0e4 / n))
        art = ax.scatter(pos[ok, 0], pos[ok, 1], c=v[ok], s=size, cmap=scale.cmap, vmin=scale.vmin,
                         vmax=scale.vmax, linewidths=0, rasterized=True)
    ax.set_aspect("equal")
    if extent is not None:
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
    ax.set_xlabel("x (m)" if configuration == "current" else "X (m)")
    ax.set_ylabel("y (m)" if configuration == "current" else "Y (m)")
    bad_count = int((~ok).sum())
    ax.set_title(title or f"{name} ({result.method}, {configuration} configuration"
                 + (f", {bad_count} without a value" if bad_count else "") + ")", fontsize=9)
    if colorbar:
        orientation = colorbar_orientation or ("horizontal" if _aspect(pos) < _WIDE else "vertical")
        cb = ax.figure.colorbar(art, ax=ax, shrink=0.8, extend=scale.extend, orientation=orientation,
                                aspect=40 if orientation == "horizontal" else 20)
        # beside a vertical bar the scale note goes on a second line, so it stays within the bar's height
        cb.set_label(scale.label if orientation == "horizontal" else scale.label.replace(" (", "\n(", 1),
                     fontsize=8)
    return art


# below this height/width ratio a domain is "wide": panels stacked in one column, colour bars horizontal
_WIDE = 0.5


def _aspect(pos) -> float:
    span = np.ptp(pos, axis=0) + 1e-300
    return float(np.clip(span[1] / span[0], 0.1, 2.0))


def _figure(result, n_panels, configuration, figsize, dpi):
    from matplotlib.figure import Figure

    aspect = _aspect(_positions(result, configuration))
    wide = aspect < _WIDE
    ncols = 1 if wide else min(n_panels, 2)
    nrows = (n_panels + ncols - 1) // ncols
    if figsize is None:
        width = 9.0 if ncols == 1 else 5.5 * ncols
        # map height + title/axis labels (+ a horizontal colour bar with its label)
        figsize = (width, (0.85 * width / ncols * aspect + (1.6 if wide else 0.9)) * nrows)
    return Figure(figsize=figsize, dpi=dpi, layout="constrained"), nrows, ncols


def _per_field(value, name):
    """``value[name]`` for a per-field dict, else the one value for every field."""
    return value.get(name) if isinstance(value, dict) else value


def plot_fields(result, names, path_or_file, *, configuration: str = "current", title=None, cmap=None,
                vmin=None, vmax=None, percentile: float = 99.0, scale=None, figsize=None, dpi: int = 130):
    """Write a PNG with one panel (and colour bar) per scalar field in ``names``.

    vmin, vmax, cmap: one value for every panel, or ``{field: value}`` per panel.
    scale: a :class:`ColorScale` or ``{field: ColorScale}`` (shared scales; see :func:`color_scale`).
    percentile: of the automatic limits (see :func:`color_scale`).
    figsize: inches; by default sized to the aspect ratio of the particle cloud.
    """
    _check_configuration(configuration)
    names = list(names)
    if not names:
        raise InputError("no field to plot")
    for opt, value in (("vmin", vmin), ("vmax", vmax), ("cmap", cmap), ("scale", scale)):
        if isinstance(value, dict):
            extra = sorted(set(value) - set(names))
            if extra:
                raise InputError(f"{opt} names field(s) that are not plotted: {', '.join(extra)}")
    scales = {}
    for name in names:  # every check before drawing anything
        s = scale.get(name) if isinstance(scale, dict) else scale
        if s is not None and not isinstance(s, ColorScale):
            raise InputError(f"scale must be a ColorScale (see color_scale), got {type(s).__name__}")
        if s is not None and s.name != name:
            raise InputError(f"the scale given is for field {s.name!r}, not {name!r}"
                             + ("; give {field: scale} for several fields" if len(names) > 1 else ""))
        scales[name] = s or color_scale(result, name, vmin=_per_field(vmin, name),
                                        vmax=_per_field(vmax, name), cmap=_per_field(cmap, name),
                                        percentile=percentile)
    import matplotlib

    matplotlib.use("Agg", force=False)
    fig, nrows, ncols = _figure(result, len(names), configuration, figsize, dpi)
    for k, name in enumerate(names):
        ax = fig.add_subplot(nrows, ncols, k + 1)
        draw_field(ax, result, name, scale=scales[name], configuration=configuration,
                   title=title if len(names) == 1 else None)
    if len(names) > 1 and title:
        fig.suptitle(title)
    if hasattr(path_or_file, "write"):
        fig.savefig(path_or_file, format="png")
    else:
        with atomic_path(path_or_file, suffix=".png") as tmp:
            fig.savefig(tmp, format="png")
    return path_or_file


def plot_field(result, name: str, path_or_file, *, configuration: str = "current", title=None, cmap=None,
               vmin=None, vmax=None, percentile: float = 99.0, scale: ColorScale | None = None, figsize=None,
               dpi: int = 130):
    """Write a PNG map of scalar field ``name`` of a StrainResult to a path or binary file.

    vmin, vmax: fixed colour limits (default: percentiles, see :func:`color_scale`);
    give the same values (or the same ``scale=``) to maps that must share one scale.
    cmap: matplotlib colour-map name. configuration: ``"current"`` (deformed) or ``"reference"``.
    """
    return plot_fields(result, (name,), path_or_file, configuration=configuration, title=title, cmap=cmap,
                       vmin=vmin, vmax=vmax, percentile=percentile, scale=scale, figsize=figsize, dpi=dpi)


def render_frame(result, name: str, *, scale: ColorScale, configuration: str = "current", title=None,
                 extent=None, figsize=(8.0, 4.5), dpi: int = 100) -> np.ndarray:
    """One movie frame: field ``name`` of ``result`` drawn with a fixed ``scale`` -> (H, W, 3) uint8 RGB.

    Every frame of a series rendered with the same ``scale`` (:func:`color_scale` over all
    frames), ``extent`` (:func:`common_extent` over all frames), ``figsize`` and ``dpi`` has the
    same pixel size, colours and axes, ready for a GIF/MP4 writer.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not isinstance(scale, ColorScale):
        raise InputError(f"render_frame needs a ColorScale (see color_scale), got {type(scale).__name__}")
    fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    draw_field(ax, result, name, scale=scale, configuration=configuration, title=title, extent=extent)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()


def png_bytes(result, name: str, **kwargs) -> bytes:
    """The PNG of :func:`plot_field` as bytes (for HTTP responses)."""
    buf = io.BytesIO()
    plot_field(result, name, buf, **kwargs)
    return buf.getvalue()
