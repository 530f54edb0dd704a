"""Whole-run speed: ``analyze_series`` over LAMMPS dump sequences, against OVITO on the same files.

    python benchmarks/series_speed.py [--runs 1e5:20,1e6:10] [--workers 2] [--json PATH] [--no-ovito]
    python benchmarks/series_speed.py --runs 1e5:20 --ab c78bc9f [--rounds 3]   # this tree against a commit
    python benchmarks/series_speed.py --runs 1e6:10 --keep DIR --make-only     # write the dumps (e.g. under low)
    python benchmarks/series_speed.py --runs 1e6:10 --keep DIR [--baseline factor_reuse=off]   # then time them

For each run (particles:frames): a jittered particle cloud in random id order,
deformed progressively by the smooth nonlinear map (frame i: displacement
i/(frames-1) of the full map, so F is known in closed form), every frame written
as a LAMMPS text dump ``frame_NNNN.dump`` with the columns of a ``dem`` dump
(``id type x y z radius vx vy omega layer``, full precision). Measured in the
same run, on the same files:

* serial ``analyze_series(reference="first")`` (FEM, default fields, npz out, no
  per-element fields: the default of a series):
  per-frame read / compute / write, medians over frames 1.. (frame 0 builds the
  mesh; the next frame is read on one thread and the previous ones written on two
  others while a frame is computed, so these overlap: the steady wall time per
  frame of a whole series is the result); the compute time with the reference mesh
  rebuilt (cache cleared), so the speed-up of reusing it;
* the same on a ``LocalCluster`` of ``--workers`` single-threaded processes:
  wall time per frame, and its ratio to the serial wall time per frame;
* peak RSS of the serial run (a fresh subprocess) over half the frames and over
  all of them: memory must not grow with the number of frames;
* the dump reader against numpy's C parser (``np.loadtxt``, the previous path)
  on one frame;
* OVITO's AtomicStrainModifier over the file sequence (``import_file`` of
  ``frame_*.dump``, ``reference_frame=0``, cutoff 2 mean spacings, a tight 2D
  cell), per frame including its reading, and the RMS error of E11 of both.

Load matters on a shared machine: the 1-minute load average is printed next to
every measurement.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _load():
    return round(os.getloadavg()[0], 2)


def make_run(folder: Path, n: int, frames: int, seed: int = 0):
    """Write the dumps; returns (X sorted by id, final-map deformation, spacing).

    Dumps already in ``folder`` from the same (n, frames, seed) are kept (``--keep``: write them
    once, e.g. under a low CPU priority, and time them later)."""
    import fem_strain
    from fem_strain.benchmark import get_deformation, make_layout

    L = make_layout("jittered", n, seed=seed)
    X = L.positions
    n = len(X)
    rng = np.random.default_rng(seed)
    d = get_deformation("nonlinear")
    U = d(X) - X
    stamp = folder / "made.json"
    key = {"n": n, "frames": frames, "seed": seed}
    if stamp.is_file() and json.loads(stamp.read_text()) == key:
        return X, d, L.spacing
    folder.mkdir(parents=True, exist_ok=True)
    radius = np.full(n, 0.45 * L.spacing)
    for i in range(frames):
        a = i / (frames - 1)
        perm = rng.permutation(n)
        x = X + a * U
        s = fem_strain.Snapshot(x[perm], ids=perm + 1, radius=radius[perm], step=1000 * i, time=float(i),
                                attrs={"type": np.ones(n, dtype=np.int64), "vx": U[perm, 0], "vy": U[perm, 1],
                                       "omega": np.zeros(n), "layer": (perm % 7).astype(np.int64)})
        fem_strain.write_snapshot(s, folder / f"frame_{i:04d}.dump")
    stamp.write_text(json.dumps(key))
    return X, d, L.spacing


def exact_E11(d, X, a):
    F = np.eye(2) + a * (d.F(X) - np.eye(2))
    return 0.5 * (F[:, 0, 0] ** 2 + F[:, 1, 0] ** 2 - 1.0)


def _hwm_mb():
    """Peak RSS of this process image (VmHWM; ru_maxrss would include the pre-exec parent's peak)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
    return float("nan")


def child_rss(folder: str, frames: int, out: str) -> dict:
    """Serial series over the first ``frames`` files in this (fresh) process; its peak RSS."""
    import fem_strain

    files = sorted(Path(folder).glob("frame_*.dump"))[:frames]
    t0 = time.perf_counter()
    s = fem_strain.analyze_series([str(f) for f in files], reference="first", out=out)
    wall = time.perf_counter() - t0
    return {"frames": frames, "failed": len(s.failed), "wall_s": wall,
            "peak_rss_mb": _hwm_mb()}


def bench_reader(path: Path) -> dict:
    """Our reader (numba parser) against the previous path (np.loadtxt) on one dump; medians of 5.

    Wall and CPU seconds: on a loaded machine wall time is mostly waiting for a core, the
    CPU time (all threads of this process) compares the work itself."""
    import fem_strain
    from fem_strain.io import _text, lammps_dump

    fast, old, fast_cpu, old_cpu = [], [], [], []
    fem_strain.read_snapshot(path)
    orig = lammps_dump.parse_columns

    def loadtxt_columns(block, n, keep, lr, first_line, what):
        raw = block.tobytes() if isinstance(block, np.ndarray) else block
        return list(_text.parse_block(raw, n, len(keep), lr, first_line, None, what).T)

    for _ in range(5):
        t0, c0 = time.perf_counter(), time.process_time()
        a = fem_strain.read_snapshot(path)
        fast.append(time.perf_counter() - t0)
        fast_cpu.append(time.process_time() - c0)
        lammps_dump.parse_columns = loadtxt_columns
        try:
            t0, c0 = time.perf_counter(), time.process_time()
            b = fem_strain.read_snapshot(path)
            old.append(time.perf_counter() - t0)
            old_cpu.append(time.process_time() - c0)
        finally:
            lammps_dump.parse_columns = orig
        assert np.array_equal(a.positions, b.positions)
    med = lambda v: float(np.median(v))
    return {"file_mb": path.stat().st_size / 1e6, "read_s": med(fast), "loadtxt_read_s": med(old),
            "speedup": med(old) / med(fast), "read_cpu_s": med(fast_cpu), "loadtxt_read_cpu_s": med(old_cpu),
            "speedup_cpu": med(old_cpu) / med(fast_cpu), "load": _load()}


def bench_ovito(folder: Path, X, d, spacing, frames) -> dict | None:
    from fem_strain.benchmark import ovito_reference

    if not ovito_reference.available():
        return None
    from ovito.io import import_file
    from ovito.modifiers import AtomicStrainModifier

    cutoff = 2.0 * spacing
    pipe = import_file(str(folder / "frame_*.dump"), multiple_frames=True)

    def tight_2d_cell(frame, data):
        pos = np.asarray(data.particles.positions)
        lo = pos[:, :2].min(axis=0) - cutoff
        ext = pos[:, :2].max(axis=0) + cutoff - lo
        cell = data.cell_
        cell[...] = [[ext[0], 0, 0, lo[0]], [0, ext[1], 0, lo[1]], [0, 0, 1, -0.5]]
        cell.pbc = (False, False, False)
        cell.is2D = True

    pipe.modifiers.append(tight_2d_cell)
    # reference: frame 0 of the same file source (the default), as OVITO users run it
    mod = AtomicStrainModifier(cutoff=float(cutoff), reference_frame=0, output_deformation_gradients=True,
                               select_invalid_particles=True)
    pipe.modifiers.append(mod)
    times, errs = [], []
    order = None
    for i in range(1, frames):
        t0 = time.perf_counter()
        data = pipe.compute(i)
        times.append(time.perf_counter() - t0)
        ids = np.asarray(data.particles["Particle Identifier"]).astype(np.int64)
        F = ovito_reference.deformation_gradient(data)
        valid = ~np.asarray(data.particles["Selection"]).astype(bool)
        E11 = 0.5 * (F[:, 0, 0] ** 2 + F[:, 1, 0] ** 2 - 1.0)
        order = ids - 1
        ex = exact_E11(d, X[order], i / (frames - 1))
        errs.append(float(np.sqrt(np.mean((E11[valid] - ex[valid]) ** 2))))
    return {"cutoff_spacings": 2.0, "per_frame_s": float(np.median(times)), "rms_E11_last": errs[-1],
            "n_invalid_last": int((~valid).sum()), "load": _load()}


def bench_series(folder: Path, X, d, frames, workers, tmp: Path, baseline_options=None) -> dict:
    import fem_strain
    import fem_strain.mesh as fmesh

    files = [str(p) for p in sorted(folder.glob("frame_*.dump"))]
    fem_strain.compute_strain(X[:2000], X[:2000] * 1.01, warn=False)  # numba kernels loaded
    fmesh.clear_mesh_cache()
    t0 = time.perf_counter()
    s = fem_strain.analyze_series(files, reference="first", out=tmp / "serial")
    wall = time.perf_counter() - t0
    rows = [r for r in s.summary[1:] if r["status"] == "ok"]
    med = {k: float(np.median([r[f"seconds_{k}"] for r in rows])) for k in ("read", "compute", "write")}
    # the steady state: the same series again with the reference mesh already built (frame 0 then
    # costs what any frame costs); outputs are written behind the next frame's computation, so the
    # wall time per frame is below the sum of the read / compute / write medians
    t0 = time.perf_counter()
    fem_strain.analyze_series(files, reference="first", out=tmp / "steady")
    steady = (time.perf_counter() - t0) / frames
    base = None
    if baseline_options:
        b = fem_strain.analyze_series(files, reference="first", out=tmp / "baseline", **baseline_options)
        brows = [r for r in b.summary[1:] if r["status"] == "ok"]
        base = {"options": baseline_options,
                **{k: float(np.median([r[f"seconds_{k}"] for r in brows])) for k in ("read", "compute", "write")}}
    # accuracy of the last frame against the closed form
    last = s[s.names[-1]]
    ex = exact_E11(d, X[last.ids - 1], 1.0)
    v = last.valid
    rms = float(np.sqrt(np.mean((last["E11"][v] - ex[v]) ** 2)))
    # the same frames with the mesh rebuilt each time
    ref = fem_strain.read_snapshot(files[0])
    rebuilt = []
    for f in files[1:4]:
        cur = fem_strain.read_snapshot(f)
        fmesh.clear_mesh_cache()
        t0 = time.perf_counter()
        fem_strain.compute_strain(ref, cur, warn=False)
        rebuilt.append(time.perf_counter() - t0)
    # writing a result of a few fields (E12, J, distortion; no per-element values), medians of 5
    few = fem_strain.compute_strain(ref, fem_strain.read_snapshot(files[-1]), fields=("E12", "J", "distortion"),
                                    warn=False)
    few_t = []
    for _ in range(5):
        t0 = time.perf_counter()
        few.to_npz(tmp / "few.npz", element=False)
        few_t.append(time.perf_counter() - t0)
    out = {"write_few_fields_npz_s": float(np.median(few_t)), "write_few_fields_mb": (tmp / "few.npz").stat().st_size / 1e6,
           "serial": {"wall_s": wall, "per_frame_wall_s": wall / frames, "median_frame_s": med,
                      "per_frame_s": sum(med.values()), "steady_wall_per_frame_s": steady,
                      "failed": len(s.failed), "load": _load()},
           "baseline": base,
           "compute_mesh_rebuilt_s": float(np.median(rebuilt)),
           "mesh_reuse_speedup": float(np.median(rebuilt) / med["compute"]), "rms_E11_last": rms}
    if workers:
        from distributed import Client, LocalCluster

        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                          env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}) as cluster, Client(cluster) as c:
            c.run(lambda: __import__("fem_strain").compute_strain(np.random.rand(500, 2), np.random.rand(500, 2) * 0 +
                                                                    np.random.rand(500, 2), warn=False) and None)
            t0 = time.perf_counter()
            p = fem_strain.analyze_series(files, reference="first", out=tmp / "dask", client=c)
            pwall = time.perf_counter() - t0
            rss = c.run(_hwm_mb)
        diffs = [np.abs(np.load(tmp / "serial" / f"{n}.npz")["E"] - np.load(tmp / "dask" / f"{n}.npz")["E"])
                 for n in s.names]
        same = all(np.array_equal(np.load(tmp / "serial" / f"{n}.npz")["E"], np.load(tmp / "dask" / f"{n}.npz")["E"],
                                  equal_nan=True) for n in s.names)
        # single-threaded workers triangulate on one thread: another triangle order, so sums in
        # another order (the issue allows 1e-12)
        max_diff = float(max(np.nanmax(d) if np.isfinite(d).any() else 0.0 for d in diffs))
        out["dask"] = {"workers": workers, "wall_s": pwall, "per_frame_wall_s": pwall / frames,
                       "speedup_vs_serial": wall / pwall, "identical_to_serial": bool(same),
                       "max_abs_diff_E_vs_serial": max_diff,
                       "failed": len(p.failed), "worker_peak_rss_mb": sorted(rss.values()), "load": _load()}
    return out


