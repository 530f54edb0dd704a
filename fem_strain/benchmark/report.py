"""The shared names and the text reports of ``fem-strain bench`` (tables, Pareto fronts).

Used by :mod:`.runner` (which runs the cases) and :mod:`.plot_report` (which
draws them), so that neither imports the other.
"""
from __future__ import annotations

import numpy as np

__all__ = ["FIELDS", "BAND_SPACINGS", "DEFAULT_LABEL", "pareto_front", "format_table", "markdown_table",
           "band_table", "gauge_table", "pareto_summary"]

FIELDS = ("E11", "E22", "E12", "J", "distortion")
BAND_SPACINGS = 2.0
#: the option set drawn as the method's line in the plot (others are markers)
DEFAULT_LABEL = {"fem": "adaptive", "fd": "mls h=1s", "lsq": "rc=2s"}


def pareto_front(times, errors):
    """Boolean mask of the points not dominated in (time, error) (both smaller is better)."""
    t = np.asarray(times, dtype=float)
    e = np.asarray(errors, dtype=float)
    ok = np.isfinite(t) & np.isfinite(e)
    front = np.zeros(t.shape, dtype=bool)
    idx = np.where(ok)[0]
    order = idx[np.lexsort((e[idx], t[idx]))]
    best = np.inf
    for i in order:  # a few hundred points at most
        if e[i] < best:
            front[i] = True
            best = e[i]
    return front


def _mark_pareto(records):
    groups = {}
    for i, r in enumerate(records):
        groups.setdefault((r["deformation"], r["layout"], r["field"]), []).append(i)
    for idx in groups.values():
        front = pareto_front([records[i]["time_s"] for i in idx], [records[i]["rms"] for i in idx])
        for i, f in zip(idx, front):
            records[i]["pareto"] = bool(f)


def _runs(records):
    """Records grouped per run (all fields), in order."""
    out = {}
    for r in records:
        key = (r["layout"], r["n_particles"], r["deformation"], r["method"], r["options_label"])
        out.setdefault(key, {})[r["field"]] = r
    return out


def format_table(records, fields=FIELDS) -> str:
    """One line per run: time, memory, flagged, RMS per field, mean interior / boundary RMS over the fields."""
    head = (f"{'layout':9s} {'N':>8s} {'deform':15s} {'method':6s} {'options':14s} {'time_s':>8s} {'MB':>7s} "
            f"{'flag':>5s} " + " ".join(f"{f[:6]:>9s}" for f in fields) + f" {'int':>9s} {'bnd':>9s}")
    lines = [head, "-" * len(head)]
    for (lay, n, d, m, label), fr in _runs(records).items():
        r0 = next(iter(fr.values()))
        rms = " ".join(f"{fr[f]['rms']:9.2e}" if f in fr else f"{'-':>9s}" for f in fields)
        ri = np.nanmean([fr[f]["rms_interior"] for f in fr])
        rb = np.nanmean([fr[f]["rms_boundary"] for f in fr])
        lines.append(f"{lay:9s} {n:8d} {d:15s} {m:6s} {label:14s} {r0['time_s']:8.3f} {r0['peak_mem_mb']:7.1f} "
                     f"{r0['n_flagged']:5d} {rms} {ri:9.2e} {rb:9.2e}")
    return "\n".join(lines)


def markdown_table(records, *, deformation="nonlinear", layout=None, n_particles=None, fields=FIELDS) -> str:
    """A README table (markdown) for one deformation, layout and particle count (default: the largest <= 1e5)."""
    recs = [r for r in records if r["deformation"] == deformation and (layout is None or r["layout"] == layout)]
    if not recs:
        return ""
    layout = layout or recs[0]["layout"]
    recs = [r for r in recs if r["layout"] == layout]
    sizes = sorted({r["n_particles"] for r in recs})
    if n_particles is None:
        n_particles = max([n for n in sizes if n <= 100_000] or sizes[:1])
    recs = [r for r in recs if r["n_particles"] == n_particles]
    lines = [f"{deformation} deformation, {layout} layout, N = {n_particles}; RMS error per field; "
             f"interior / boundary = mean over the fields of the RMS inside / within {BAND_SPACINGS:g} spacings of the boundary",
             "",
             "| method | options | time (s) | " + " | ".join(fields) + " | interior | boundary | flagged | peak MB |",
             "|---|---|---:|" + "---:|" * len(fields) + "---:|---:|---:|---:|"]
    for (lay, n, d, m, label), fr in _runs(recs).items():
        r0 = next(iter(fr.values()))
        ri = np.nanmean([fr[f]["rms_interior"] for f in fr])
        rb = np.nanmean([fr[f]["rms_boundary"] for f in fr])
        cells = " | ".join(f"{fr[f]['rms']:.2e}" + (" *" if fr[f].get("pareto") else "") for f in fields)
        lines.append(f"| {m} | {label} | {r0['time_s']:.3f} | {cells} | {ri:.2e} | {rb:.2e} | {r0['n_flagged']} | {r0['peak_mem_mb']:.0f} |")
    lines.append("")
    lines.append("`*`: on the error/time Pareto front of that field over all sizes and options.")
    return "\n".join(lines)


def _mean_rms(fr, key):
    return float(np.nanmean([fr[f][key] for f in fr]))


