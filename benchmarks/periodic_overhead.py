"""Cost of periodic boxes: compute_strain on a periodic pair vs the same pair without periodicity.

    python benchmarks/periodic_overhead.py [--sizes 1e5,1e6] [--methods fem,lsq] [--repeats 3] [--json PATH]

A jittered-lattice cloud in its box, an affine deformation of a tilting cell (x = F X,
the current cell F times the reference cell); per size and method the median wall time
of ``compute_strain`` over the repeats with ``periodic=(False, False)`` and with
``periodic=(True, True)`` (unwrapping, canonical images, ghost layer, dropping the
ghosts), their ratio, the number of ghosts and the periodic pairing stage. Both are
measured in the same run on the same arrays; positions are nudged by 1e-12 per repeat
so that FEM's mesh cache never serves a repeat. Say the machine load next to the numbers.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from fem_strain import Snapshot, compute_strain
from fem_strain import atomic_open
from fem_strain.benchmark import make_layout

F = np.array([[1.05, 0.1], [0.0, 0.97]])


def _pair(n):
    X = make_layout("jittered", n, seed=0).positions
    lo, hi = X.min(axis=0), X.max(axis=0)
    s = np.sqrt(np.prod(hi - lo) / n)
    box = np.column_stack([lo - s / 2, hi + s / 2])
    o, a, b = box[:, 0], np.array([box[0, 1] - box[0, 0], 0.0]), np.array([0.0, box[1, 1] - box[1, 0]])
    oc, ac, bc = F @ o, F @ a, F @ b
    box_c = np.array([[oc[0], oc[0] + ac[0]], [oc[1], oc[1] + bc[1]]])
    return X, X @ F.T, box, box_c, float(bc[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1e5,1e6")
    ap.add_argument("--methods", default="fem,lsq")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    sizes = [int(float(v)) for v in args.sizes.split(",")]
    methods = args.methods.split(",")
    print(f"load average at start: {os.getloadavg()}")
    # warm the kernels (numba compile / cache load) outside the timings
    Xw, xw, bw, bcw, tw = _pair(400)
    for m in methods:
        compute_strain(Snapshot(Xw, box=bw, periodic=(True, True)),
                       Snapshot(xw, box=bcw, periodic=(True, True), tilt=tw), method=m, warn=False)
    rows = []
    print(f"{'N':>9} {'method':>6} {'plain s':>9} {'periodic s':>11} {'ratio':>6} {'ghosts':>8} {'pairing s':>10}")
    for n in sizes:
        X, x, box, box_c, tilt = _pair(n)
        for m in methods:
            plain, per, pairing = [], [], []
            for rep in range(args.repeats):
                Xr = X + 1e-12 * rep
                t0 = time.perf_counter()
                compute_strain(Snapshot(Xr, box=box), Snapshot(x, box=box_c), method=m, fields=("E",), warn=False)
                plain.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                r = compute_strain(Snapshot(Xr, box=box, periodic=(True, True)),
                                   Snapshot(x, box=box_c, periodic=(True, True), tilt=tilt),
                                   method=m, fields=("E",), warn=False)
                per.append(time.perf_counter() - t0)
                pairing.append(r.timings["pairing"])
            row = {"n": n, "method": m, "plain_s": float(np.median(plain)), "periodic_s": float(np.median(per)),
                   "ghosts": r.info["periodic"]["ghosts"], "pairing_s": float(np.median(pairing))}
            row["ratio"] = row["periodic_s"] / row["plain_s"]
            rows.append(row)
            print(f"{n:>9} {m:>6} {row['plain_s']:>9.3f} {row['periodic_s']:>11.3f} {row['ratio']:>6.2f} "
                  f"{row['ghosts']:>8} {row['pairing_s']:>10.3f}", flush=True)
    print(f"load average at end: {os.getloadavg()}")
    if args.json:
        with atomic_open(args.json, "w") as fh:
            json.dump({"rows": rows, "load_average": os.getloadavg()}, fh, indent=1)


if __name__ == "__main__":
    main()
