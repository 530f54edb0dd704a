"""Per-frame FEM compute against a fixed reference, with and without the kept fit factorisation (issue 8).

    python benchmarks/fit_reuse_speed.py [--sizes 1e5,1e6] [--frames 7] [--json PATH]

A series with ``reference="first"`` analyses every frame on the same cached reference mesh. The adaptive
recovery's normal matrices depend only on the reference, so their Cholesky factors are kept on the mesh
(``factor_reuse="auto"``, the default: built when the cached mesh is used again) and a frame only sums the
right-hand sides and solves. This script times ``compute_strain`` per frame on the cached mesh with
``factor_reuse="off"`` and ``"auto"`` alternated frame by frame in one process (same mesh, same frames; the
polydisperse packing in random order, deformed progressively by the smooth nonlinear map, fields E12, J,
distortion), medians over the frames, and checks that both give identical arrays. Also: the cost of the call
that builds the factor, and the factor's bytes per particle (counted in the mesh cache budget).
Each size runs in a fresh process.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FIELDS = ("E12", "J", "distortion")


def child(n, frames):
    import fem_strain
    from fem_strain.benchmark import get_deformation, make_layout

    L = make_layout("packing", n, seed=1)
    perm = np.random.default_rng(0).permutation(n)
    X, rad = L.positions[perm], L.radius[perm]
    f = get_deformation("nonlinear")
    ref = fem_strain.Snapshot(X, radius=rad)
    cur = [fem_strain.Snapshot(X + s * (f(X) - X), radius=rad) for s in np.linspace(0.1, 1.0, frames + 1)]
    # numba loads each kernel from its cache on first use in a process: do that on a small cloud first
    small = make_layout("packing", 3000, seed=2)
    for mode in ("off", "always", "auto"):
        fem_strain.compute_strain(fem_strain.Snapshot(small.positions, radius=small.radius),
                                  fem_strain.Snapshot(f(small.positions), radius=small.radius), warn=False,
                                  fields=FIELDS, factor_reuse=mode)
    fem_strain.clear_mesh_cache()
    fem_strain.compute_strain(ref, cur[0], warn=False, fields=FIELDS, factor_reuse="off")  # mesh built, cached
    t0 = time.perf_counter()
    fem_strain.compute_strain(ref, cur[0], warn=False, fields=FIELDS, factor_reuse="off")
    plain_call = time.perf_counter() - t0
    before = fem_strain.mesh_cache_info()["bytes"]
    t0 = time.perf_counter()
    r = fem_strain.compute_strain(ref, cur[0], warn=False, fields=FIELDS)  # builds the factor
    build = time.perf_counter() - t0
    assert r.info["fit_factor"] == "built", r.info["fit_factor"]
    factor_bytes = fem_strain.mesh_cache_info()["bytes"] - before
    rows = {"off": [], "auto": []}
    same = True
    for k in range(frames):
        out = {}
        for mode in (("off", "auto") if k % 2 == 0 else ("auto", "off")):
            c = cur[1 + k]
            t0 = time.perf_counter()
            res = fem_strain.compute_strain(ref, c, warn=False, fields=FIELDS, factor_reuse=mode)
            wall = time.perf_counter() - t0
            assert res.info["mesh_cached"] and res.info["fit_factor"] == ("reused" if mode == "auto" else "off")
            rows[mode].append({"wall": wall, "recovery": res.timings["recovery"],
                               "other_stages": sum(v for k, v in res.timings.items() if k not in ("recovery", "total"))})
            out[mode] = res
        same &= all(np.array_equal(out["off"][name], out["auto"][name], equal_nan=True) for name in FIELDS)
    med = {m: {k: float(np.median([r[k] for r in rows[m]])) for k in ("wall", "recovery", "other_stages")} for m in rows}
    print(json.dumps({"n": n, "frames": frames, "off": med["off"], "auto": med["auto"], "build_call_s": build, "plain_cached_call_s": plain_call,
                      "factor_B_per_particle": factor_bytes / n, "identical": bool(same)}))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1e5,1e6")
    ap.add_argument("--frames", type=int, default=7)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._child:
        return child(int(float(a._child)), a.frames)
    recs = []
    for s in a.sizes.split(","):
        p = subprocess.run([sys.executable, __file__, "--_child", s, "--frames", str(a.frames)], capture_output=True,
                           text=True, cwd=Path(__file__).resolve().parents[1])
        if p.returncode:
            sys.exit(p.stderr)
        recs.append(json.loads(p.stdout.strip().splitlines()[-1]))
    print("| N | compute per frame, reuse off | reuse on | ratio | recovery off | recovery on | ratio | "
          "building call (a plain cached call) | factor B/particle | identical |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in recs:
        o, w = r["off"], r["auto"]
        print(f"| {r['n']:.0e} | {o['wall']:.4f} s | {w['wall']:.4f} s | {o['wall'] / w['wall']:.2f}x | "
              f"{o['recovery']:.4f} s | {w['recovery']:.4f} s | {o['recovery'] / w['recovery']:.2f}x | "
              f"{r['build_call_s']:.3f} s ({r['plain_cached_call_s']:.3f} s) | {r['factor_B_per_particle']:.0f} | {r['identical']} |")
    if a.json:
        a.json.write_text(json.dumps(recs, indent=1))


if __name__ == "__main__":
    main()