# per-frame medians (frames 1..) of a serial npz series, in a fresh process over the tree on PYTHONPATH
_SPLIT_CHILD = """
import json, sys, tempfile
from pathlib import Path
import numpy as np
import fem_strain
assert fem_strain.__file__.startswith(sys.argv[3]), fem_strain.__file__
files = [str(f) for f in sorted(Path(sys.argv[1]).glob("frame_*.dump"))[:int(sys.argv[2])]]
fem_strain.compute_strain(np.random.rand(2000, 2), np.random.rand(2000, 2), warn=False)  # kernels loaded
import time
with tempfile.TemporaryDirectory() as out:
    s = fem_strain.analyze_series(files, reference="first", out=out)
with tempfile.TemporaryDirectory() as out:  # the steady state: the mesh built, the readers compiled
    t0 = time.perf_counter()
    fem_strain.analyze_series(files, reference="first", out=out)
    wall = (time.perf_counter() - t0) / len(files)
rows = [r for r in s.summary[1:] if r["status"] == "ok"]
split = {k: float(np.median([r["seconds_" + k] for r in rows])) for k in ("read", "compute", "write")}
print(json.dumps({**split, "wall": wall}))
"""


def ab_compare(ref: str, n: int, frames: int, rounds: int, keep) -> int:
    """This tree against commit ``ref`` (``git archive``): the per-frame split and the steady wall time per
    frame of each in fresh processes, alternating, plus OVITO over the same files in every round; medians
    over rounds."""
    import tarfile
    from io import BytesIO

    root = Path(__file__).resolve().parents[1]
    tmp = Path(keep or tempfile.mkdtemp(prefix="series_ab_"))
    folder = tmp / f"n{n}" / "frames"
    X, d, spacing = make_run(folder, n, frames)
    old = tmp / f"tree_{ref}"
    tar = subprocess.run(["git", "-C", str(root), "archive", ref, "fem_strain"], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(tar)) as t:
        t.extractall(old, filter="data")
    res = {"before": [], "after": [], "ovito": [], "load": [_load()]}
    for _ in range(rounds):
        for key, tree in (("before", old), ("after", root)):
            env = dict(os.environ, PYTHONPATH=str(tree))
            # -c from the frames' folder: this script's own sys.path entry would import this tree
            out = subprocess.run([sys.executable, "-c", _SPLIT_CHILD, str(folder), str(frames), str(tree)], env=env,
                                 capture_output=True, text=True, check=True, cwd=folder).stdout
            res[key].append(json.loads(out.splitlines()[-1]))
        ov = bench_ovito(folder, X, d, spacing, frames)
        res["ovito"].append(float("nan") if ov is None else ov["per_frame_s"])
        res["load"].append(_load())
    print(f"# {len(X)} particles x {frames} frames, {rounds} rounds, load {min(res['load'])}-{max(res['load'])}, "
          f"before = {ref}")
    ovito = float(np.median(res["ovito"]))
    print(f"{'tree':>8} {'read':>7} {'compute':>7} {'write':>7} {'wall':>7} {'ovito':>7} {'wall/ovito':>10}")
    for key in ("before", "after"):
        # read / compute / write overlap on threads: the steady wall time per frame is the result
        m = {k: float(np.median([r[k] for r in res[key]])) for k in ("read", "compute", "write", "wall")}
        print(f"{key:>8} {m['read']:7.3f} {m['compute']:7.3f} {m['write']:7.3f} {m['wall']:7.3f} {ovito:7.3f} "
              f"{m['wall'] / ovito:10.3f}")
    print(json.dumps(res))
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default="1e5:20,1e6:10", help="particles:frames, comma-separated")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-ovito", action="store_true")
    ap.add_argument("--keep", default=None, help="folder to keep the generated dumps in")
    ap.add_argument("--ab", default=None, metavar="REF",
                    help="instead: per-frame split of this tree against commit REF (fresh processes, alternating) "
                         "and OVITO, on the first run of --runs")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of --ab")
    ap.add_argument("--baseline", default=None, metavar="OPT=VALUE,...",
                    help="also a serial series with these options (e.g. factor_reuse=off): its per-frame split")
    ap.add_argument("--make-only", action="store_true", help="write the dumps into --keep and stop")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child_rss(a.child[0], int(a.child[1]), a.child[2])))
        return 0
    if a.ab:
        n, frames = a.runs.split(",")[0].split(":")
        return ab_compare(a.ab, int(float(n)), int(frames), a.rounds, a.keep)
    results = []
    for spec in a.runs.split(","):
        n, frames = spec.split(":")
        n, frames = int(float(n)), int(frames)
        tmp = Path(a.keep or tempfile.mkdtemp(prefix="series_speed_")) / f"n{n}"
        folder = tmp / "frames"
        t0 = time.perf_counter()
        X, d, spacing = make_run(folder, n, frames)
        print(f"# {len(X)} particles x {frames} frames written in {time.perf_counter() - t0:.0f} s "
              f"(load {_load()})", flush=True)
        if a.make_only:
            continue
        r = {"n_particles": len(X), "frames": frames, "load_start": _load()}
        r["reader"] = bench_reader(folder / "frame_0001.dump")
        print(f"# reader {r['reader']}", flush=True)
        baseline = None
        if a.baseline:
            baseline = {}
            for item in a.baseline.split(","):
                k, v = item.split("=", 1)
                baseline[k] = v
        outs = Path(tempfile.mkdtemp(prefix="out_", dir=tmp))  # fresh: kept dumps, never kept results
        r.update(bench_series(folder, X, d, frames, a.workers, outs, baseline))
        print(f"# series {r['serial']} dask {r.get('dask')}", flush=True)
        rss = []
        for k in (max(2, frames // 2), frames):
            cmd = [sys.executable, __file__, "--child", str(folder), str(k), str(outs / f"rss{k}")]
            rss.append(json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout))
        r["peak_rss"] = rss
        shutil.rmtree(outs, ignore_errors=True)
        if not a.no_ovito:
            r["ovito"] = bench_ovito(folder, X, d, spacing, frames)
            if r["ovito"]:
                m = r["serial"]["median_frame_s"]
                r["ovito_ratio"] = r["ovito"]["per_frame_s"] / r["serial"]["per_frame_s"]
                r["ovito_ratio_steady_wall"] = r["ovito"]["per_frame_s"] / r["serial"]["steady_wall_per_frame_s"]
                # OVITO writes nothing: the like-for-like ratio is against our read + compute
                r["ovito_ratio_read_compute"] = r["ovito"]["per_frame_s"] / (m["read"] + m["compute"])
        r["load_end"] = _load()
        results.append(r)
        print(json.dumps(r), flush=True)
    print()
    if not results:
        return 0
    print(f"{'N':>8} {'frames':>6} {'read':>7} {'compute':>7} {'write':>7} {'frame':>7} {'wall':>7} {'rebuilt':>7} "
          f"{'dask2':>7} {'x':>5} {'rss½':>6} {'rss':>6} {'ovito':>7} {'ratio':>6} {'ratioRC':>7} {'rmsE11':>8} "
          f"{'ovitoE11':>8}")
    for r in results:
        m = r["serial"]["median_frame_s"]
        dk = r.get("dask", {})
        ov = r.get("ovito") or {}
        print(f"{r['n_particles']:>8} {r['frames']:>6} {m['read']:>7.3f} {m['compute']:>7.3f} {m['write']:>7.3f} "
              f"{r['serial']['per_frame_s']:>7.3f} {r['serial']['steady_wall_per_frame_s']:>7.3f} "
              f"{r['compute_mesh_rebuilt_s']:>7.3f} "
              f"{dk.get('per_frame_wall_s', float('nan')):>7.3f} {dk.get('speedup_vs_serial', float('nan')):>5.2f} "
              f"{r['peak_rss'][0]['peak_rss_mb']:>6.0f} {r['peak_rss'][1]['peak_rss_mb']:>6.0f} "
              f"{ov.get('per_frame_s', float('nan')):>7.3f} {r.get('ovito_ratio', float('nan')):>6.2f} "
              f"{r.get('ovito_ratio_read_compute', float('nan')):>7.2f} "
              f"{r['rms_E11_last']:>8.1e} {ov.get('rms_E11_last', float('nan')):>8.1e}")
    for r in results:
        q = r.get("ovito_ratio_steady_wall", float("nan"))
        print(f"# {r['n_particles']}: load {r['load_start']}-{r['load_end']}; OVITO / our wall per frame "
              f"(steady, writing included) {q:.2f}: our whole frame is {1 / q:.3f} of OVITO's time (goal <= 1/3)")
        if r.get("baseline"):
            b = r["baseline"]
            print(f"# {r['n_particles']}: with {b['options']}: read {b['read']:.3f} compute {b['compute']:.3f} "
                  f"write {b['write']:.3f}")
    for r in results:
        print(f"# {r['n_particles']}: npz of 3 fields (E12 J distortion, no element values) written in "
              f"{r['write_few_fields_npz_s'] * 1e3:.1f} ms ({r['write_few_fields_mb']:.1f} MB)")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
