"""An animated GIF of one field over a whole series (Pillow, no ffmpeg).

Every frame is drawn on its deformed configuration by :func:`fem_strain.plot.render_frame`
with **one colour scale for the whole series** (so colours compare across frames): the
smallest 1st and largest 99th percentile over all frames of the series summary (symmetric
about the field's centre for signed fields, anchored at 0 for magnitudes, as
:func:`fem_strain.plot.color_scale` does for a single map), or ``vmin``/``vmax`` given by
hand; the colour bar names the scale and shows extend arrows where it clips. The axes are
fixed to the extent of the first and last frames. Frames are read back from the series
folder one at a time (memory: one result plus the GIF's palette frames).
"""
from __future__ import annotations

import numpy as np

from ._atomic import atomic_path
from .errors import InputError

__all__ = ["series_scale", "write_movie"]


def _num(v):
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if np.isfinite(v) else None


def _summary_values(summary, key):
    return [v for v in (_num(r.get(key)) for r in summary) if v is not None]


def series_scale(summary, field: str, vmin=None, vmax=None, cmap=None):
    """The :class:`~fem_strain.plot.ColorScale` of ``field`` over a whole series summary.

    summary: rows as in ``summary.csv`` (``{field}_p1``, ``{field}_p99`` and, when present,
    ``{field}_min``, ``{field}_max`` per frame).
    """
    from .plot import color_scale_from_percentiles

    lows, highs = _summary_values(summary, f"{field}_p1"), _summary_values(summary, f"{field}_p99")
    mins, maxs = _summary_values(summary, f"{field}_min"), _summary_values(summary, f"{field}_max")
    complete = len(mins) == len(lows) and len(maxs) == len(highs)  # older summaries have no min/max
    return color_scale_from_percentiles(
        field, min(lows) if lows else None, max(highs) if highs else None,
        data_min=min(mins) if mins and complete else None, data_max=max(maxs) if maxs and complete else None,
        n_maps=max(len(lows), 1), vmin=vmin, vmax=vmax, cmap=cmap, percentile=99.0)


def _figsize(extent) -> tuple[float, float]:
    """A figure shaped like the run (a sandbox is long and low), room for the colour bar."""
    aspect = (extent[3] - extent[2]) / max(extent[1] - extent[0], 1e-300)
    return 9.0, float(np.clip(9.0 * aspect + 1.8, 2.8, 8.0))


def write_movie(series, field: str, path, *, vmin=None, vmax=None, labels=None, fps: float = 4.0,
                dpi: int = 100, cmap=None) -> int:
    """Write ``path`` (a GIF) with one frame per analysed frame of ``series``; returns the frame count.

    series: a :class:`~fem_strain.StrainSeries` (written to a folder or in memory).
    labels: {frame name: text} shown above each frame (default: name and step).
    """
    from PIL import Image

    from .plot import common_extent, render_frame

    if not len(series):
        raise InputError("the series has no analysed frame to animate")
    if not (isinstance(fps, (int, float)) and np.isfinite(fps) and 0.0 < fps <= 100.0):
        raise InputError(f"fps must be a number in (0, 100], got {fps!r}")
    scale = series_scale(series.summary, field, vmin, vmax, cmap)
    rows = {r["frame"]: r for r in series.summary}
    names = list(series.names)
    extent = common_extent([series[n] for n in dict.fromkeys([names[0], names[-1]])])
    figsize = _figsize(extent)
    frames = []
    for name, result in series:
        if field not in result.fields:
            raise InputError(f"field {field!r} is not in the series outputs; present: {', '.join(result.fields)}")
        text = (labels or {}).get(name)
        if text is None:
            step = rows.get(name, {}).get("step", "")
            text = f"{name}" + (f"   step {step}" if step not in ("", None) else "")
        rgb = render_frame(result, field, scale=scale, title=f"{field}   {text}", extent=extent,
                           figsize=figsize, dpi=dpi)
        # a palette image per frame: a third of the RGB memory, and what a GIF stores anyway
        frames.append(Image.fromarray(rgb).quantize(colors=256, method=Image.Quantize.MEDIANCUT))
    with atomic_path(path, suffix=".gif") as tmp:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:],
                       duration=round(1000.0 / fps), loop=0)
    return len(frames)
