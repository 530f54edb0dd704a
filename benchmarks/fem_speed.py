"""FEM strain path: wall time by stage and peak memory at 1e4, 1e5, 1e6 particles, against OVITO.

    python benchmarks/fem_speed.py [--sizes 1e4,1e5,1e6] [--repeats 3] [--json PATH] [--no-ovito]

Input: an irregular polydisperse disk packing (``make_layout("packing")``)
stored in random order (as DEM output in id order is spatially random),
deformed by the smooth nonlinear map; written to LAMMPS dumps and read back,
so "read" is the real file reading. Each size runs in a fresh subprocess so
peak memory (VmHWM, reset before the strain computation) is its own. The mesh
cache is cleared between repeats: the triangulation is always counted.
Reported: median over repeats per stage, total end to end (read excluded and
included), RMS error of E11/E12/J against the exact solution, and OVITO's
AtomicStrainModifier (cutoff 2 mean spacings, same random order, 2 threads) on the
same cloud in the same run, with its accuracy, and the time ratio.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

STAGES = ("read", "pairing", "sort", "triangulation", "filter", "gradient", "recovery", "unsort", "measures")


def _hwm_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _reset_hwm():
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def run_one(n, repeats, ovito, recovery):
    import fem_strain
    import fem_strain.mesh as fmesh
    from fem_strain.benchmark import exact_fields, get_deformation, make_layout
    from fem_strain.benchmark import ovito_reference

    cache = Path(tempfile.gettempdir()) / f"fem_strain_bench_packing_{n}.npz"
    if cache.exists():
        z = np.load(cache)
        X, R = z["X"], z["R"]
    else:
        L = make_layout("packing", n, seed=1)
        perm = np.random.default_rng(0).permutation(len(L.positions))
        X, R = L.positions[perm], L.radius[perm]
        np.savez(cache, X=X, R=R)
    d = get_deformation("nonlinear")
    x = d(X)
    tmp = Path(tempfile.mkdtemp())
    fem_strain.write_snapshot(fem_strain.Snapshot(X, radius=R), tmp / "ref.dump")
    fem_strain.write_snapshot(fem_strain.Snapshot(x, radius=R), tmp / "cur.dump")
    # warm-up: numba kernels load from cache
    fem_strain.compute_strain(X[:2000], x[:2000], warn=False)
    rows = []
    peak = []
    for _ in range(repeats):
        fmesh._CACHE.clear()
        _reset_hwm()
        base = _hwm_mb()
        t0 = time.perf_counter()
        ref = fem_strain.read_snapshot(tmp / "ref.dump")
        cur = fem_strain.read_snapshot(tmp / "cur.dump")
        t_read = time.perf_counter() - t0
        res = fem_strain.compute_strain(ref, cur, recovery=recovery, warn=False)
        t_all = time.perf_counter() - t0
        peak.append(_hwm_mb() - base)
        row = {k: res.timings.get(k, 0.0) for k in STAGES if k != "read"}
        row["read"] = t_read
        row["strain_total"] = res.timings["total"]
        row["end_to_end"] = t_all
        rows.append(row)
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    ex = exact_fields(d, res.reference_positions, ("E11", "E12", "J"))
    v = res.valid
    err = {f: float(np.sqrt(np.mean((res[f][v] - ex[f][v]) ** 2))) for f in ex}
    out = {"n_particles": int(len(X)), "recovery": recovery, "repeats": repeats, "median_s": med,
           "peak_mem_mb_over_baseline": float(np.median(peak)), "process_peak_mb": _hwm_mb(),
           "rms": err, "n_flagged": int((~v).sum()), "n_triangles": res.info["n_triangles"]}
    if ovito and ovito_reference.available():
        spacing = np.sqrt(np.ptp(X[:, 0]) * np.ptp(X[:, 1]) / len(X))
        times = []
        for _ in range(repeats):
            F, _, invalid, sec = ovito_reference.ovito_atomic_strain(X, x, 2.0 * spacing)
            times.append(sec)
        from fem_strain.measures import evaluate

        H = F.copy()
        H[:, 0, 0] -= 1
        H[:, 1, 1] -= 1
        ov = evaluate(H, ("E11", "E12", "J"))
        ok = ~invalid
        exo = exact_fields(d, X, ("E11", "E12", "J"))
        out["ovito"] = {"cutoff_spacings": 2.0, "median_s": float(np.median(times)),
                        "rms": {f: float(np.sqrt(np.mean((ov[f][ok] - exo[f][ok]) ** 2))) for f in ov},
                        "n_invalid": int(invalid.sum())}
        out["ovito_time_ratio"] = out["ovito"]["median_s"] / med["strain_total"]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="1e4,1e5,1e6", help="particle counts (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="repeats per size, median reported (default: %(default)s)")
    p.add_argument("--recovery", default="adaptive", help="FEM recovery (default: %(default)s, the library default)")
    p.add_argument("--json", default=None, help="write the records to this JSON file")
    p.add_argument("--no-ovito", action="store_true", help="skip the OVITO comparison")
    p.add_argument("--_child", type=int, default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a._child is not None:
        print(json.dumps(run_one(a._child, a.repeats, not a.no_ovito, a.recovery)))
        return 0
    records = []
    for n in [int(float(s)) for s in a.sizes.split(",")]:
        cmd = [sys.executable, __file__, "--_child", str(n), "--repeats", str(a.repeats), "--recovery", a.recovery]
        if a.no_ovito:
            cmd.append("--no-ovito")
        out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
        if out.returncode:
            print(out.stderr, file=sys.stderr)
            return 1
        records.append(json.loads(out.stdout.strip().splitlines()[-1]))
    hdr = f"{'N':>9} " + " ".join(f"{s[:7]:>7}" for s in STAGES) + f" {'strain':>7} {'e2e':>7} {'peakMB':>7} {'rmsE11':>9} {'ovito_s':>8} {'ovitoE11':>9} {'ratio':>6}"
    print(f"FEM ({a.recovery}) median seconds per stage, {a.repeats} repeats; 'strain' = compute_strain, 'e2e' = read + strain")
    print(hdr)
    for r in records:
        m = r["median_s"]
        ov = r.get("ovito")
        print(f"{r['n_particles']:>9} " + " ".join(f"{m[s]:>7.3f}" for s in STAGES)
              + f" {m['strain_total']:>7.3f} {m['end_to_end']:>7.3f} {r['peak_mem_mb_over_baseline']:>7.0f} {r['rms']['E11']:>9.2e}"
              + (f" {ov['median_s']:>8.3f} {ov['rms']['E11']:>9.2e} {r['ovito_time_ratio']:>6.2f}" if ov else ""))
    if a.json:
        from fem_strain import atomic_open

        with atomic_open(a.json, "w") as fh:
            json.dump(records, fh, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
