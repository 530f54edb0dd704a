"""The neighbour-list rebuild alone, this tree against another checkout, on one checkpoint.

    python benchmarks/rebuild_speed.py CHECKPOINT --baseline-tree DIR [--rounds 4] [--calls 40]
                                       [--threads 1 2] [--warmup 300] [--json PATH]

Each round starts a fresh process per tree and thread count (alternating which tree goes first), rebuilds
the engine from CHECKPOINT (a ``checkpoint.npz`` of ``dem run``; copy it out of a live run first), runs
``--warmup`` steps, makes five untimed rebuilds and then times ``--calls`` calls of ``Simulation._rebuild``
(the whole rebuild: cell sort, half list, CSR, particle reordering, history remap, bond re-sort and index,
per-pair constants, near-wall flags, scratch).  Printed and written: the median per call per process, the
median over rounds per tree and thread count, and baseline / this.  A rebuild's share of a run is its cost
times the rebuild frequency (``sandbox_segment_speed.py --profile`` gives both); this script times the call
only, so that a change to it is visible under a load that hides it in the step time.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _worker(checkpoint: Path, threads: int, warmup: int, calls: int) -> dict:
    import numba

    import dem
    from dem.checkpoint import load_checkpoint
    from dem.simulation import Simulation
    numba.set_num_threads(threads)
    st, _ = load_checkpoint(checkpoint)
    sim = Simulation.from_state_dict(st)
    sim.run(warmup)
    for _ in range(5):
        sim._rebuild()
    ts = []
    for _ in range(calls):
        t = time.perf_counter()
        sim._rebuild()
        ts.append(time.perf_counter() - t)
    return {"engine": str(Path(dem.__file__).resolve().parents[1]), "threads": threads,
            "median_ms": 1e3 * statistics.median(ts), "pairs_listed": int(sim._nl["pj"].shape[0]),
            "bonds": len(sim.bonds or ()), "bonds_intact": sim.bonds.n_intact if sim.bonds is not None else 0}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--baseline-tree", type=Path, required=True, metavar="DIR",
                    help="another checkout of the project (e.g. main before a change)")
    ap.add_argument("--rounds", type=int, default=4, help="alternations (fresh processes)")
    ap.add_argument("--calls", type=int, default=40, help="timed rebuild calls per process")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--warmup", type=int, default=300, help="steps before the rebuilds")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "rebuild_speed.json")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.rounds < 1 or a.calls < 1 or a.warmup < 0 or min(a.threads) < 1:
        raise SystemExit("--rounds, --calls and --threads must be >= 1, --warmup >= 0")
    if not a.checkpoint.is_file():
        raise SystemExit(f"{a.checkpoint}: no such checkpoint")
    if a.worker:
        print("ROW " + json.dumps(_worker(a.checkpoint, a.threads[0], a.warmup, a.calls)), flush=True)
        return None
    if not (a.baseline_tree / "dem" / "simulation.py").is_file():
        raise SystemExit(f"--baseline-tree {a.baseline_tree}: no dem/simulation.py there")
    trees = [a.baseline_tree.resolve(), ROOT]
    rows, load0, t0 = [], os.getloadavg(), time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    print(f"{a.checkpoint}: load average {load0[0]:.2f}, {t0}", flush=True)
    for rnd in range(a.rounds):
        for th in a.threads:
            for tree in (trees if rnd % 2 == 0 else trees[::-1]):
                env = dict(os.environ, PYTHONPATH=str(tree), NUMBA_NUM_THREADS=str(max(a.threads)))
                out = subprocess.run([sys.executable, str(Path(__file__).resolve()), str(a.checkpoint), "--worker",
                                      "--baseline-tree", str(tree), "--threads", str(th), "--calls", str(a.calls),
                                      "--warmup", str(a.warmup)], env=env, capture_output=True, text=True)
                if out.returncode:
                    raise SystemExit(f"worker on {tree} failed:\n{out.stderr[-3000:]}")
                row = json.loads(next(x for x in out.stdout.splitlines() if x.startswith("ROW "))[4:])
                if Path(row["engine"]) != tree:
                    raise SystemExit(f"worker for {tree} imported the engine of {row['engine']}")
                rows.append(dict(row, round=rnd, load_average=os.getloadavg()[0]))
    print(f"| threads | baseline {trees[0]} (ms per rebuild) | this tree | baseline / this | rounds |")
    print("|---|---|---|---|---|")
    summary = []
    for th in a.threads:
        med = [statistics.median(r["median_ms"] for r in rows if r["threads"] == th and r["engine"] == str(t))
               for t in trees]
        per = " ; ".join(" / ".join(f"{r['median_ms']:.2f}" for r in rows if r["threads"] == th
                                    and r["engine"] == str(t)) for t in trees)
        summary.append({"threads": th, "baseline_ms": med[0], "this_ms": med[1], "ratio": med[0] / med[1]})
        print(f"| {th} | {med[0]:.3f} | {med[1]:.3f} | {med[0] / med[1]:.2f}x | {per} |")
    end = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    print(f"pairs listed {rows[-1]['pairs_listed']}, bonds {rows[-1]['bonds_intact']}/{rows[-1]['bonds']} intact; "
          f"load average {load0[0]:.2f} -> {os.getloadavg()[0]:.2f}; {t0} - {end}")
    from fem_strain import atomic_path
    a.json.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(a.json) as tmp:
        Path(tmp).write_text(json.dumps({"checkpoint": str(a.checkpoint), "baseline_tree": str(trees[0]),
                                         "this_tree": str(ROOT), "utc_start": t0, "utc_end": end,
                                         "load_average_start": load0, "load_average_end": os.getloadavg(),
                                         "summary": summary, "rows": rows}, indent=2))
    return summary


if __name__ == "__main__":
    main()
