"""Speed of fem_strain.delaunay: serial sweep vs the two-core path, and scipy (qhull).

    python benchmarks/delaunay_speed.py [--sizes 1e5,1e6,4e6] [--repeats 5] [--json PATH]
                                        [--layouts ...] [--scipy]

Layouts (`--layouts`, comma-separated):

* ``lattice-random``: a square lattice jittered by 1e-3 spacing (what a settled granular
  packing looks like to the triangulator: nearly cocircular quadruples everywhere), stored
  in random order (as particles come out of a DEM dump);
* ``lattice-morton``: the same points after the Morton sort that ``fem_strain.mesh``
  applies before triangulating (what ``compute_strain`` actually hands over);
* ``uniform``: uniform random points in the unit square.

For each size and layout: the median wall time over the repeats of ``delaunay(p)`` with
``parallel=False`` (the serial sweep plus its sanity check, backend "auto") and with
``parallel=True`` (split, two sweeps in two threads each with its half's sanity check, stitch, seam check),
alternated repeat by repeat so that both see the same machine load; their ratio; the
median stage split of the two-core path (wall s); the CPU seconds of both calls (all
threads) and, for the two-core path, the wall time it would take with a free core per
thread, estimated conservatively as its CPU seconds minus the shorter of its two
concurrent sweeps ("2c est"; on a loaded machine the wall ratio cannot show the second
core, this can), with the ratio serial CPU / 2c est; whether both give the same triangle set (sizes
up to 1e6; above that, the same triangle count); and optionally scipy's qhull. numba
compile / cache load is excluded and reported separately. The load average is printed
and written to the JSON: on a shared machine give it next to every number.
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
from fem_strain import delaunay as D
from fem_strain.mesh import morton_order


def layout(name: str, n: int, rng: np.random.Generator) -> np.ndarray:
    if name == "uniform":
        return rng.random((n, 2))
    if name in ("lattice-random", "lattice-morton"):
        m = int(round(np.sqrt(n)))
        g = np.stack(np.meshgrid(np.arange(m, dtype=float), np.arange(m, dtype=float)), -1).reshape(-1, 2)
        p = (g + rng.uniform(-1e-3, 1e-3, g.shape))[rng.permutation(m * m)]
        if name == "lattice-morton":
            p = np.ascontiguousarray(p[morton_order(p)])
        return p
    raise ValueError(name)


def canon(tri: np.ndarray) -> np.ndarray:
    t = np.sort(tri, axis=1)
    return t[np.lexsort(t.T[::-1])]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1e5,1e6,4e6", help="comma-separated point counts")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--layouts", default="lattice-random,lattice-morton")
    ap.add_argument("--json", default=None, help="write results to this JSON file")
    ap.add_argument("--scipy", action="store_true", help="also time scipy.spatial.Delaunay (qhull, ~10 s at 1e6)")
    args = ap.parse_args(argv)
    sizes = [int(float(s)) for s in args.sizes.split(",") if s]
    rng = np.random.default_rng(12345)

    # first call: numba compile (cold cache) or cache load (warm cache), both paths
    t0 = time.perf_counter()
    q = rng.random((2000, 2))
    D.delaunay(q, parallel=False)
    D.delaunay(q, parallel=True)
    first_call = time.perf_counter() - t0
    load0 = os.getloadavg()
    print(f"first call (numba compile or cache load): {first_call:.2f} s; load average {load0[0]:.2f} {load0[1]:.2f}")

    rows = []
    stages = ("split", "sweeps", "stitch", "output", "check")
    hdr = (f"{'layout':15s} {'N':>9s} {'serial s':>9s} {'2-core s':>9s} {'ratio':>6s} "
           + " ".join(f"{s:>7s}" for s in stages)
           + f" {'ser cpu':>8s} {'2c cpu':>7s} {'2c est':>7s} {'ratio':>6s} {'scipy s':>8s} {'same':>5s} {'load':>5s}")
    print(hdr)
    print("-" * len(hdr))
    for name in args.layouts.split(","):
        for n in sizes:
            p = layout(name, n, rng)
            ts_serial, ts_par, cpu_serial, cpu_par, est_par, splits = [], [], [], [], [], []
            tri_s = tri_p = None
            for _ in range(args.repeats):
                c0, t0 = time.process_time(), time.perf_counter()
                tri_s = D.delaunay(p, parallel=False)
                ts_serial.append(time.perf_counter() - t0)
                cpu_serial.append(time.process_time() - c0)
                t0 = time.perf_counter()
                tri_p = D.delaunay(p, parallel=True)
                ts_par.append(time.perf_counter() - t0)
                st = {}
                c0 = time.process_time()
                D._delaunay_two_parts(D._validate(p), True, timings=st)
                cpu = time.process_time() - c0
                cpu_par.append(cpu)
                # the wall time with a free core per thread, conservatively: all CPU work but
                # the shorter of the two concurrent sweeps (prange stages counted as serial)
                est_par.append(cpu - min(st["sweep_cpu_a"], st["sweep_cpu_b"]))
                splits.append(st)
            t_s = float(np.median(ts_serial))
            t_p = float(np.median(ts_par))
            c_s = float(np.median(cpu_serial))
            c_p = float(np.median(cpu_par))
            e_p = float(np.median(est_par))
            split = {s: float(np.median([st.get(s, np.nan) for st in splits])) for s in stages}
            if n <= 1_000_000:
                same = bool(np.array_equal(canon(tri_s), canon(tri_p)))
            else:
                same = len(tri_s) == len(tri_p)
            t_sp = float("nan")
            if args.scipy:
                t0 = time.perf_counter()
                D.delaunay(p, backend="scipy")
                t_sp = time.perf_counter() - t0
            load = os.getloadavg()[0]
            row = dict(
                layout=name, n=int(len(p)), serial_s=t_s, parallel_s=t_p, ratio=t_s / t_p,
                parallel_stages_s=split, scipy_s=t_sp, n_tri=int(len(tri_s)), same_triangles=same,
                serial_all=ts_serial, parallel_all=ts_par, load_average_1min=load,
                serial_cpu_s=c_s, parallel_cpu_s=c_p, parallel_free_cores_estimate_s=e_p,
                ratio_cpu_estimate=c_s / e_p,
            )
            rows.append(row)
            print(f"{name:15s} {len(p):9d} {t_s:9.3f} {t_p:9.3f} {t_s / t_p:6.2f} "
                  + " ".join(f"{split[s]:7.3f}" for s in stages)
                  + f" {c_s:8.3f} {c_p:7.3f} {e_p:7.3f} {c_s / e_p:6.2f} {t_sp:8.2f} {'yes' if same else 'NO':>5s} {load:5.2f}")
    if args.json:
        meta = dict(
            first_call_s=first_call, repeats=args.repeats, python=platform.python_version(),
            machine=platform.machine(), cpu_count=os.cpu_count(), load_average_start=load0,
            load_average_end=os.getloadavg(),
            statistic="median wall time, warm; serial and two-core alternated repeat by repeat",
            serial="delaunay(p, parallel=False): serial sweep + sanity check",
            parallel="delaunay(p, parallel=True): split, two sweeps in two threads, each half checked in its thread, stitch, seam check",
        )
        with atomic_open(args.json, "w") as f:
            json.dump(dict(meta=meta, rows=rows), f, indent=2)
    return 0 if all(r["same_triangles"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
