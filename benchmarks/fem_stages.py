"""Stage split of a cold FEM ``compute_strain`` (mesh rebuilt every call) and peak RSS growth per particle.

    python benchmarks/fem_stages.py [--sizes 1e6] [--input arrays|ids|shuffled] [--repeats 3]
                                    [--rounds 2] [--compare SOURCE_TREE] [--json PATH]

Cloud: jittered square lattice, no radii, positions in random order, deformed by the smooth nonlinear map;
fields E11 E22 E12 J, default (adaptive) recovery. ``--input``: bare (N, 2) arrays, Snapshots with ids in
order, or Snapshots with shuffled ids (the pairing stage differs). Each size runs in a fresh process per
round; with ``--compare DIR`` the other source tree (e.g. ``git archive <commit> | tar -x -C DIR``) runs
alternately with this one (the order reversed every other round: use an even --rounds), so a before/after is
measured in the same run (report ratios on a shared machine). Peak RSS growth: VmHWM during the call minus
VmRSS just before it (inputs excluded).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fem_speed import warm_up  # one warm-up for both benchmarks (the script folder is on the path)

STAGES = ("pairing", "sort", "triangulation", "filter", "gradient", "recovery", "unsort", "measures", "total")
FIELDS = ("E11", "E22", "E12", "J")


def _status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
    return 0


def child(n, mode, repeats):
    import fem_strain
    import fem_strain.mesh as fmesh
    from fem_strain.benchmark import get_deformation, make_layout

    L = make_layout("jittered", n, seed=1)
    X = L.positions[np.random.default_rng(0).permutation(len(L.positions))]
    x = get_deformation("nonlinear")(X)
    warm_up(X, x, None, FIELDS)  # the measured paths' kernels from the cache (fem_speed.py)
    if mode == "arrays":
        ref, cur = X, x
    else:
        ids = np.arange(1, n + 1) if mode == "ids" else np.random.default_rng(2).permutation(n) + 1
        ref, cur = fem_strain.Snapshot(X, ids=ids), fem_strain.Snapshot(x, ids=ids)
    rows, growth = [], []
    for _ in range(repeats):
        # the public call; trees before the byte-budgeted cache (--compare) only have the dict
        (fmesh.clear_mesh_cache if hasattr(fmesh, "clear_mesh_cache") else fmesh._CACHE.clear)()
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")  # VmHWM := VmRSS
        except OSError:
            pass
        base = _status("VmRSS")
        res = fem_strain.compute_strain(ref, cur, warn=False, fields=FIELDS)
        growth.append((_status("VmHWM") - base) / n)
        rows.append({k: res.timings.get(k, 0.0) for k in STAGES})
        del res
    med = {k: float(np.median([r[k] for r in rows])) for k in STAGES}
    print(json.dumps({"n": n, "input": mode, "median_s": med, "rss_growth_B_per_particle": float(np.median(growth))}))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1e6")
    ap.add_argument("--input", default="arrays", choices=("arrays", "ids", "shuffled"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--compare", type=Path, default=None, help="another source tree, run alternately")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--_child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._child:
        return child(int(float(a._child[0])), a._child[1], a.repeats)
    here = Path(__file__).resolve().parents[1]
    trees = [("this", here)] + ([("compare", a.compare.resolve())] if a.compare else [])
    out = []
    print(f"{'tree':8s} {'N':>8s} " + " ".join(f"{s:>13s}" for s in STAGES) + "  B/particle  load")
    for n in (int(float(s)) for s in a.sizes.split(",")):
        for r in range(a.rounds):
            # the tree run first in a round was faster in all 8 pairs of session 8 (the host drifts within the
            # minute): reverse the order every other round
            for name, tree in (trees if r % 2 == 0 else trees[::-1]):
                env = dict(os.environ, PYTHONPATH=str(tree))
                cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", str(n), a.input,
                       "--repeats", str(a.repeats)]
                r = json.loads(subprocess.run(cmd, env=env, check=True, capture_output=True, text=True,
                                              cwd=tree).stdout.strip().splitlines()[-1])
                r.update(tree=name, source=str(tree), load=os.getloadavg()[0])
                out.append(r)
                print(f"{name:8s} {n:8.0e} " + " ".join(f"{r['median_s'][s]:13.3f}" for s in STAGES)
                      + f"  {r['rss_growth_B_per_particle']:10.0f}  {r['load']:.1f}", flush=True)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
