"""``dem calibrate``: fit a material's contact friction and rolling resistance to
its macroscopic friction angles with the biaxial test (:mod:`dem.scenes.biaxial`).

Targets: ``[calibration.NAME]`` of ``dem/defaults.toml`` (peak and residual
friction angles, cohesion).  One *evaluation* is a biaxial series at the
confining stresses (default ``biaxial.confining_stresses``) with a given
contact friction ``mu`` and rolling resistance ``mu_r``; it gives the peak
friction angle of the Mohr-Coulomb envelope fitted to the (sigma3, sigma1)
peak pairs (cohesion free when there are two or more confining stresses) and
the residual friction angle of the cohesionless envelope through the residual
pairs (the bonds are broken by then; a free cohesion fitted to three noisy
residuals swings the angle by several degrees).

Search (coordinate secant, in this order; every evaluation is recorded):

1. ``mu`` at fixed ``mu_r`` until the **peak** angle is within ``tolerance``:
   first step ``(target - achieved) / 25 deg`` per unit of ``mu`` (clipped to
   +-0.3), then secant steps (bisection once the target is bracketed), ``mu``
   kept in [0.02, 2];
2. ``mu_r`` at that ``mu`` until the **residual** angle is within tolerance
   (first step ``(target - achieved) / 40 deg`` per unit of ``mu_r``, clipped to
   +-0.15; ``mu_r`` in [0, 1]): in 2D disks the residual (critical-state) angle
   is set mostly by rolling resistance, the peak by friction and density;
3. stages 1 and 2 again while the evaluation budget (``max_evaluations``) lasts
   and either angle is off.

Several samples (``sample_seeds``): one sample's peak moves with its packing
seed (``biaxial.seed``) by up to 2.5 deg at low rolling resistance (0.4 deg at
the microbeads' defaults; session 13), as much as the tolerance or more, so an
evaluation may run the series on each of several samples and score the
**mean** of their envelope angles (every sample's angles are recorded:
``per_seed``); each sample is compacted once per confining stress.

The result is the evaluation with the smallest ``|peak error| + |residual
error|``; it is a fit only if both errors are within the tolerance
(``converged``), otherwise the closest parameters found and the evidence.  The
frictionless compaction of each confining stress is done once and reused
(:func:`dem.scenes.biaxial.prepare_sample`'s cache).
"""
from __future__ import annotations

import copy
import logging
import time as _time
from pathlib import Path

import numpy as np

from fem_strain.errors import InputError

from ..output import write_json, write_toml
from .biaxial import biaxial_series, write_biaxial_outputs

log = logging.getLogger(__name__)

__all__ = ["calibrate", "write_calibration_outputs", "write_calibration_history", "MU_RANGE", "MUR_RANGE"]

MU_RANGE = (0.02, 2.0)
MUR_RANGE = (0.0, 1.0)
# first-step sensitivities (deg per unit coefficient), only to size the first step
_DPHI_DMU = 25.0
_DPHI_DMUR = 40.0


class _Budget(Exception):
    pass


#: the angles (and what comes with them) an evaluation takes as the mean over its samples
_MEANED = ("peak_phi_deg", "peak_cohesion_pa", "residual_phi_deg", "residual_phi_deg_free_cohesion",
           "residual_cohesion_pa", "peak_phi_deg_no_cohesion", "residual_phi_deg_no_cohesion", "dilatancy_deg")


def _scores(summary, seed) -> dict:
    """One sample's angles from its biaxial series summary (the peak envelope with free cohesion, the
    residual's through the origin: see the module docstring)."""
    return {"seed": int(seed), "peak_phi_deg": summary["peak"]["phi_deg"],
            "peak_cohesion_pa": summary["peak"]["cohesion_pa"],
            "residual_phi_deg": summary["residual_cohesionless"]["phi_deg"],
            "residual_phi_deg_free_cohesion": summary["residual"]["phi_deg"],
            "residual_cohesion_pa": summary["residual"]["cohesion_pa"],
            "peak_phi_deg_no_cohesion": summary["peak_phi_deg_mean_no_cohesion"],
            "residual_phi_deg_no_cohesion": summary["residual_phi_deg_mean_no_cohesion"],
            "dilatancy_deg": summary["dilatancy_deg_mean"],
            "inertial_number_max": max(t["inertial_number_max"] for t in summary["tests"]),
            "sigma3_max_rel_error": max(t["sigma3_max_rel_error"] for t in summary["tests"])}


