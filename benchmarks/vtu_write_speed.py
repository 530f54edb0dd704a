"""VTU writing: fem_strain's writer against meshio's on the same result, same process, alternating.

    python benchmarks/vtu_write_speed.py [--sizes 1e5,1e6] [--repeats 5] [--json out.json]

A jittered lattice in random order, deformed smoothly; ``compute_strain`` with
fields E12, J, distortion; ``StrainResult.to_vtu`` (ours) against ``meshio.write``
of the very arrays our file holds (read back with meshio), so both write the same
content. Prints the median seconds, file sizes and the ratio meshio / ours.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time

import meshio
import numpy as np

import fem_strain
from fem_strain.snapshot import Snapshot


def result(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    side = int(np.sqrt(n))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2).astype(float)
    g = g[rng.permutation(len(g))] + rng.uniform(-0.25, 0.25, (len(g), 2))
    x = g + 0.1 * np.c_[np.sin(g[:, 1] / 30), np.cos(g[:, 0] / 40)]
    return fem_strain.compute_strain(Snapshot(g), Snapshot(x), fields=["E12", "J", "distortion"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="1e5,1e6", help="particle counts (default: 1e5,1e6)")
    p.add_argument("--repeats", type=int, default=5, help="writes per writer, median reported (default: 5)")
    p.add_argument("--json", help="write the records to this JSON file")
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for n in (int(float(s)) for s in args.sizes.split(",")):
            r = result(n)
            ours, theirs = os.path.join(d, "ours.vtu"), os.path.join(d, "meshio.vtu")
            r.to_vtu(ours)  # element fields evaluated once, outside the timing
            m = meshio.read(ours)
            t_ours, t_meshio = [], []
            for _ in range(args.repeats):
                t = time.perf_counter()
                r.to_vtu(ours)
                t_ours.append(time.perf_counter() - t)
                t = time.perf_counter()
                meshio.write(theirs, m, file_format="vtu")
                t_meshio.append(time.perf_counter() - t)
            rows.append({"n_particles": r.n_particles, "ours_s": statistics.median(t_ours),
                         "meshio_s": statistics.median(t_meshio), "ours_mb": os.path.getsize(ours) / 1e6,
                         "meshio_mb": os.path.getsize(theirs) / 1e6, "load": os.getloadavg()[0]})
            row = rows[-1]
            print(f"{row['n_particles']:>9} ours {row['ours_s']:.3f} s {row['ours_mb']:.1f} MB | meshio "
                  f"{row['meshio_s']:.3f} s {row['meshio_mb']:.1f} MB | meshio/ours {row['meshio_s'] / row['ours_s']:.2f}x"
                  f" | load {row['load']:.1f}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
