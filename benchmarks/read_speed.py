"""End-to-end read time of a LAMMPS text dump, this tree against an older commit's reader.

The dumps are written by ``fem_strain.write_snapshot`` (full precision, random id order,
radius and the attributes of a ``dem`` dump). Each timing is one ``read_snapshot`` call in a
fresh process (after one warm-up read in that process), the trees alternating, so that the
load of the machine hits both alike. The old reader comes from ``git archive <ref>``
(default c233f85, the last ``np.loadtxt`` reader).

Usage: ``python benchmarks/read_speed.py [--n 100000,1000000] [--repeats 5] [--ref c233f85,988f7a7] [--json out.json]
[--keep DIR [--make-only]]``

Wall and CPU seconds of the read are printed: on a loaded machine the wall time includes waiting for
a core, the CPU time (all threads) is the work.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_ONE_READ = """
import sys, time
import fem_strain
from fem_strain import read_snapshot
fem_strain_file = fem_strain.__file__
read_snapshot(sys.argv[1])
t, c = time.perf_counter(), time.process_time(); read_snapshot(sys.argv[1])
print(time.perf_counter() - t, time.process_time() - c)
assert fem_strain_file.startswith(sys.argv[2]), fem_strain_file
"""


def _write_dump(n: int, path: Path) -> None:
    import numpy as np

    from fem_strain import Snapshot, write_snapshot

    rng = np.random.default_rng(0)
    s = Snapshot(rng.random((n, 2)) * [0.35, 0.05], ids=rng.permutation(n) + 1, radius=rng.uniform(3e-4, 6e-4, n),
                 attrs={"type": rng.integers(1, 3, n), "vx": rng.standard_normal(n) * 1e-3,
                        "vy": rng.standard_normal(n) * 1e-3, "omega": rng.standard_normal(n),
                        "layer": rng.integers(0, 7, n)}, step=10000)
    write_snapshot(s, path)


def _dump(folder: Path, n: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"n{n}.dump"
    if not path.is_file():
        tmp = path.with_name(f".n{n}.partial.dump")
        _write_dump(n, tmp)
        tmp.replace(path)
    return path


def _one_read(tree: Path, path: Path) -> tuple[float, float]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    # run from the dump's folder: ``python -c`` puts the working directory first on sys.path
    out = subprocess.run([sys.executable, "-c", _ONE_READ, str(path), str(tree)], env=env, check=True,
                         capture_output=True, text=True, cwd=path.parent)
    wall, cpu = out.stdout.split()[-2:]
    return float(wall), float(cpu)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="100000,1000000", help="comma-separated particle counts")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ref", default="c233f85", help="git commit(s) of the reader(s) to compare against, comma-separated")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--keep", type=Path, default=None,
                    help="folder for the dumps: written once, reused by later runs (time them separately)")
    ap.add_argument("--make-only", action="store_true", help="write the dumps into --keep and stop")
    args = ap.parse_args(argv)
    sizes = [int(float(v)) for v in args.n.split(",")]
    refs = args.ref.split(",")
    rows = []
    loads = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        trees = {}
        for ref in refs:
            trees[ref] = d / f"old_{ref}"
            tar = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "fem_strain"], check=True,
                                 capture_output=True).stdout
            with tarfile.open(fileobj=BytesIO(tar)) as t:
                t.extractall(trees[ref], filter="data")
        trees["new"] = ROOT
        if args.make_only:
            for n in sizes:
                _dump(args.keep or d, n)
            return 0
        for n in sizes:
            path = _dump(args.keep or d, n)
            times = {k: [] for k in trees}
            for _ in range(args.repeats):
                for k, tree in trees.items():  # alternating, so the load hits every tree alike
                    times[k].append(_one_read(tree, path))
            loads.append(os.getloadavg()[0])
            med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in times.items()}
            rows.append({"n": n, "size_MB": path.stat().st_size / 1e6, "new_s": med["new"][0], "new_cpu_s": med["new"][1],
                         "refs": {r: {"s": med[r][0], "cpu_s": med[r][1], "speedup": med[r][0] / med["new"][0],
                                      "speedup_cpu": med[r][1] / med["new"][1]} for r in refs},
                         "all": times})
    print(f"LAMMPS dump read, medians of {args.repeats} (fresh process each), wall s (CPU s of the process), "
          f"load {min(loads):.1f}-{max(loads):.1f}")
    print(f"{'N':>9s} {'MB':>7s} {'this tree':>17s} " + " ".join(f"{r:>26s}" for r in refs))
    for r in rows:
        cells = " ".join(f"{v['s']:7.3f} ({v['cpu_s']:5.3f}) {v['speedup']:5.2f}x" + " " * 3 for v in r["refs"].values())
        print(f"{r['n']:9d} {r['size_MB']:7.1f} {r['new_s']:8.3f} ({r['new_cpu_s']:6.3f}) {cells}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"refs": refs, "repeats": args.repeats, "loads": loads, "rows": rows},
                                        indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
