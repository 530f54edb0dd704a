"""FD and LSQ speed at 1e6 particles, against OVITO's AtomicStrainModifier on the same cloud.

The cloud is a jittered lattice (jitter 0.25 spacing) in the unit square, in a
random order (DEM output in id order is spatially random), deformed by the
benchmark's nonlinear map. Timed (median of --repeats, after one warm-up run
that compiles/loads the numba kernels):

* ``fd``: ``compute_strain(method="fd", fields=("F",))`` (k = 8, grid spacing = mean spacing),
  with the fused numba cell-list k-nearest search (default) and with ``knn="kdtree"`` (scipy cKDTree),
* ``lsq``: ``compute_strain(method="lsq", fields=("F",))`` at the cutoff (default 2 spacings),
* ``lsq+d2min``: the same with D2min,
* ``ovito``: ``Pipeline.compute()`` with AtomicStrainModifier (2D cell, no pbc,
  deformation gradients + D2min output) at the same cutoff; a fresh pipeline per
  repeat, the DataCollections built outside the timing; on the random order
  and on a spatially sorted copy of the same cloud.

Also checks that our LSQ F equals OVITO's (max |dF|). Ratios are OVITO time / our time.

    .venv/bin/python benchmarks/methods_speed.py [--n 1e6] [--repeats 3] [--cutoff-factor 2] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

# before any numba parallel kernel runs: idle OpenMP threads sleep instead of spinning (shared machine)

from fem_strain import atomic_open
from fem_strain.benchmark import get_deformation, make_layout
from fem_strain.benchmark.ovito_reference import deformation_gradient, pipeline_factory
from fem_strain.methods.lsq import cell_sort
from fem_strain.strain import compute_strain


def _median_time(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=float, default=1e6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cutoff-factor", type=float, default=2.0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-ovito", action="store_true")
    a = ap.parse_args(argv)

    lay = make_layout("jittered", int(a.n), seed=0)
    rng = np.random.default_rng(1)
    X = np.ascontiguousarray(lay.positions[rng.permutation(lay.positions.shape[0])])
    x = get_deformation("nonlinear")(X)
    n = X.shape[0]
    cutoff = a.cutoff_factor * lay.spacing
    rows = []

    def ours(name, **kw):
        compute_strain(X, x, warn=False, **kw)  # warm-up: numba cache load
        t, r = _median_time(lambda: compute_strain(X, x, warn=False, **kw), a.repeats)
        stages = {k: round(v, 3) for k, v in r.timings.items()}
        rows.append({"name": name, "time_s": t, "n_particles": n, "n_invalid": int((~r.valid).sum()), "stages": stages})
        return r

    ours("fd", method="fd", fields=("F",), k=8)
    ours("fd kdtree", method="fd", fields=("F",), k=8, knn="kdtree")
    r_lsq = ours("lsq", method="lsq", fields=("F",), cutoff=cutoff)
    ours("lsq+d2min", method="lsq", fields=("F", "d2min"), cutoff=cutoff)

    have_ovito = False
    if not a.no_ovito:
        try:
            import ovito

            have_ovito = True
        except ImportError:
            print("ovito not installed: no OVITO baseline", file=sys.stderr)
    if have_ovito:
        import ovito

        for label, perm in (("ovito", None), ("ovito sorted", "sort")):
            if perm is None:
                Xo, xo = X, x
            else:
                lo = X.min(axis=0)
                ext = X.max(axis=0) - lo
                order, _ = cell_sort(X - lo, cutoff, int(ext[0] / cutoff) + 1, int(ext[1] / cutoff) + 1)
                Xo, xo = X[order], x[order]
            make = pipeline_factory(Xo, xo, cutoff, d2min=True)
            make().compute()  # warm-up
            t, data = _median_time(lambda: make().compute(), a.repeats)
            row = {"name": label, "time_s": t, "n_particles": n,
                   "n_invalid": int(data.attributes.get("AtomicStrain.invalid_particle_count", -1)),
                   "ovito_version": ".".join(map(str, ovito.version))}
            if perm is None:
                ok = r_lsq.valid
                row["max_abs_dF_vs_lsq"] = float(np.max(np.abs(deformation_gradient(data)[ok] - r_lsq["F"][ok])))
            rows.append(row)
        base = {r["name"]: r["time_s"] for r in rows}
        for r in rows:
            r["ovito_over_this"] = base["ovito"] / r["time_s"]

    print(f"{n} particles, jittered lattice in random order, nonlinear map, cutoff {a.cutoff_factor:g} spacings, "
          f"median of {a.repeats}, {os.cpu_count()} cores")
    print(f"{'run':14s} {'time_s':>8s} {'ovito/this':>10s} {'invalid':>8s}  notes")
    for r in rows:
        ratio = f"{r['ovito_over_this']:.2f}" if "ovito_over_this" in r else "-"
        note = r.get("stages", "")
        if "max_abs_dF_vs_lsq" in r:
            note = f"max |F_ovito - F_lsq| = {r['max_abs_dF_vs_lsq']:.2e}"
        print(f"{r['name']:14s} {r['time_s']:8.3f} {ratio:>10s} {r['n_invalid']:8d}  {note}")
    if a.json:
        with atomic_open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
