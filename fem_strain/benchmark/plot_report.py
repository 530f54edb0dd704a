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

__all__ = ["plot_report", "plot_gauge"]

_COLOURS = {"fem": "tab:blue", "fd": "tab:red", "lsq": "tab:green"}
_MARKERS = ["o", "s", "^", "D", "v", "P"]


def plot_report(records, path, *, deformation=None, layout=None, fields=None, dpi=110):
    """Write the error-vs-time PNG for one deformation and layout (default: the first in ``records``)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from .report import DEFAULT_LABEL, FIELDS, pareto_front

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
                if lab == "paper":  # the paper's FD procedure: the yardstick, in black
                    ax.plot(t, e, marker="x", color="k", linestyle="--", markersize=5, alpha=0.8, label="paper FD")
                    continue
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


def plot_gauge(records, path, *, layout=None, dpi=110):
    """Write the error-vs-observation-scale PNG of the noisy deformations (one panel per deformation and size).

    x: the gauge in mean spacings (FEM and FD ``smoothing_factor``, FD's
    default MLS support, LSQ's ``cutoff_factor``); y: the RMS error averaged
    over the fields. The FEM mesh recoveries without a gauge (``adaptive``,
    ``ppr``, ``average``) are horizontal dotted lines.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    recs = [r for r in records if r["deformation"].startswith("noisy_")]
    if not recs:
        raise ValueError("no noisy-deformation records to plot")
    layout = layout or recs[0]["layout"]
    recs = [r for r in recs if r["layout"] == layout]
    panels = sorted({(r["deformation"], r["n_particles"]) for r in recs})
    ncol = min(2, len(panels))
    nrow = int(np.ceil(len(panels) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.6 * ncol, 3.8 * nrow), squeeze=False)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax, (d, n) in zip(axes.ravel(), panels):
        rs = [r for r in recs if r["deformation"] == d and r["n_particles"] == n]
        runs = {}
        for r in rs:
            runs.setdefault((r["method"], r["options_label"]), []).append(r)
        lines = {}
        for (m, lab), fr in runs.items():
            e = float(np.nanmean([r["rms"] for r in fr]))
            g = fr[0].get("gauge_spacings")
            if m == "fem" and g is None:
                if lab not in ("adaptive", "ppr"):
                    continue
                ax.axhline(e, color=_COLOURS["fem"], linestyle=":", linewidth=1.0, alpha=0.8)
                ax.annotate(f"fem {lab}", (1.0, e), xycoords=("axes fraction", "data"), ha="right", va="bottom",
                            fontsize=6, color=_COLOURS["fem"])
                continue
            if g is None or (m == "fd" and not lab.startswith("mls")) or (m == "fd" and "h=" in lab and lab != "mls h=1s"):
                continue
            lines.setdefault(m, []).append((g, e))
        for m, pts in lines.items():
            pts.sort()
            g, e = zip(*pts)
            name = {"fem": "fem gauge (cubic, Wendland)", "fd": "fd MLS support", "lsq": "lsq cutoff"}.get(m, m)
            ax.plot(g, e, marker="o", color=_COLOURS.get(m), label=name)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xticks(sorted({g for pts in lines.values() for g, _ in pts}))
        ax.tick_params(axis="x", labelsize=7)
        ax.set_xlabel("smoothing length / cutoff (mean spacings)")
        ax.set_ylabel("RMS error (mean over fields)")
        ax.set_title(f"{d}, N = {n:.0e}", fontsize=9)
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(fontsize=7)
    fig.suptitle(f"error against the observation scale ({layout} layout; grain-scale noise of "
                 "0.1 spacing on top of the map)", fontsize=10)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return path
