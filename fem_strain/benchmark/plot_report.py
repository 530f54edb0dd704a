"""Plot of the benchmark report: log-log RMS error against run time, one panel per field.

One colour per method. The method's default option set (FEM ``ppr``, FD
``h=1s``, LSQ ``rc=2s``) is drawn as a line through its particle counts; the
other option sets are unconnected markers of the same colour. The grey step
line is the Pareto front over all points of the panel (nothing is both faster
and more accurate than a point on it). Matplotlib with the Agg backend; the
PNG is written atomically.
"""
from __future__ import annotations

import numpy as np

from .._atomic import atomic_path

__all__ = ["plot_report"]

_COLOURS = {"fem": "tab:blue", "fd": "tab:red", "lsq": "tab:green"}
_MARKERS = ["o", "s", "^", "D", "v", "P"]


def plot_report(records, path, *, deformation=None, layout=None, fields=None, dpi=110):
    """Write the error-vs-time PNG for one deformation and layout (default: the first in ``records``)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from .runner import DEFAULT_LABEL, FIELDS, pareto_front

    if not records:
        raise ValueError("no benchmark records to plot")
    deformation = deformation or records[0]["deformation"]
    layout = layout or records[0]["layout"]
    recs = [r for r in records if r["deformation"] == deformation and r["layout"] == layout]
    if not recs:
        raise ValueError(f"no records for deformation {deformation!r} and layout {layout!r}")
    fields = fields or [f for f in FIELDS if any(r["field"] == f for r in recs)]
    ncol = 3
    nrow = int(np.ceil(len(fields) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.4 * nrow), squeeze=False)
    for ax, f in zip(axes.ravel(), fields):
        rf = [r for r in recs if r["field"] == f and np.isfinite(r["rms"]) and r["rms"] > 0]
        methods = list(dict.fromkeys(r["method"] for r in rf))
        for m in methods:
            c = _COLOURS.get(m, None)
            labels = list(dict.fromkeys(r["options_label"] for r in rf if r["method"] == m))
            for li, lab in enumerate(labels):
                pts = sorted((r["time_s"], r["rms"], r["n_particles"]) for r in rf
                             if r["method"] == m and r["options_label"] == lab)
                t, e, _ = zip(*pts)
                default = lab == DEFAULT_LABEL.get(m, labels[0])
                ax.plot(t, e, marker=_MARKERS[li % len(_MARKERS)], color=c, linestyle="-" if default else "none",
                        markersize=5 if default else 4, alpha=1.0 if default else 0.6, label=f"{m} {lab}")
        if rf:
            t = np.array([r["time_s"] for r in rf])
            e = np.array([r["rms"] for r in rf])
            front = pareto_front(t, e)
            o = np.argsort(t[front])
            ax.step(t[front][o], e[front][o], where="post", color="0.4", linewidth=2.5, alpha=0.35,
                    label="Pareto front", zorder=0)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"{f}")
        ax.set_xlabel("compute_strain time (s)")
        ax.set_ylabel("RMS error")
        ax.grid(True, which="both", alpha=0.25)
    spare = axes.ravel()[len(fields):]
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    if len(spare):
        spare[0].axis("off")
        spare[0].legend(handles, labels, loc="center", fontsize=8, frameon=False)
        for ax in spare[1:]:
            ax.axis("off")
    else:
        axes.ravel()[0].legend(fontsize=7)
    sizes = sorted({r["n_particles"] for r in recs})
    fig.suptitle(f"error vs run time: {deformation} deformation, {layout} layout, N = "
                 + ", ".join(f"{n:.0e}" for n in sizes), fontsize=10)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return path
