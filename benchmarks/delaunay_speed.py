"""Speed of fem_strain.delaunay: numba delaunator port vs scipy.spatial.Delaunay (qhull).

    python benchmarks/delaunay_speed.py [--sizes 1e4,1e5,1e6] [--repeats 3] [--json PATH]

Layouts: uniform random points in the unit square, and a square lattice jittered by
1e-3 spacing (what a settled granular packing looks like to the triangulator: nearly
cocircular quadruples everywhere). For each size and layout it prints the median warm
wall time of each backend over the repeats (numba compile / cache load excluded and
reported separately), the ratio scipy / numba, the median of the "auto" backend (numba
plus its sanity check), and whether the two triangulations have the same number of
triangles. Measured in the same run, on the same arrays.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from fem_strain import atomic_open
from fem_strain.delaunay import delaunay


def layout(name: str, n: int, rng: np.random.Generator) -> np.ndarray:
    if name == "random":
        return rng.random((n, 2))
    if name == "jittered-lattice":
        m = int(round(np.sqrt(n)))
        g = np.stack(np.meshgrid(np.arange(m, dtype=float), np.arange(m, dtype=float)), -1).reshape(-1, 2)
        return g + rng.uniform(-1e-3, 1e-3, g.shape)
    raise ValueError(name)


def timed(fn, repeats: int):
    ts = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), ts, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1e4,1e5,1e6", help="comma-separated point counts")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--layouts", default="random,jittered-lattice")
    ap.add_argument("--json", default=None, help="write results to this JSON file")
    ap.add_argument("--no-scipy", action="store_true", help="skip the (slow) qhull baseline")
    args = ap.parse_args(argv)
    sizes = [int(float(s)) for s in args.sizes.split(",") if s]
    rng = np.random.default_rng(12345)

    # first call: numba compile (cold cache) or cache load (warm cache)
    t0 = time.perf_counter()
    delaunay(rng.random((100, 2)), backend="auto")
    first_call = time.perf_counter() - t0
    print(f"first call (numba compile or cache load): {first_call:.2f} s")

    rows = []
    hdr = f"{'layout':17s} {'N':>9s} {'numba s':>9s} {'auto s':>9s} {'scipy s':>9s} {'scipy/numba':>11s} {'T numba':>9s} {'T scipy':>9s} {'agree':>5s}"
    print(hdr)
    print("-" * len(hdr))
    for name in args.layouts.split(","):
        for n in sizes:
            p = layout(name, n, rng)
            t_nb, ts_nb, tri_nb = timed(lambda: delaunay(p, backend="numba"), args.repeats)
            t_auto, ts_auto, tri_auto = timed(lambda: delaunay(p, backend="auto"), args.repeats)
            if args.no_scipy:
                t_sp, ts_sp, n_sp = float("nan"), [], -1
            else:
                t_sp, ts_sp, tri_sp = timed(lambda: delaunay(p, backend="scipy"), args.repeats)
                n_sp = int(len(tri_sp))
            agree = n_sp == len(tri_nb) and len(tri_auto) == len(tri_nb)
            row = dict(
                layout=name, n=int(len(p)), numba_s=t_nb, auto_s=t_auto, scipy_s=t_sp,
                ratio=t_sp / t_nb, n_tri_numba=int(len(tri_nb)), n_tri_scipy=n_sp, agree=bool(agree),
                numba_all=ts_nb, auto_all=ts_auto, scipy_all=ts_sp,
            )
            rows.append(row)
            print(
                f"{name:17s} {len(p):9d} {t_nb:9.3f} {t_auto:9.3f} {t_sp:9.3f} {row['ratio']:11.1f} "
                f"{len(tri_nb):9d} {n_sp:9d} {'yes' if agree else 'NO':>5s}"
            )
    if args.json:
        meta = dict(
            first_call_s=first_call, repeats=args.repeats, python=platform.python_version(),
            machine=platform.machine(), cpu_count=os.cpu_count(), statistic="median wall time, warm",
        )
        with atomic_open(args.json, "w") as f:
            json.dump(dict(meta=meta, rows=rows), f, indent=2)
    return 0 if all(r["agree"] for r in rows if not args.no_scipy) else 1


if __name__ == "__main__":
    raise SystemExit(main())
