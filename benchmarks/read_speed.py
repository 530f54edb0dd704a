"""End-to-end read time of a LAMMPS text dump, this tree against an older commit's reader.

The dumps are written by ``fem_strain.write_snapshot`` (full precision, random id order,
radius and the attributes of a ``dem`` dump). Each timing is one ``read_snapshot`` call in a
fresh process (after one warm-up read in that process), the trees alternating, so that the
load of the machine hits both alike. The old reader comes from ``git archive <ref>``
(default c233f85, the last ``np.loadtxt`` reader).

Usage: ``python benchmarks/read_speed.py [--n 100000,1000000] [--repeats 5] [--ref c233f85] [--json out.json]``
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
t = time.perf_counter(); read_snapshot(sys.argv[1]); print(time.perf_counter() - t)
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


def _one_read(tree: Path, path: Path) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree))
    # run from the dump's folder: ``python -c`` puts the working directory first on sys.path
    out = subprocess.run([sys.executable, "-c", _ONE_READ, str(path), str(tree)], env=env, check=True,
                         capture_output=True, text=True, cwd=path.parent)
    return float(out.stdout.split()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", default="100000,1000000", help="comma-separated particle counts")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ref", default="c233f85", help="git commit of the reader to compare against")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    sizes = [int(float(v)) for v in args.n.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        old = d / "old"
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", args.ref, "fem_strain"], check=True,
                             capture_output=True).stdout
        with tarfile.open(fileobj=BytesIO(tar)) as t:
            t.extractall(old, filter="data")
        for n in sizes:
            path = d / f"n{n}.dump"
            _write_dump(n, path)
            times = {"old": [], "new": []}
            for _ in range(args.repeats):
                times["old"].append(_one_read(old, path))
                times["new"].append(_one_read(ROOT, path))
            t_old, t_new = statistics.median(times["old"]), statistics.median(times["new"])
            rows.append({"n": n, "size_MB": path.stat().st_size / 1e6, "old_s": t_old, "new_s": t_new,
                         "speedup": t_old / t_new, "old_all": times["old"], "new_all": times["new"]})
    load = os.getloadavg()[0]
    print(f"LAMMPS dump read, medians of {args.repeats} (fresh process each), load {load:.1f}, old = {args.ref}")
    print(f"{'N':>9s} {'MB':>7s} {'old s':>8s} {'new s':>8s} {'speed-up':>9s}")
    for r in rows:
        print(f"{r['n']:9d} {r['size_MB']:7.1f} {r['old_s']:8.3f} {r['new_s']:8.3f} {r['speedup']:8.1f}x")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"ref": args.ref, "repeats": args.repeats, "load": load, "rows": rows},
                                        indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
