"""One calibration evaluation at each of several chosen (friction, rolling resistance) points of a material,
scored as ``dem calibrate`` scores them (the same code: :func:`dem.scenes.calibrate.calibrate` with one
evaluation), on the mean of several biaxial samples, the frictionless compaction of each sample and stress done
once for all points.  For a region the coordinate search of ``dem calibrate`` does not walk well (e.g. where the
peak angle hardly moves with friction and the residual saturates in rolling resistance).

    python benchmarks/calibration_points.py microbeads 0.150:0.30 0.155:0.25 --sample-seeds 1 2 \\
        [--config FILE] [--threads T] --out DIR

Writes DIR/points.csv (the columns of calibration.csv, one row per point, rewritten after every point) and
DIR/points.json (targets, every point's record with each sample's angles); prints a row per point.
"""
from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dem.output import write_json  # noqa: E402
from dem.scenes import calibrate as C  # noqa: E402
from dem.scenes.config import load_config  # noqa: E402


def _point(text):
    try:
        mu, mur = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FRICTION:ROLLING, e.g. 0.150:0.30, got {text!r}") from None
    if not (C.MU_RANGE[0] <= mu <= C.MU_RANGE[1] and C.MUR_RANGE[0] <= mur <= C.MUR_RANGE[1]):
        raise argparse.ArgumentTypeError(f"{text!r}: friction must be in {C.MU_RANGE}, rolling in {C.MUR_RANGE}")
    return mu, mur


def evaluate_points(cfg, material, points, sample_seeds, out=None, log=print):
    """Records (as calibrate's history rows) of one evaluation at each point; ``out``: folder for points.*"""
    cache: dict = {}
    rows = []
    t0 = time.perf_counter()
    for k, (mu, mur) in enumerate(points):
        c = copy.deepcopy(cfg)
        c["materials"][material]["friction"] = mu
        c["materials"][material]["rolling_friction"] = mur
        rep = C.calibrate(c, material, max_evaluations=1, sample_seeds=sample_seeds, cache=cache)
        rec = dict(rep["history"][0], evaluation=k)
        rows.append(rec)
        each = ", ".join(f"seed {p['seed']}: {p['peak_phi_deg']:.2f} / {p['residual_phi_deg']:.2f}"
                         for p in rec["per_seed"])
        log(f"{mu:.4f} / {mur:.4f}: peak {rec['peak_phi_deg']:.2f}, residual {rec['residual_phi_deg']:.2f} deg "
            f"(errors {rec['peak_error_deg']:+.2f} / {rec['residual_error_deg']:+.2f}; {each}; {rec['seconds']:.0f} s)")
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            C.write_calibration_history(out / "points.csv", rows)
            write_json(out / "points.json", {"material": material, "targets": rep["targets"],
                                             "sample_seeds": list(sample_seeds), "points": rows,
                                             "seconds": time.perf_counter() - t0})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("material")
    ap.add_argument("points", nargs="+", type=_point, metavar="FRICTION:ROLLING")
    ap.add_argument("--sample-seeds", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--config", type=Path)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    if a.threads:
        import numba
        numba.set_num_threads(a.threads)
    cfg = load_config(a.config)
    evaluate_points(cfg, a.material, a.points, a.sample_seeds, a.out, log=lambda m: print(m, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