def _targets(cfg, material):
    try:
        t = cfg["calibration"][material]
    except KeyError:
        raise InputError(f"no calibration targets for {material!r}: add [calibration.{material}] "
                         f"(have {sorted(cfg.get('calibration', {}))})") from None
    return {"peak_friction_deg": float(t["peak_friction_deg"]),
            "residual_friction_deg": float(t["residual_friction_deg"]),
            "cohesion_pa": float(t["cohesion_pa"])}


def calibrate(cfg: dict, material: str, *, sigma3_list=None, max_evaluations: int = 8,
              tolerance_deg: float = 1.0, sample_seeds=None, progress=None, cache: dict | None = None) -> dict:
    """Run the search of the module docstring; returns the report (dict).

    sample_seeds: packing seeds of the biaxial samples whose angles are
    averaged per evaluation (default: ``[biaxial.seed]``, one sample).
    cache: optional dict kept by the caller, so that several calls (e.g. one
    evaluation each at chosen points, ``benchmarks/calibration_points.py``)
    compact each sample once (:func:`dem.scenes.biaxial.prepare_sample`).
    progress: optional ``progress(event, data)``; events ``"test"`` (data:
    evaluation index, test index, sigma3, axial strain) and ``"evaluation"``
    (data: the evaluation's record).
    """
    if material not in cfg["materials"] or material == "wall":
        raise InputError(f"calibrate: no particle material {material!r}")
    if max_evaluations < 1:
        raise InputError(f"calibrate: max_evaluations must be >= 1, got {max_evaluations}")
    if not tolerance_deg > 0:
        raise InputError(f"calibrate: tolerance_deg must be > 0, got {tolerance_deg}")
    targets = _targets(cfg, material)
    seeds = [int(cfg["biaxial"]["seed"])] if sample_seeds is None else [int(v) for v in sample_seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise InputError(f"calibrate: sample_seeds must be distinct and at least one, got {sample_seeds!r}")
    sigma3_list = list(cfg["biaxial"]["confining_stresses"] if sigma3_list is None else sigma3_list)
    cache = {} if cache is None else cache
    history: list[dict] = []
    results_of: dict = {}
    t_start = _time.perf_counter()

    def evaluate(mu, mur):
        key = (round(mu, 6), round(mur, 6))
        for h in history:
            if (round(h["friction"], 6), round(h["rolling_friction"], 6)) == key:
                return h
        if len(history) >= max_evaluations:
            raise _Budget
        c = copy.deepcopy(cfg)
        c["materials"][material]["friction"] = float(mu)
        c["materials"][material]["rolling_friction"] = float(mur)
        c["biaxial"]["material"] = material
        k = len(history)
        t0 = _time.perf_counter()
        runs, per_seed = [], []
        for j, seed in enumerate(seeds):
            c["biaxial"]["seed"] = seed
            # progress's test index runs over every sample's tests of this evaluation
            cb = ((lambda i, s3, a, j=j: progress("test", (k, j * len(sigma3_list) + i, s3, a)))
                  if progress else None)
            results, summary = biaxial_series(c, material, sigma3_list, cb, cache)
            runs.append((seed, results, summary))
            per_seed.append(_scores(summary, seed))
        rec = {"evaluation": k, "friction": float(mu), "rolling_friction": float(mur)}
        for name in _MEANED:
            rec[name] = float(np.mean([p[name] for p in per_seed]))
        rec["inertial_number_max"] = max(p["inertial_number_max"] for p in per_seed)
        rec["sigma3_max_rel_error"] = max(p["sigma3_max_rel_error"] for p in per_seed)
        rec["seconds"] = _time.perf_counter() - t0
        rec["sample_seeds"] = list(seeds)
        rec["per_seed"] = per_seed
        rec["peak_error_deg"] = rec["peak_phi_deg"] - targets["peak_friction_deg"]
        rec["residual_error_deg"] = rec["residual_phi_deg"] - targets["residual_friction_deg"]
        history.append(rec)
        results_of[k] = runs
        log.info("calibrate %s #%d: mu %.3f mu_r %.3f -> peak %.2f, residual %.2f deg", material, k, mu, mur,
                 rec["peak_phi_deg"], rec["residual_phi_deg"])
        if progress:
            progress("evaluation", rec)
        return rec

    def secant(fixed, x0, err_key, lo, hi, dphi_dx, max_step):
        """1-D search on one coefficient (``fixed`` gives (mu, mur) from x); returns x."""
        def err(x):
            return evaluate(*fixed(x))[err_key]
        e0 = err(x0)
        if abs(e0) <= tolerance_deg:
            return x0
        x1 = float(np.clip(x0 - np.clip(e0 / dphi_dx, -max_step, max_step), lo, hi))
        if x1 == x0:
            return x0
        e1 = err(x1)
        pts = [(x0, e0), (x1, e1)]
        while abs(e1) > tolerance_deg:
            neg = [p for p in pts if p[1] < 0]
            pos = [p for p in pts if p[1] > 0]
            if neg and pos:   # bracketed: secant between the closest pair, bisection if it lands outside
                a = max(neg, key=lambda p: p[1])
                b = min(pos, key=lambda p: p[1])
                x2 = a[0] - a[1] * (b[0] - a[0]) / (b[1] - a[1])
                if not min(a[0], b[0]) < x2 < max(a[0], b[0]):
                    x2 = 0.5 * (a[0] + b[0])
            else:
                (xa, ea), (xb, eb) = pts[-2], pts[-1]
                slope = (eb - ea) / (xb - xa) if xb != xa else 0.0
                if slope <= 0:   # noise or saturation: keep the first-step sensitivity
                    slope = dphi_dx
                x2 = xb - np.clip(eb / slope, -max_step, max_step)
            x2 = float(np.clip(x2, lo, hi))
            if any(abs(x2 - p[0]) < 1e-4 for p in pts):
                break   # at a bound or not moving: the target is out of reach along this coefficient
            e1 = err(x2)
            pts.append((x2, e1))
        return min(pts, key=lambda p: abs(p[1]))[0]

    mu = float(cfg["materials"][material]["friction"])
    mur = float(cfg["materials"][material].get("rolling_friction", 0.0))
    stopped = "tolerance"
    try:
        for _ in range(3):
            mu = secant(lambda x, mur=mur: (x, mur), mu, "peak_error_deg", *MU_RANGE, _DPHI_DMU, 0.3)
            mur = secant(lambda x, mu=mu: (mu, x), mur, "residual_error_deg", *MUR_RANGE, _DPHI_DMUR, 0.15)
            last = evaluate(mu, mur)
            if abs(last["peak_error_deg"]) <= tolerance_deg and abs(last["residual_error_deg"]) <= tolerance_deg:
                break
        else:
            stopped = "passes"
    except _Budget:
        stopped = "budget"
    best = min(history, key=lambda h: abs(h["peak_error_deg"]) + abs(h["residual_error_deg"]))
    converged = abs(best["peak_error_deg"]) <= tolerance_deg and abs(best["residual_error_deg"]) <= tolerance_deg
    report = {"material": material, "date": _time.strftime("%Y-%m-%d", _time.gmtime()),
              "targets": targets, "tolerance_deg": tolerance_deg, "confining_stresses_pa": sigma3_list,
              "max_evaluations": max_evaluations, "sample_seeds": list(seeds), "stopped_by": stopped, "converged": bool(converged),
              "best": best, "history": history, "seconds": _time.perf_counter() - t_start,
              "biaxial": {k: cfg["biaxial"][k] for k in ("width", "height", "axial_strain",
                                                         "target_inertial_number", "residual_from_strain",
                                                         "bonds")},
              "fixed": {k: cfg["materials"][material].get(k) for k in ("kn", "ks_ratio", "density",
                                                                       "restitution")},
              "cohesion_bonds_pa": cfg["scene"]["cohesion"], "bond_break_stretch": cfg["scene"]["bond_break_stretch"]}
    report["_best_results"] = results_of[best["evaluation"]]
    return report


CALIBRATED_HEADER = ("Contact parameters found by dem calibrate (see calibration.json); use with\n"
                     "  dem run sandbox --config calibrated.toml --out DIR")


#: columns of calibration.csv, one row per evaluation
HISTORY_COLUMNS = ("evaluation", "friction", "rolling_friction", "sample_seeds", "peak_phi_deg_per_seed",
                   "residual_phi_deg_per_seed", "peak_phi_deg", "peak_cohesion_pa", "residual_phi_deg",
                   "residual_phi_deg_free_cohesion", "residual_cohesion_pa", "peak_phi_deg_no_cohesion",
                   "residual_phi_deg_no_cohesion", "dilatancy_deg", "peak_error_deg", "residual_error_deg",
                   "inertial_number_max", "sigma3_max_rel_error", "seconds")


def write_calibration_history(path, history) -> None:
    """calibration.csv: one row per evaluation of ``history`` (the report's, or the search's so far), atomic.
    ``dem calibrate`` rewrites it after every evaluation, so a search that is stopped keeps what it measured."""
    from fem_strain import atomic_open
    def cell(h, c):
        if c == "sample_seeds":   # several values in one cell: ';'-separated (the file is comma-separated)
            return ";".join(str(v) for v in h["sample_seeds"])
        if c.endswith("_per_seed"):
            return ";".join(f"{p[c[:-len('_per_seed')]]:.6g}" for p in h["per_seed"])
        return f"{h[c]:.6g}" if isinstance(h[c], float) else str(h[c])

    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(",".join(HISTORY_COLUMNS) + "\n")
        for h in history:
            fh.write(",".join(cell(h, c) for c in HISTORY_COLUMNS) + "\n")


def write_calibration_outputs(out, report) -> None:
    """calibration.json, calibration.csv, calibration.png, calibrated.toml and the
    best evaluation's biaxial_best.{json,csv,png} into folder ``out`` (atomic); with
    several sample seeds the first sample's are biaxial_best.* and every sample's
    biaxial_best_seedN.*."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = report["_best_results"]
    plain = {k: v for k, v in report.items() if not k.startswith("_")}
    write_json(out / "calibration.json", plain)
    write_calibration_history(out / "calibration.csv", report["history"])
    m = report["material"]
    best = report["best"]
    write_toml(out / "calibrated.toml", {"materials": {m: {"friction": best["friction"],
                                                           "rolling_friction": best["rolling_friction"]}}},
               CALIBRATED_HEADER)
    for j, (seed, results, summary) in enumerate(runs):
        if j == 0:
            write_biaxial_outputs(out, results, summary, prefix="biaxial_best")
        if len(runs) > 1:
            write_biaxial_outputs(out, results, summary, prefix=f"biaxial_best_seed{seed}")
    _plot_history(out / "calibration.png", report)


def _plot_history(path, report) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fem_strain import atomic_path
    h = report["history"]
    t = report["targets"]
    k = [r["evaluation"] for r in h]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 6.0), sharex=True)
    ax1.plot(k, [r["peak_phi_deg"] for r in h], "o-", label="peak (envelope)")
    ax1.plot(k, [r["residual_phi_deg"] for r in h], "s-", label="residual (envelope, c = 0)")
    ax1.axhline(t["peak_friction_deg"], color="C0", ls="--", lw=0.8, label="target peak")
    ax1.axhline(t["residual_friction_deg"], color="C1", ls="--", lw=0.8, label="target residual")
    ax1.set_ylabel("friction angle (deg)")
    ax1.legend(fontsize=7)
    ax1.grid(alpha=0.3)
    ax1.set_title(f"dem calibrate {report['material']}: "
                  f"{'converged' if report['converged'] else 'NOT converged'} "
                  f"(best #{report['best']['evaluation']})", fontsize=9)
    ax2.plot(k, [r["friction"] for r in h], "o-", label="contact friction μ")
    ax2.plot(k, [r["rolling_friction"] for r in h], "s-", label="rolling resistance μr")
    ax2.set_xlabel("evaluation")
    ax2.set_ylabel("coefficient")
    ax2.legend(fontsize=7)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
