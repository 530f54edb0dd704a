"""Reproduce An & So (2021), Fig. 6-8: the sandbox at 2, 6 and 10 cm of shortening.

    python benchmarks/paper_reproduction.py [--seeds 1 2 3] [--scale 1.0] [--runs DIR]
                                            [--out DIR] [--threads T] [--only-existing]

For every seed, the full-size ``dem run sandbox`` (defaults, ``--scale`` for a
quick look) is run into ``RUNS/seedN`` -- or resumed there if it was
interrupted, or reused if complete -- and, for the stages 2, 6 and 10 cm:

* ``layers_<stage>.png``: the disks coloured by band (sand bands alternating in
  two tones, the coloured band 4 red, the microbeads blue), seed 1;
* ``strain_<stage>.png``: E12, J and distortion (II_E') from the reference by FEM
  (left) and FD (right), one colour scale per field across the three stages,
  seed 1;
* ``reproduction.json`` and ``reproduction.md``: the table of issue 11 (slope,
  wedge length, persistent forward thrusts and their spacing, back thrusts,
  pop-ups and the first one's distance from the wall, wall force, settled solid
  fraction and contacts, inertial numbers) per seed, the mean and the spread
  (max - min) over the seeds, against the paper (PFC2D) and the Buiter et al.
  (2006) bands, with each run's wall time and the load average.

``--only-existing`` never starts or resumes a run: it reports the seeds whose
folders already hold the stages (for a report while runs are still going).
Geometry comes from ``metrics.json`` (``dem.analysis``: documented in
``dem/scenes/run.py``); nothing here is tuned to the targets.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fem_strain import atomic_path  # noqa: E402

STAGES_CM = (2, 6, 10)
#: the paper (PFC2D, 35 cm box) and Buiter et al. (2006) at each stage (DESIGN.md section 7)
TARGETS = {
    2: {"slope_deg": "15 +- 3", "pop_up_from_wall_cm": "6-10 (paper ~8)"},
    6: {"slope_deg": "21 +- 3", "forward_thrusts": "2 (paper)"},
    # the target at every stage: the décollement stays a detachment
    10: {"slope_deg": "18 +- 3 (paper); Buiter 12-22", "wedge_length_cm": "12-18 (Buiter)",
         "forward_thrusts": "3-5 (paper 4)", "spacing_cm": "~3"},
}
for _t in TARGETS.values():
    _t["decollement_uplift_outside_cm"] = "<= 1 (issue 11)"
ROWS = [  # (key in the per-stage record, label, format)
    ("slope_deg", "surface slope (deg)", "{:.1f}"),
    ("wedge_length_cm", "wedge length (cm)", "{:.1f}"),
    ("forward_thrusts", "persistent forward thrusts", "{:.0f}"),
    ("forward_thrusts_raw", "forward thrusts, single snapshot", "{:.0f}"),
    ("spacing_cm", "thrust spacing (cm)", "{:.1f}"),
    ("back_thrusts", "persistent back thrusts", "{:.0f}"),
    ("pop_ups", "pop-ups", "{:.0f}"),
    ("pop_up_from_wall_cm", "nearest pop-up from the wall (cm)", "{:.1f}"),
    ("decollement_uplift_outside_cm", "microbeads carried up, outside pop-ups (cm)", "{:.1f}"),
    ("decollement_uplift_outside_from_wall_cm", "... where (cm from the mobile wall)", "{:.1f}"),
    ("decollement_uplift_max_cm", "microbeads carried up, anywhere (cm)", "{:.1f}"),
    ("wall_force_N_per_m", "wall force (N/m)", "{:.2f}"),
    ("wall_force_mean_N_per_m", "wall force, window mean (N/m)", "{:.2f}"),
    ("wall_force_friction_deg", "friction angle from the wall force (deg)", "{:.1f}"),
    ("inertial_p99", "inertial number, 99th percentile", "{:.1e}"),
    ("inertial_band", "inertial number, shear-band median", "{:.1e}"),
    ("overlap_wedge_base", "mean overlap / radius, wedge base", "{:.1e}"),
]


def run_seed(folder: Path, seed: int, scale: float, only_existing: bool) -> dict | None:
    """metrics.json of the run in ``folder`` (run, resumed or reused), or None."""
    from dem.scenes.config import load_config
    from dem.scenes.run import run_sandbox
    met = folder / "metrics.json"
    if met.is_file():
        m = json.loads(met.read_text())
        if len(m["snapshots"]) - 1 >= len(m["run"]["snapshot_steps"]):
            return m
    if only_existing:
        return json.loads(met.read_text()) if met.is_file() else None
    t0 = time.perf_counter()
    if (folder / "config.toml").is_file():
        m = run_sandbox(folder, resume=True, progress=True)
    else:
        cfg = load_config(overrides={"scene": {"seed": seed, "scale": scale}})
        m = run_sandbox(folder, cfg, progress=True)
    print(f"  seed {seed}: {time.perf_counter() - t0:.0f} s", flush=True)
    return m


def _sand_density(folder: Path | None) -> float:
    from dem.scenes.config import load_config
    cfg = load_config(folder / "config.toml") if folder is not None else load_config()
    return float(cfg["materials"]["sand"]["density"])


def decollement_post_hoc(folder: Path, m: dict, s: dict) -> dict:
    """The ``decollement_uplift_*`` fields of snapshot record ``s`` from its dump, for runs whose
    metrics.json predates them (the same procedure as ``dem.scenes.run.measure``)."""
    import fem_strain
    from dem import analysis
    from dem.scenes.config import load_config
    from dem.scenes.run import decollement_fields, decollement_height
    from dem.scenes.sandbox import build_materials, geometry
    cfg = load_config(folder / "config.toml")
    geo = geometry(cfg)
    _, index = build_materials(cfg)
    if "microbeads" not in index:
        return decollement_fields(None, None, None, 0.0, geo, [], 1.0)
    mb_type = index["microbeads"] + 1
    ref = fem_strain.read_snapshot(folder / "reference.dump")
    cur = fem_strain.read_snapshot(folder / s["file"])
    h0 = decollement_height(ref.positions, np.asarray(ref.attrs["type"]) == mb_type)
    wall_x = geo.length - s["wall_displacement_m"]
    layer_top = m["run"].get("stack_top_measured_m", geo.stack)
    pops = analysis.pop_ups(s.get("thrust_x_m", []), s.get("back_thrust_x_m", []), max_width=4.0 * layer_top)
    return decollement_fields(cur.positions, np.asarray(cur.attrs["type"]) == mb_type, h0, wall_x, geo, pops,
                              m["run"]["scale"])


def wall_force_friction_deg(force: float, height: float, solid_fraction: float, density: float,
                            g: float = 9.81) -> float | None:
    """The friction angle whose Rankine passive pressure gives the measured wall force:
    ``F = K_p gamma H^2 / 2`` with ``gamma = phi rho g`` the bulk unit weight and ``H`` the wedge height at
    the wall, ``K_p = (1 + sin f) / (1 - sin f)``; wall friction and cohesion neglected (both raise
    ``F``, so this reads high by a few degrees).  A summary of how strong the wedge is, not a calibration."""
    if not (force and height and force > 0 and height > 0):
        return None
    kp = 2.0 * force / (solid_fraction * density * g * height ** 2)
    if kp <= 1.0:
        return None
    return float(np.degrees(np.arcsin((kp - 1.0) / (kp + 1.0))))


def stage_record(m: dict, cm: int, folder: Path | None = None) -> dict | None:
    snaps = [s for s in m["snapshots"] if abs(100 * s["shortening_m"] - cm) < 0.01]
    if not snaps:
        return None
    s = snaps[0]
    if "decollement_uplift_max_fullsize_m" not in s and folder is not None:
        s = {**s, **decollement_post_hoc(folder, m, s)}
    up_out, up_max = s.get("decollement_uplift_outside_pop_ups_fullsize_m"), s.get("decollement_uplift_max_fullsize_m")
    pop = s.get("pop_up_from_wall_fullsize_m") or []
    spacing = s.get("thrust_spacing_fullsize_m")
    return {"file": s["file"], "slope_deg": s["surface_slope_deg"],
            "wedge_length_cm": 100 * s["wedge_length_m"] / m["run"]["scale"] if "wedge_length_m" in s else None,
            "forward_thrusts": s["n_forward_thrusts"], "forward_thrusts_raw": s.get("n_forward_thrusts_raw"),
            "spacing_cm": None if spacing is None else 100 * spacing,
            "back_thrusts": s.get("n_back_thrusts"), "pop_ups": s.get("n_pop_ups"),
            "pop_up_from_wall_cm": 100 * pop[0] if pop else None,
            "decollement_uplift_outside_cm": None if up_out is None else 100 * up_out,
            "decollement_uplift_max_cm": None if up_max is None else 100 * up_max,
            "decollement_uplift_outside_from_wall_cm": None if s.get("decollement_uplift_outside_x_m") is None else
            100 * (m["run"]["box_length_m"] - s["wall_displacement_m"] - s["decollement_uplift_outside_x_m"])
            / m["run"]["scale"],
            "wall_force_N_per_m": s.get("wall_force_x_N_per_m"),
            "wall_force_mean_N_per_m": s.get("wall_force_x_mean_N_per_m"),
            "wall_force_std_N_per_m": s.get("wall_force_x_std_N_per_m"),
            "wall_force_friction_deg": wall_force_friction_deg(
                s.get("wall_force_x_N_per_m"), s.get("wedge_height_m"), m["run"]["solid_fraction"],
                _sand_density(folder)),
            "inertial_p99": s.get("inertial_number_p99"), "inertial_band": s.get("inertial_number_band_median"),
            "overlap_wedge_base": s.get("overlap_mean_over_radius_wedge_base")}


def _finite(v):
    return v is not None and isinstance(v, (int, float)) and np.isfinite(v)


def summarise(per_seed: dict) -> dict:
    out = {}
    for cm in STAGES_CM:
        recs = {seed: r[cm] for seed, r in per_seed.items() if r.get(cm)}
        row = {}
        for key, _, _ in ROWS:
            vals = [r[key] for r in recs.values() if _finite(r.get(key))]
            row[key] = {"per_seed": {s: r.get(key) for s, r in recs.items()},
                        "mean": statistics.fmean(vals) if vals else None,
                        "spread": (max(vals) - min(vals)) if len(vals) > 1 else None}
        out[cm] = row
    return out


def markdown(summary: dict, runs: dict, seeds_done: list) -> str:
    lines = [f"Seeds: {', '.join(map(str, seeds_done)) or 'none'}; per seed (in seed order), then the mean and "
             "the spread (max - min) over the seeds that reached the stage.", ""]
    for cm in STAGES_CM:
        lines += [f"**{cm} cm**", "", "| quantity | per seed | mean (spread) | paper / Buiter et al. |",
                  "|---|---|---|---|"]
        for key, label, fmt in ROWS:
            c = summary[cm][key]
            per = " / ".join("-" if not _finite(v) else fmt.format(v) for v in c["per_seed"].values()) or "-"
            if c["mean"] is None:
                val = "-"
            else:
                mfmt = "{:.1f}" if fmt == "{:.0f}" else fmt   # counts: a mean of 0 and 1 is 0.5, not 0
                val = mfmt.format(c["mean"]) + (f" ({fmt.format(c['spread'])})" if c["spread"] is not None else "")
            lines.append(f"| {label} | {per} | {val} | {TARGETS.get(cm, {}).get(key, '')} |")
        lines.append("")
    lines.append("| seed | particles | solid fraction | contacts/particle | settling s | shortening s |")
    lines.append("|---|---|---|---|---|---|")
    for seed, m in runs.items():
        r = m["run"]
        lines.append(f"| {seed} | {r['particles']} | {r.get('solid_fraction', float('nan')):.3f} | "
                     f"{r.get('contacts_per_particle', float('nan')):.2f} | {r['settle_wall_seconds']:.0f} | "
                     f"{r.get('shorten_wall_seconds', float('nan')):.0f} |")
    return "\n".join(lines) + "\n"


def snapshot_table(runs: dict, folders: dict) -> str:
    """Markdown: every snapshot of every seed (the README's per-snapshot table), seeds side by side."""
    def cell(values, fmt, unit=""):
        return " / ".join("-" if not _finite(v) else fmt.format(v) + unit for v in values)

    seeds = list(runs)
    n = max(len(m["snapshots"]) for m in runs.values())
    lines = [f"Seeds {' / '.join(map(str, seeds))}; thrusts persistent, single-snapshot count in brackets.", "",
             "| shortening | slope | wedge length | forward thrusts (raw) | back thrusts | pop-ups, from the wall | "
             "microbeads up, outside pop-ups | wall force, snapshot (window mean) | φ from the wall force | broken bonds | "
             "I band median |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for k in range(n):
        recs = {sd: m["snapshots"][k] for sd, m in runs.items() if k < len(m["snapshots"])}
        cm = 100 * next(iter(recs.values()))["shortening_m"]
        full = {sd: {**r, **decollement_post_hoc(folders[sd], runs[sd], r)}
                if k and "decollement_uplift_max_fullsize_m" not in r else r for sd, r in recs.items()}
        rs = [full[sd] for sd in recs]
        phi = [wall_force_friction_deg(r.get("wall_force_x_N_per_m"), r.get("wedge_height_m"),
                                       runs[sd]["run"]["solid_fraction"], _sand_density(folders[sd]))
               if k else None for sd, r in full.items()]
        thr = " / ".join(f"{r['n_forward_thrusts']} ({r.get('n_forward_thrusts_raw', '-')})" for r in rs)
        pops = " / ".join(", ".join(f"{100 * v:.1f}" for v in (r.get("pop_up_from_wall_fullsize_m") or [])) or "-"
                          for r in rs)
        up = [None if r.get("decollement_uplift_outside_pop_ups_fullsize_m") is None
              else 100 * r["decollement_uplift_outside_pop_ups_fullsize_m"] for r in rs]
        broken = [100 * r["n_broken_bonds"] / r["n_bonds"] if r.get("n_bonds") else None for r in rs]
        force = " / ".join(
            ("-" if not _finite(r.get("wall_force_x_N_per_m")) else f"{r['wall_force_x_N_per_m']:.0f}")
            + ("" if not _finite(r.get("wall_force_x_mean_N_per_m")) else f" ({r['wall_force_x_mean_N_per_m']:.0f})")
            for r in rs)
        lines.append(
            f"| {cm:.0f} cm | {cell([r['surface_slope_deg'] for r in rs], '{:.1f}', '°')} | "
            f"{cell([100 * r['wedge_length_m'] / runs[sd]['run']['scale'] if k and 'wedge_length_m' in r else None for sd, r in full.items()], '{:.1f}')} cm | "
            f"{thr} | {' / '.join(str(r.get('n_back_thrusts', '-')) for r in rs)} | {pops} cm | "
            f"{cell(up, '{:.1f}')} cm | {force} N/m | "
            f"{cell(phi, '{:.1f}', '°')} | {cell(broken, '{:.0f}')} % | "
            f"{cell([r.get('inertial_number_band_median') for r in rs], '{:.1e}')} |")
    return "\n".join(lines) + "\n"


def layer_figure(snap_path: Path, png: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import EllipseCollection

    import fem_strain
    s = fem_strain.read_snapshot(snap_path)
    xy, r = s.positions[:, :2], s.radius
    layer = np.asarray(s.attrs["layer"])
    colour = np.where(layer % 2 == 0, "#d9b26f", "#b08848").astype(object)
    colour[layer == 4] = "#c0392b"
    colour[np.asarray(s.attrs["type"]) == 2] = "#2e6fb7"
    width = float(xy[:, 0].max() + r.max())
    height = float(xy[:, 1].max() + r.max())
    fig, ax = plt.subplots(figsize=(12, 0.8 + 10 * height / width), dpi=70)
    ax.add_collection(EllipseCollection(2 * r, 2 * r, 0.0, units="xy", offsets=xy,
                                        offset_transform=ax.transData, facecolors=list(colour), linewidths=0))
    ax.set_xlim(0, width)
    ax.set_ylim(0, height)
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.set_xlabel("x (m)")
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def strain_figures(ref_path: Path, snap_paths: dict, out: Path) -> dict:
    """E12, J, distortion by FEM and FD for each stage; one colour scale per field."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import fem_strain
    ref = fem_strain.read_snapshot(ref_path)
    fields = ("E12", "J", "distortion")
    res = {}
    for cm, p in snap_paths.items():
        cur = fem_strain.read_snapshot(p)
        for method in ("fem", "fd"):
            r = fem_strain.compute_strain(ref, cur, method=method, fields=fields, warn=False)
            pos = {int(i): k for k, i in enumerate(cur.ids)}
            rows = np.array([pos[int(i)] for i in r.ids])
            res[cm, method] = (cur.positions[rows, :2], {f: np.asarray(r[f], float) for f in fields})
    scales = {}
    for f in fields:
        allv = np.concatenate([v[1][f][np.isfinite(v[1][f])] for v in res.values()])
        lo, hi = np.percentile(allv, [2, 98])
        if f == "E12":
            hi = max(abs(lo), abs(hi))
            lo = -hi
        scales[f] = (float(lo), float(hi))
    # panels sized to the section's own aspect (a long, low wedge): a fixed figure size left
    # two-thirds of the page blank around equal-aspect axes
    xy_all = np.concatenate([v[0] for v in res.values()])
    aspect = float(np.ptp(xy_all[:, 1]) / max(np.ptp(xy_all[:, 0]), 1e-300))
    panel_w = 6.2
    for cm in snap_paths:
        fig, axes = plt.subplots(3, 2, figsize=(2 * panel_w + 1.4, 3 * (panel_w * aspect + 0.55)), dpi=80,
                                 sharex=True, sharey=True, layout="constrained")
        for a, f in enumerate(fields):
            for b, method in enumerate(("fem", "fd")):
                xy, vals = res[cm, method]
                ax = axes[a, b]
                sc = ax.scatter(xy[:, 0], xy[:, 1], c=vals[f], s=0.4, cmap="RdBu_r" if f == "E12" else "viridis",
                                vmin=scales[f][0], vmax=scales[f][1], rasterized=True)
                ax.set_aspect("equal")
                ax.set_title(f"{f}, {method.upper()}, {cm} cm", fontsize=8)
            fig.colorbar(sc, ax=axes[a, :], shrink=0.9, aspect=10)
        fig.supxlabel("x (m)", fontsize=9)
        fig.supylabel("z (m)", fontsize=9)
        with atomic_path(out / f"strain_{cm}cm.png") as tmp:
            fig.savefig(tmp)
        plt.close(fig)
    return scales


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--scale", type=float, default=1.0, help="sandbox scale (1: the paper's 35 cm box)")
    ap.add_argument("--runs", type=Path, default=ROOT / "benchmarks" / "results" / "paper_runs",
                    help="folder of the runs (RUNS/seedN)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "paper_reproduction")
    ap.add_argument("--threads", type=int, default=None, help="numba threads")
    ap.add_argument("--only-existing", action="store_true",
                    help="do not run anything: report the stages the run folders already hold")
    a = ap.parse_args(argv)
    if a.threads:
        import numba
        numba.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    print(f"load average {os.getloadavg()[0]:.2f}", flush=True)
    runs, per_seed = {}, {}
    for seed in a.seeds:
        m = run_seed(a.runs / f"seed{seed}", seed, a.scale, a.only_existing)
        if m is None:
            continue
        runs[seed] = m
        per_seed[seed] = {cm: stage_record(m, cm, a.runs / f"seed{seed}") for cm in STAGES_CM}
    seeds_done = [s for s, r in per_seed.items() if any(r.values())]
    summary = summarise(per_seed)
    if seeds_done:
        first = a.runs / f"seed{seeds_done[0]}"
        snaps = {cm: first / per_seed[seeds_done[0]][cm]["file"] for cm in STAGES_CM if per_seed[seeds_done[0]][cm]}
        for cm, p in snaps.items():
            layer_figure(p, a.out / f"layers_{cm}cm.png", f"seed {seeds_done[0]}, {cm} cm of shortening")
        scales = strain_figures(first / "reference.dump", snaps, a.out) if snaps else {}
    else:
        scales = {}
    md = markdown(summary, runs, seeds_done)
    if runs:
        with atomic_path(a.out / "snapshots.md") as tmp:
            tmp.write_text(snapshot_table(runs, {sd: a.runs / f"seed{sd}" for sd in runs}))
    with atomic_path(a.out / "reproduction.md") as tmp:
        tmp.write_text(md)
    payload = json.dumps(
        {"seeds": seeds_done, "stages_cm": STAGES_CM, "summary": summary, "per_seed": per_seed,
         "colour_scales": scales, "targets": TARGETS, "load_average": os.getloadavg(),
         "run_seconds": {s: {"settle": m["run"]["settle_wall_seconds"],
                             "shorten": m["run"].get("shorten_wall_seconds")} for s, m in runs.items()}},
        indent=2, default=str)
    with atomic_path(a.out / "reproduction.json") as tmp:
        tmp.write_text(payload)
    print(md)
    return summary


if __name__ == "__main__":
    main()
