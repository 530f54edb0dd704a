"""Snapshot I/O speed: write/read of every format at N particles, against numpy baselines.

Columns written are those of a `dem` snapshot (id type x y z radius vx vy omega layer).
Baselines measured in the same run:

* ``np.loadtxt`` of the same atom/data block (numpy's C text parser, the floor for
  the text formats: our reader adds header parsing, checks and the Snapshot);
* ``np.load`` of the npz members for npz;
* a LAMMPS-style dump (``%g``, 6 significant digits, as LAMMPS writes by default)
  next to our exact (shortest round-trip repr, up to 17 digits) dumps: float
  parsing cost grows with the digits.

Usage: ``python benchmarks/io_speed.py [--n 1000000] [--repeats 3] [--json out.json]``
"""
from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fem_strain.io import read_snapshot, write_snapshot
from fem_strain.io import lammps_dump
from fem_strain.snapshot import Snapshot, pair_snapshots


def make_snapshot(n: int, seed: int = 0) -> Snapshot:
    rng = np.random.default_rng(seed)
    return Snapshot(
        rng.random((n, 2)) * [0.35, 0.05],
        ids=np.arange(1, n + 1),
        radius=rng.uniform(3e-4, 6e-4, n),
        attrs={
            "type": rng.integers(1, 3, n),
            "vx": rng.standard_normal(n) * 1e-3,
            "vy": rng.standard_normal(n) * 1e-3,
            "omega": rng.standard_normal(n),
            "layer": rng.integers(0, 7, n),
        },
        step=10000,
    )


def lammps_style_dump(s: Snapshot, path: Path) -> None:
    """A dump as LAMMPS writes it by default: %g floats (6 significant digits)."""
    n = len(s)
    cols = [s.ids, s.attrs["type"], s.positions[:, 0], s.positions[:, 1], np.zeros(n), s.radius,
            s.attrs["vx"], s.attrs["vy"], s.attrs["omega"], s.attrs["layer"]]
    text = [list(map(str, c.tolist())) if c.dtype.kind in "iu" else [f"{v:g}" for v in c.tolist()] for c in cols]
    head = (f"ITEM: TIMESTEP\n{s.step}\nITEM: NUMBER OF ATOMS\n{n}\nITEM: BOX BOUNDS pp pp pp\n"
            f"0 0.35\n0 0.05\n-0.5 0.5\nITEM: ATOMS id type x y z radius vx vy omega layer\n")
    with open(path, "w") as fh:
        fh.write(head)
        fh.write("\n".join(map(" ".join, zip(*text))) + "\n")


def timed(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def text_block(path: Path, skip_to: bytes) -> bytes:
    raw = path.read_bytes()
    i = raw.find(skip_to)
    return raw[raw.index(b"\n", i) + 1:]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    s = make_snapshot(args.n)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for ext in (".dump", ".dump.gz", ".csv", ".npz", ".vtu"):
            p = d / ("snap" + ext)
            tw, _ = timed(lambda: write_snapshot(s, p), 1 if ext.endswith((".gz", ".dump", ".csv")) else args.repeats)
            tr, r = timed(lambda: read_snapshot(p), args.repeats)
            assert np.array_equal(r.positions, s.positions) and np.array_equal(r.radius, s.radius)
            base_name, tb = "", float("nan")
            if ext in (".dump", ".csv"):
                block = text_block(p, b"ITEM: ATOMS" if ext == ".dump" else b"id,x,y")
                delim = None if ext == ".dump" else ","
                tb, _ = timed(lambda: np.loadtxt(io.BytesIO(block), delimiter=delim, comments=None), args.repeats)
                base_name = "np.loadtxt(block)"
            elif ext == ".npz":
                def load_all():
                    with np.load(p) as z:
                        return {k: z[k] for k in z.files}
                tb, _ = timed(load_all, args.repeats)
                base_name = "np.load"
            rows.append({"case": f"ours {ext}", "n": args.n, "write_s": tw, "read_s": tr,
                         "size_MB": os.path.getsize(p) / 1e6, "baseline": base_name, "baseline_s": tb,
                         "read_over_baseline": tr / tb if tb == tb else float("nan")})

        p = d / "lammps_style.dump"
        lammps_style_dump(s, p)
        tr, r = timed(lambda: read_snapshot(p), args.repeats)
        block = text_block(p, b"ITEM: ATOMS")
        tb, _ = timed(lambda: np.loadtxt(io.BytesIO(block), comments=None), args.repeats)
        rows.append({"case": "LAMMPS-style %g .dump", "n": args.n, "write_s": float("nan"), "read_s": tr,
                     "size_MB": os.path.getsize(p) / 1e6, "baseline": "np.loadtxt(block)", "baseline_s": tb,
                     "read_over_baseline": tr / tb})

        # Last of 3 frames: earlier frames are skipped without parsing numbers.
        frames = [s, s, s]
        p = d / "traj.dump"
        lammps_dump.write_frames(frames, p)
        tr3, _ = timed(lambda: read_snapshot(p, frame=-1), args.repeats)
        tr1 = next(r["read_s"] for r in rows if r["case"] == "ours .dump")
        rows.append({"case": "ours .dump, frame -1 of 3", "n": args.n, "write_s": float("nan"), "read_s": tr3,
                     "size_MB": os.path.getsize(p) / 1e6, "baseline": "one-frame read", "baseline_s": tr1,
                     "read_over_baseline": tr3 / tr1})

    perm = np.random.default_rng(1).permutation(args.n)
    cur = s.take(perm)
    tp, _ = timed(lambda: pair_snapshots(s, cur), args.repeats)
    ts, _ = timed(lambda: np.argsort(cur.ids), args.repeats)
    rows.append({"case": "pair_snapshots (shuffled)", "n": args.n, "write_s": float("nan"), "read_s": tp,
                 "size_MB": float("nan"), "baseline": "np.argsort(ids)", "baseline_s": ts,
                 "read_over_baseline": tp / ts})

    print(f"snapshot I/O, N = {args.n}, medians of {args.repeats} (writes of text formats: 1 run)")
    print(f"{'case':30s} {'write s':>8s} {'read s':>8s} {'MB':>7s}  {'baseline':20s} {'base s':>7s} {'ratio':>6s}")
    for r in rows:
        print(f"{r['case']:30s} {r['write_s']:8.2f} {r['read_s']:8.2f} {r['size_MB']:7.1f}  "
              f"{r['baseline']:20s} {r['baseline_s']:7.2f} {r['read_over_baseline']:6.2f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"n": args.n, "repeats": args.repeats, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
