"""An animated GIF of one field over a whole series (matplotlib's Pillow writer, no ffmpeg).

Every frame is drawn on its deformed configuration with **one colour scale for
the whole series** (so colours compare across frames): the 1st-99th percentile
range over all frames from the series summary, symmetric about zero for signed
fields, or ``vmin``/``vmax`` given by hand. Frames are read back from the
series folder one at a time (memory: one frame plus the GIF's frames).
"""
from __future__ import annotations

import numpy as np

from ._atomic import atomic_path
from .errors import InputError

__all__ = ["series_scale", "write_movie"]


def _num(v):
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def series_scale(summary, field: str, vmin=None, vmax=None) -> tuple[float, float]:
    """The colour limits of ``field`` over a whole series summary (rows as in summary.csv)."""
    lows = [_num(r.get(f"{field}_p1")) for r in summary]
    highs = [_num(r.get(f"{field}_p99")) for r in summary]
    lows = [v for v in lows if v is not None and np.isfinite(v)]
    highs = [v for v in highs if v is not None and np.isfinite(v)]
    lo = min(lows) if lows else 0.0
    hi = max(highs) if highs else 1.0
    if lo < 0.0 < hi:  # signed field: centre the diverging map on zero
        r = max(-lo, hi)
        lo, hi = -r, r
    if vmin is not None:
        lo = float(vmin)
    if vmax is not None:
        hi = float(vmax)
    if not hi > lo:
        hi = lo + (abs(lo) * 1e-6 or 1e-12)
    return lo, hi


def _grow(box, pos):
    ext = np.array([pos[:, 0].min(), pos[:, 0].max(), pos[:, 1].min(), pos[:, 1].max()])
    if box is None:
        return ext
    return np.array([min(box[0], ext[0]), max(box[1], ext[1]), min(box[2], ext[2]), max(box[3], ext[3])])


def write_movie(series, field: str, path, *, vmin=None, vmax=None, labels=None, fps: float = 4.0,
                dpi: int = 100, cmap=None) -> int:
    """Write ``path`` (a GIF) with one frame per analysed frame of ``series``; returns the frame count.

    series: a :class:`~fem_strain.StrainSeries` (written to a folder or in memory).
    labels: {frame name: text} shown above each frame (default: name and step).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import matplotlib.tri as mtri
    from matplotlib.animation import PillowWriter

    if not len(series):
        raise InputError("the series has no analysed frame to animate")
    lo, hi = series_scale(series.summary, field, vmin, vmax)
    signed = lo < 0.0 < hi
    cm = cmap or ("RdBu_r" if signed else "viridis")
    rows = {r["frame"]: r for r in series.summary}
    names = list(series.names)
    box = None
    for name in dict.fromkeys([names[0], names[-1]]):  # the first and last frames bound a run's extent
        box = _grow(box, series[name].current_positions)
    aspect = (box[3] - box[2]) / max(box[1] - box[0], 1e-300)
    # a figure shaped like the run (a sandbox is long and low), even pixel sizes for the GIF
    fig, ax = plt.subplots(figsize=(9.0, float(np.clip(9.0 * aspect + 1.4, 2.4, 8.0))), constrained_layout=True)
    sm = plt.cm.ScalarMappable(norm=matplotlib.colors.Normalize(lo, hi), cmap=cm)
    fig.colorbar(sm, ax=ax, shrink=0.9, label=field, fraction=0.05, pad=0.02)
    writer = PillowWriter(fps=fps)
    count = 0
    with atomic_path(path, suffix=".gif") as tmp:
        with writer.saving(fig, str(tmp), dpi):
            for name, result in series:
                if field not in result.fields:
                    raise InputError(f"field {field!r} is not in the series outputs; present: {', '.join(result.fields)}")
                v = np.asarray(result[field], dtype=float)
                if v.ndim != 1:
                    raise InputError(f"field {field!r} is a tensor; animate one of its components (e.g. E12)")
                pos = result.current_positions
                ok = result.valid & np.isfinite(v)
                box = _grow(box, pos)
                ax.clear()
                if result.mesh is not None and len(result.mesh.triangles):
                    tri = result.mesh.triangles
                    T = mtri.Triangulation(pos[:, 0], pos[:, 1], tri, mask=~ok[tri].all(axis=1))
                    ax.tripcolor(T, np.where(ok, v, 0.0), shading="gouraud", cmap=cm, vmin=lo, vmax=hi)
                else:
                    ax.scatter(pos[ok, 0], pos[ok, 1], c=v[ok], s=max(0.2, min(20.0, 2e4 / max(1, ok.sum()))),
                               cmap=cm, vmin=lo, vmax=hi, linewidths=0)
                ax.set_xlim(box[0], box[1])
                ax.set_ylim(box[2], box[3])
                ax.set_aspect("equal")
                ax.set_xlabel("x (m)")
                ax.set_ylabel("y (m)")
                text = (labels or {}).get(name)
                if text is None:
                    step = rows.get(name, {}).get("step", "")
                    text = f"{name}" + (f"   step {step}" if step not in ("", None) else "")
                ax.set_title(f"{field}   {text}", fontsize=9)
                writer.grab_frame()
                count += 1
    plt.close(fig)
    return count
