"""Stage split of a cold FEM ``compute_strain`` (mesh rebuilt every call) and peak RSS growth per particle.

    python benchmarks/fem_stages.py [--sizes 1e6] [--cloud lattice|packing] [--input arrays|ids|shuffled]
                                    [--repeats 3] [--rounds 2] [--compare SOURCE_TREE] [--json PATH]

Cloud: ``lattice`` (default), the jittered square lattice without radii, or ``packing``, the polydisperse
packing with radii (``fem_speed.py``'s clouds), positions in random order, deformed by the smooth nonlinear
map; fields E11 E22 E12 J, default (adaptive) recovery. ``--input``: bare (N, 2) arrays, Snapshots with ids in
order, or Snapshots with shuffled ids (the pairing stage differs). Each size runs in a fresh process per
round; with ``--compare DIR`` the other source tree (e.g. ``git archive <commit> | tar -x -C DIR``) runs
alternately with this one (the order reversed every other round: use an even --rounds), so a before/after is
measured in the same run (report ratios on a shared machine). Peak RSS growth: VmHWM during the call minus
VmRSS just before it (inputs excluded). Each call's wall time, minor page faults and user / system CPU
(``getrusage``) are kept too, and the first call of each process is reported apart from the later ones: it
touches fresh memory (about 3 us per 4 KiB page on this VM), the later ones partly reuse the process's heap.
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
from fem_speed import make_cloud, warm_up  # shared with fem_speed.py (the script folder is on the path)

STAGES = ("pairing", "sort", "triangulation", "filter", "gradient", "recovery", "unsort", "measures", "total")
FIELDS = ("E11", "E22", "E12", "J")


def _status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
    return 0


def child(n, mode, repeats, cloud="lattice"):
    import resource

    import fem_strain
    import fem_strain.mesh as fmesh
    from fem_strain.benchmark import get_deformation

    X, R, _ = make_cloud(cloud, n)  # fem_speed.py's clouds, in random order
    x = get_deformation("nonlinear")(X)
    warm_up(X, x, R, FIELDS)  # the measured paths' kernels from the cache (fem_speed.py)
    if mode == "arrays" and R is None:
        ref, cur = X, x
    elif mode == "arrays":
        ref, cur = fem_strain.Snapshot(X, radius=R), fem_strain.Snapshot(x, radius=R)  # radii need a Snapshot
    else:
        ids = np.arange(1, n + 1) if mode == "ids" else np.random.default_rng(2).permutation(n) + 1
        ref, cur = fem_strain.Snapshot(X, ids=ids, radius=R), fem_strain.Snapshot(x, ids=ids, radius=R)
    rows, growth, calls = [], [], []
    for _ in range(repeats):
        # the public call; trees before the byte-budgeted cache (--compare) only have the dict
        (fmesh.clear_mesh_cache if hasattr(fmesh, "clear_mesh_cache") else fmesh._CACHE.clear)()
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")  # VmHWM := VmRSS
        except OSError:
            pass
        base = _status("VmRSS")
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        res = fem_strain.compute_strain(ref, cur, warn=False, fields=FIELDS)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        growth.append((_status("VmHWM") - base) / n)
        rows.append({k: res.timings.get(k, 0.0) for k in STAGES})
        calls.append({"wall_s": res.timings["total"], "minor_faults": r1.ru_minflt - r0.ru_minflt,
                      "user_s": r1.ru_utime - r0.ru_utime, "system_s": r1.ru_stime - r0.ru_stime})
        del res
    med = {k: float(np.median([r[k] for r in rows])) for k in STAGES}
    print(json.dumps({"n": n, "cloud": cloud, "input": mode, "median_s": med, "calls": calls, "stages": rows,
                      "rss_growth_B_per_particle": float(np.median(growth))}))


def _summary(records, name, n):
    """Medians over the rounds of one tree and size: the first calls and the later calls apart."""
    sel = [r for r in records if r["tree"] == name and r["n"] == n]
    first = [r["calls"][0] for r in sel]
    later = [c for r in sel for c in r["calls"][1:]]
    out = {}
    for label, calls in (("first", first), ("later", later)):
        if calls:
            out[label] = {k: float(np.median([c[k] for c in calls])) for k in calls[0]}
            out[label]["count"] = len(calls)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1e6")
    ap.add_argument("--input", default="arrays", choices=("arrays", "ids", "shuffled"))
    ap.add_argument("--cloud", default="lattice", choices=("lattice", "packing"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--compare", type=Path, default=None, help="another source tree, run alternately")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--_child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._child:
        return child(int(float(a._child[0])), a._child[1], a.repeats, a.cloud)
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
                       "--repeats", str(a.repeats), "--cloud", a.cloud]
                r = json.loads(subprocess.run(cmd, env=env, check=True, capture_output=True, text=True,
                                              cwd=tree).stdout.strip().splitlines()[-1])
                r.update(tree=name, source=str(tree), load=os.getloadavg()[0])
                out.append(r)
                print(f"{name:8s} {n:8.0e} " + " ".join(f"{r['median_s'][s]:13.3f}" for s in STAGES)
                      + f"  {r['rss_growth_B_per_particle']:10.0f}  {r['load']:.1f}", flush=True)
    print("\ncalls: medians over the rounds (the first call of each process apart from the later ones)")
    print(f"{'tree':8s} {'N':>8s} {'calls':>6s} {'count':>5s} {'wall s':>8s} {'faults':>8s} {'user s':>7s} {'sys s':>6s}")
    for n in sorted({r["n"] for r in out}):
        for name, _ in trees:
            for label, m in _summary(out, name, n).items():
                print(f"{name:8s} {n:8.0e} {label:>6s} {m['count']:5d} {m['wall_s']:8.3f} {m['minor_faults']:8.0f} "
                      f"{m['user_s']:7.2f} {m['system_s']:6.2f}")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