def band_table(records, *, markdown=False) -> str:
    """Shear bands: each FEM recovery's and MLS-FD's error relative to FEM area averaging, interior and boundary band.

    Ratios of the mean over the fields of the interior / boundary-band RMS,
    per layout, N and band deformation (``band2`` ... ``band20``: half-width
    in mean spacings).
    """
    runs = _runs(records)
    rows = []
    for (lay, n, d, m, label), fr in runs.items():
        if not d.startswith("band") or (m, label) == ("fem", "average"):
            continue
        base = runs.get((lay, n, d, "fem", "average"))
        if base is None or m == "lsq":
            continue
        ri = _mean_rms(fr, "rms_interior") / _mean_rms(base, "rms_interior")
        rb = _mean_rms(fr, "rms_boundary") / _mean_rms(base, "rms_boundary")
        rows.append((lay, n, d, m, label, ri, rb, _mean_rms(base, "rms_interior"), _mean_rms(base, "rms_boundary")))
    if not rows:
        return ""
    if markdown:
        lines = ["| layout | N | band | method | options | interior / average | boundary / average |",
                 "|---|---:|---|---|---|---:|---:|"]
        lines += [f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]} | {r[5]:.2f} | {r[6]:.2f} |" for r in rows]
    else:
        lines = ["error relative to fem average (mean over the fields of the RMS; average's own RMS in brackets)",
                 f"{'layout':9s} {'N':>8s} {'band':7s} {'method':6s} {'options':14s} {'int/avg':>8s} {'bnd/avg':>8s}"]
        lines += [f"{r[0]:9s} {r[1]:8d} {r[2]:7s} {r[3]:6s} {r[4]:14s} {r[5]:8.2f} {r[6]:8.2f}   "
                  f"(avg {r[7]:.2e} / {r[8]:.2e})" for r in rows]
    return "\n".join(lines)


def gauge_table(records, *, markdown=False) -> str:
    """Noisy maps: mean RMS over the fields against the observation scale (smoothing length / cutoff, in spacings)."""
    runs = _runs(records)
    rows = []
    for (lay, n, d, m, label), fr in runs.items():
        if not d.startswith("noisy_"):
            continue
        r0 = next(iter(fr.values()))
        rows.append((lay, n, d, m, label, r0.get("gauge_spacings"), _mean_rms(fr, "rms"), _mean_rms(fr, "rms_interior"),
                     _mean_rms(fr, "rms_boundary"), r0["time_s"]))
    if not rows:
        return ""
    best = {}
    for r in rows:
        key = (r[0], r[1], r[2], r[3])
        if r[3] == "fd" and r[4] in ("paper", "idw h=1s"):
            continue
        if key not in best or r[6] < best[key][6]:
            best[key] = r
    if markdown:
        lines = ["| layout | N | deformation | method | options | gauge (spacings) | RMS | interior | boundary | time (s) |",
                 "|---|---:|---|---|---|---:|---:|---:|---:|---:|"]
        for r in rows:
            g = "-" if r[5] is None else f"{r[5]:g}"
            mark = " **best**" if best.get((r[0], r[1], r[2], r[3])) is r else ""
            lines.append(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]}{mark} | {g} | {r[6]:.2e} | {r[7]:.2e} | "
                         f"{r[8]:.2e} | {r[9]:.3f} |")
    else:
        lines = ["noisy maps: error against the observation scale (mean RMS over the fields; * = the method's best)",
                 f"{'layout':9s} {'N':>8s} {'deform':15s} {'method':6s} {'options':14s} {'gauge':>6s} {'rms':>9s} "
                 f"{'int':>9s} {'bnd':>9s} {'time_s':>8s}"]
        for r in rows:
            g = "-" if r[5] is None else f"{r[5]:g}"
            mark = " *" if best.get((r[0], r[1], r[2], r[3])) is r else ""
            lines.append(f"{r[0]:9s} {r[1]:8d} {r[2]:15s} {r[3]:6s} {r[4]:14s} {g:>6s} {r[6]:9.2e} {r[7]:9.2e} "
                         f"{r[8]:9.2e} {r[9]:8.3f}{mark}")
    groups = {}
    for (lay, n, d, m), r in best.items():
        groups.setdefault((lay, n, d), {})[m] = r
    for (lay, n, d), bm in groups.items():
        if "fem" in bm and "lsq" in bm:
            lines.append(f"{'- ' if markdown else ''}{lay} N={n} {d}: best fem "
                         f"({bm['fem'][4]}) / best lsq ({bm['lsq'][4]}) = {bm['fem'][6] / bm['lsq'][6]:.2f}")
    return "\n".join(lines)


def pareto_summary(records) -> str:
    """Per deformation/layout: how many of each method's runs lie on the Pareto front, per field."""
    lines = []
    groups = {}
    for r in records:
        groups.setdefault((r["deformation"], r["layout"]), []).append(r)
    for (d, lay), recs in groups.items():
        parts = []
        for m in dict.fromkeys(r["method"] for r in recs):
            counts = [sum(1 for r in recs if r["method"] == m and r["field"] == f and r.get("pareto")) for f in FIELDS]
            parts.append(f"{m} " + "/".join(map(str, counts)))
        lines.append(f"Pareto-front runs ({d}, {lay}; per field {'/'.join(FIELDS)}): " + ", ".join(parts))
    return "\n".join(lines)
