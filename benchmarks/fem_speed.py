"""FEM strain path, cold: wall time by stage and peak memory growth at 1e6-1e7 particles, against OVITO.

    python benchmarks/fem_speed.py [--clouds packing,lattice] [--orders random,spatial] [--sizes 1e6,4e6,1e7]
                                   [--repeats 3] [--ovito-max 4e6] [--json PATH] [--no-ovito] [--mem-profile]

Clouds (deformed by the smooth nonlinear map of ``fem_strain.benchmark``):

* ``packing``: the irregular polydisperse disk packing (``make_layout("packing")``)
  with radii, so the mesh filter takes the spacing from ``2 r``;
* ``lattice``: a jittered square lattice (``make_layout("jittered")``, jitter
  0.25 spacings) without radii, so the spacing comes from the Delaunay edges.

Input orders (``--orders``, the order of the rows handed to both codes; the
same positions either way):

* ``random`` (default): a random permutation, as DEM output written in id
  order is spatially random once the particles have moved;
* ``spatial``: the order a code that sorts its particles in memory writes
  them, e.g. LAMMPS with ``atom_modify sort`` (its default) and no
  ``dump_modify sort id``: square bins of one mean spacing, rows of bins
  bottom to top, bins left to right within a row (x fastest, as LAMMPS's
  bin index), the random order kept inside a bin (a stable sort). OVITO's
  neighbour search is about 3x faster on such input.

Both are handed to ``compute_strain`` as in-memory Snapshots (default ids;
reading files has its own benchmark, ``benchmarks/read_speed.py``), with the
default recovery and ``fields=E11,E22,E12,J``.

Every repeat is **cold**: the mesh cache is cleared before each call (and the
result is checked to say ``info["mesh_cached"] == False``), so the
triangulation is always counted; a cached repeat on the same positions looks
up to 3x faster and is never reported.

Each (cloud, size) runs in a fresh subprocess, after an untimed warm-up call on
every k-th particle (about 60,000, spread over the whole domain in either order,
so the numba kernels of the two-core triangulation and the parallel recovery
load from their cache; its mesh is not the measured one, and the cache is
cleared). Peak RSS growth is measured on the first call: ``VmHWM`` reset
(``/proc/self/clear_refs``) just before the call, minus ``VmRSS`` at that moment, so the inputs (both Snapshots) are excluded and the
result and the cached mesh are included. Later repeats only give times (freed
heap may stay mapped in the process and hide growth).

OVITO's AtomicStrainModifier (cutoff 2 mean spacings, 2D cell, no pbc, each
configuration in its own tight cell, see ``fem_strain.benchmark.ovito_reference``)
runs on the same cloud in the same process after ours, a fresh pipeline per
repeat; above ``--ovito-max`` particles it is skipped (its time grows faster
than linearly in random order; the reason is printed). Ratio = ours / OVITO.

``--mem-profile`` (not for timing) samples the process's RSS every ~2 ms from a
separate sampler process and reports the peak RSS growth inside each stage.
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

STAGES = ("pairing", "sort", "triangulation", "filter", "gradient", "recovery", "unsort", "measures")
FIELDS = ("E11", "E22", "E12", "J")
CLOUDS = ("packing", "lattice")


def _status_kb(key, pid="self"):
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(key):
                return int(line.split()[1])
    return -1


def _reset_hwm():
    """Reset VmHWM to the current RSS (Linux >= 4.0); False if not permitted."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def make_cloud(cloud, n):
    """(X, radius or None, mean spacing): ``n`` particles in random order; the packing is cached in /tmp."""
    from fem_strain.benchmark import make_layout

    if cloud == "packing":
        cache = Path(tempfile.gettempdir()) / f"fem_strain_bench_packing_{n}.npz"
        if cache.exists():
            z = np.load(cache)
            X, R = z["X"], z["R"]
        else:  # the packing generator takes ~20 s per 1e6 particles
            L = make_layout("packing", n, seed=1)
            perm = np.random.default_rng(0).permutation(len(L.positions))
            X, R = L.positions[perm], L.radius[perm]
            tmp = cache.with_name(cache.stem + f".{os.getpid()}.npz")
            np.savez(tmp, X=X, R=R)
            tmp.replace(cache)
    elif cloud == "lattice":
        L = make_layout("jittered", n, seed=1)
        X = L.positions[np.random.default_rng(0).permutation(len(L.positions))]
        R = None
    else:
        raise SystemExit(f"unknown cloud {cloud!r}; valid: {', '.join(CLOUDS)}")
    spacing = float(np.sqrt(np.ptp(X[:, 0]) * np.ptp(X[:, 1]) / len(X)))
    return np.ascontiguousarray(X), R, spacing


ORDERS = ("random", "spatial")


def apply_order(X, R, spacing, order):
    """(X, R) reordered as ``order`` says (see the module docstring); ``random`` is how make_cloud stores them."""
    if order == "random":
        return X, R
    if order != "spatial":
        raise SystemExit(f"unknown order {order!r}; valid: {', '.join(ORDERS)}")
    lo = X.min(axis=0)
    col = np.floor((X[:, 0] - lo[0]) / spacing).astype(np.int64)
    row = np.floor((X[:, 1] - lo[1]) / spacing).astype(np.int64)
    perm = np.argsort(row * (int(col.max()) + 1) + col, kind="stable")
    return np.ascontiguousarray(X[perm]), None if R is None else R[perm]


#: particles of the warm-up call: above the two-core triangulation's threshold (50,000), so it takes the paths the
#: measured calls take
WARM_UP_POINTS = 60_000


def warm_up(X, x, R, fields, recovery="adaptive"):
    """One untimed call on every k-th particle (k >= 2, about WARM_UP_POINTS of them), then the mesh cache cleared.

    The numba kernels of every path the measured calls take load from their cache here, the two-core
    triangulation and the parallel recovery included: a stride spans the whole domain in any input order,
    where the first rows of spatially ordered input are a thin strip (and 5,000 of them took the serial
    sweep). Radii, if any, are scaled by sqrt(k) to the subset's spacing, so the radius filter keeps its
    triangles. The subset's positions are not the measured cloud's: its mesh is never the one measured."""
    import fem_strain

    k = max(2, len(X) // WARM_UP_POINTS)  # never the measured positions themselves
    ref = fem_strain.Snapshot(X[::k], radius=None if R is None else R[::k] * np.sqrt(k))
    cur = fem_strain.Snapshot(x[::k], radius=ref.radius)
    fem_strain.compute_strain(ref, cur, fields=fields, recovery=recovery, warn=False)
    _clear_mesh_cache()


def _clear_mesh_cache():
    import fem_strain.mesh as fmesh

    if hasattr(fmesh, "clear_mesh_cache"):
        fmesh.clear_mesh_cache()
    else:  # trees before the byte-budgeted cache
        fmesh._CACHE.clear()


_SAMPLER = r"""
import sys, time
pid, out = sys.argv[1], sys.argv[2]
rows = []
page = 4096
try:
    while True:
        with open(f"/proc/{pid}/statm") as fh:
            rss = int(fh.read().split()[1]) * page
        rows.append(f"{time.monotonic():.6f} {rss}")
        time.sleep(0.002)
except (FileNotFoundError, ProcessLookupError, KeyboardInterrupt):
    pass
finally:
    open(out, "w").write("\n".join(rows))
"""


def _profile_call(call):
    """Run ``call()`` while a sampler process records this process's RSS; returns (result, t0, samples)."""
    import signal

    fd, path = tempfile.mkstemp(suffix=".rss")
    os.close(fd)
    proc = subprocess.Popen([sys.executable, "-c", _SAMPLER, str(os.getpid()), path])
    time.sleep(0.3)
    t0 = time.monotonic()
    res = call()
    t1 = time.monotonic()
    time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    proc.wait()
    rows = np.loadtxt(path, ndmin=2)
    os.unlink(path)
    return res, t0, t1, rows


def _stage_peaks(res, t0, t1, rows, base_bytes):
    """Peak RSS growth (MB over the pre-call RSS) inside each stage, stages laid end to end from t0."""
    out = {}
    t = t0
    spans = [(s, res.timings[s]) for s in STAGES if s in res.timings]
    spent = sum(d for _, d in spans)
    spans.append(("result", max(0.0, (t1 - t0) - spent)))
    for name, dur in spans:
        sel = (rows[:, 0] >= t) & (rows[:, 0] <= t + dur)
        out[name] = float((rows[sel, 1].max() - base_bytes) / 2**20) if sel.any() else float("nan")
        t += dur
    return out


def run_one(cloud, n, repeats, ovito_repeats, ovito, recovery, mem_profile, order="random"):
    import gc

    import fem_strain
    from fem_strain.benchmark import exact_fields, get_deformation
    from fem_strain.benchmark import ovito_reference

    X, R, spacing = make_cloud(cloud, n)
    X, R = apply_order(X, R, spacing, order)
    d = get_deformation("nonlinear")
    x = d(X)
    ref = fem_strain.Snapshot(X, radius=R)
    cur = fem_strain.Snapshot(x, radius=R)
    # warm-up: the numba kernels of the measured paths load from their cache (and any lazy import happens here)
    warm_up(X, x, R, FIELDS, recovery)
    gc.collect()

    rows, rss_growth = [], None
    profile = None
    for k in range(repeats):
        _clear_mesh_cache()
        gc.collect()
        hwm_ok = _reset_hwm()
        rss0 = _status_kb("VmRSS")

        def call():
            return fem_strain.compute_strain(ref, cur, fields=FIELDS, recovery=recovery, warn=False)

        if mem_profile and k == 0:
            res, t0, t1, samples = _profile_call(call)
            profile = _stage_peaks(res, t0, t1, samples, rss0 * 1024)
        else:
            res = call()
        if k == 0 and hwm_ok:
            rss_growth = (_status_kb("VmHWM") - rss0) * 1024
        if res.info.get("mesh_cached"):
            raise SystemExit("a repeat reused the cached mesh: not a cold run")
        row = {s: float(res.timings.get(s, 0.0)) for s in STAGES}
        row["total"] = float(res.timings["total"])
        rows.append(row)
        if k < repeats - 1:
            del res
    med = {s: float(np.median([r[s] for r in rows])) for s in rows[0]}
    ex = exact_fields(d, res.reference_positions, ("E11", "E12", "J"))
    v = res.valid
    err = {f: float(np.sqrt(np.mean((res[f][v] - ex[f][v]) ** 2))) for f in ex}
    out = {"cloud": cloud, "order": order, "n_particles": int(len(X)), "recovery": recovery, "fields": list(FIELDS),
           "repeats": repeats, "median_s": med, "all_total_s": [r["total"] for r in rows],
           "rss_growth_bytes": rss_growth,
           "rss_growth_bytes_per_particle": None if rss_growth is None else rss_growth / len(X),
           "process_peak_mb": _status_kb("VmHWM") / 1024, "rms": err, "n_flagged": int((~v).sum()),
           "n_triangles": res.info["n_triangles"], "stage_peak_mb": profile}
    del res
    _clear_mesh_cache()
    gc.collect()
    if not ovito:
        out["ovito_skipped"] = "--no-ovito"
    elif not ovito_reference.available():
        out["ovito_skipped"] = "ovito not importable"
    elif ovito_repeats <= 0:
        out["ovito_skipped"] = f"above --ovito-max ({n} particles)"
    else:
        make = ovito_reference.pipeline_factory(X, x, 2.0 * spacing)
        times = []
        ov_growth = None
        for k in range(ovito_repeats):
            pipe = make()
            gc.collect()
            hwm_ok = _reset_hwm()
            rss0 = _status_kb("VmRSS")
            t0 = time.perf_counter()
            data = pipe.compute()
            times.append(time.perf_counter() - t0)
            if k == 0 and hwm_ok:
                ov_growth = (_status_kb("VmHWM") - rss0) * 1024
            if k < ovito_repeats - 1:
                del data, pipe
        F = ovito_reference.deformation_gradient(data)
        invalid = np.asarray(data.particles["Selection"]).astype(bool)
        from fem_strain.measures import evaluate

        H = F.copy()
        H[:, 0, 0] -= 1
        H[:, 1, 1] -= 1
        ov = evaluate(H, ("E11", "E12", "J"))
        ok = ~invalid
        exo = exact_fields(d, X, ("E11", "E12", "J"))
        out["ovito"] = {"cutoff_spacings": 2.0, "repeats": ovito_repeats, "median_s": float(np.median(times)),
                        "all_s": times, "rss_growth_bytes_per_particle": None if ov_growth is None else ov_growth / len(X),
                        "rms": {f: float(np.sqrt(np.mean((ov[f][ok] - exo[f][ok]) ** 2))) for f in ov},
                        "n_invalid": int(invalid.sum())}
        out["ratio_to_ovito"] = med["total"] / out["ovito"]["median_s"]
    return out


def markdown_table(records):
    """The README table (one row per cloud and size) and the 4e6/1e6 growth lines."""
    lines = ["| cloud | order | N | " + " | ".join(STAGES) + " | **compute_strain** | peak RSS growth | OVITO | ours / OVITO "
             "| RMS E11 (ours / OVITO) | load |",
             "|---|---|---|" + "---|" * len(STAGES) + "---|---|---|---|---|---|"]
    for r in records:
        if "median_s" not in r:
            lines.append(f"| {r['cloud']} | {r.get('order', 'random')} | {r['n_particles'] / 1e6:.3g}e6 "
                         f"| failed (exit {r.get('exit_code')}) |")
            continue
        m = r["median_s"]
        ov = r.get("ovito")
        bpp = r.get("rss_growth_bytes_per_particle")
        ov_s = (f"{ov['median_s']:.2f} s" + (f" ({ov['repeats']} run)" if ov["repeats"] == 1 else "")) if ov \
            else f"not run ({r.get('ovito_skipped')})"
        lines.append(
            f"| {r['cloud']} | {r.get('order', 'random')} | {r['n_particles'] / 1e6:.3g}e6 | "
            + " | ".join(f"{m[s]:.3f}" for s in STAGES)
            + f" | **{m['total']:.2f} s** | {bpp:.0f} B/particle | {ov_s} | "
            + (f"**{r['ratio_to_ovito']:.2f}x**" if ov else "-")
            + f" | {r['rms']['E11']:.1e} / " + (f"{ov['rms']['E11']:.1e}" if ov else "-")
            + f" | {'-'.join(dict.fromkeys(str(x) for x in (r.get('load_before', ['?'])[0], r.get('load_after', ['?'])[0])))} |")
    lines += ["\n" + g for g in growth_lines(records)]
    return "\n".join(lines)


def growth_lines(records):
    """'cloud (order): 4e6 / 1e6 = ...' for each cloud and order run at both sizes."""
    out = []
    for key in dict.fromkeys((r["cloud"], r.get("order", "random")) for r in records if "median_s" in r):
        by_n = {r["n_particles"]: r["median_s"]["total"] for r in records
                if "median_s" in r and (r["cloud"], r.get("order", "random")) == key}
        small = [k for k in by_n if 0.9e6 <= k <= 1.1e6]
        big = [k for k in by_n if 3.6e6 <= k <= 4.4e6]
        if small and big:
            out.append(f"{key[0]} ({key[1]}): 4e6 / 1e6 = {by_n[big[0]] / by_n[small[0]]:.2f}x (linear: 4.0x)")
    return out


def _uptime():
    try:
        return open("/proc/loadavg").read().split()[:3]
    except OSError:
        return []


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--clouds", default="packing,lattice", help="clouds to run (default: %(default)s)")
    p.add_argument("--orders", default="random",
                   help="input orders, comma-separated: random, spatial (see above; default: %(default)s)")
    p.add_argument("--sizes", default="1e6,4e6,1e7", help="particle counts (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="cold repeats per size, median reported (default: %(default)s)")
    p.add_argument("--ovito-max", type=float, default=4e6,
                   help="run OVITO up to this many particles (default: %(default)g)")
    p.add_argument("--ovito-repeats", type=int, default=None,
                   help="OVITO repeats (default: --repeats up to 1e6 particles, 1 above)")
    p.add_argument("--recovery", default="adaptive", help="FEM recovery (default: %(default)s, the library default)")
    p.add_argument("--json", default=None, help="write the records to this JSON file")
    p.add_argument("--no-ovito", action="store_true", help="skip the OVITO comparison")
    p.add_argument("--mem-profile", action="store_true", help="also sample RSS per stage (perturbs the timing)")
    p.add_argument("--markdown", default=None, metavar="A.json[,B.json]",
                   help="only print the README table from JSON files of earlier runs, then exit")
    p.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.markdown:
        records = [r for path in a.markdown.split(",") for r in json.load(open(path))]
        print(markdown_table(records))
        return 0
    if a._child is not None:
        cloud, n, order = a._child.split(":")
        n = int(n)
        orep = 0 if n > a.ovito_max else (a.ovito_repeats if a.ovito_repeats is not None
                                          else (a.repeats if n <= 1_000_000 else 1))
        print(json.dumps(run_one(cloud, n, a.repeats, orep, not a.no_ovito, a.recovery, a.mem_profile, order)))
        return 0
    records, failures = [], []
    import fem_strain

    orders = a.orders.split(",")
    bad = [o for o in orders if o not in ORDERS]
    if bad:
        p.error(f"unknown --orders {', '.join(bad)}; valid: {', '.join(ORDERS)}")
    runs = [(n, cloud, order) for n in [int(float(s)) for s in a.sizes.split(",")]
            for cloud in a.clouds.split(",") for order in orders]
    for n, cloud, order in runs:
        cmd = [sys.executable, __file__, "--_child", f"{cloud}:{n}:{order}", "--repeats", str(a.repeats),
               "--recovery", a.recovery, "--ovito-max", str(a.ovito_max)]
        if a.ovito_repeats is not None:
            cmd += ["--ovito-repeats", str(a.ovito_repeats)]
        if a.no_ovito:
            cmd.append("--no-ovito")
        if a.mem_profile:
            cmd.append("--mem-profile")
        load0 = _uptime()
        out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
        if out.returncode:  # e.g. out of memory at 1e7: say so and go on with the other sizes
            tail = out.stderr.strip().splitlines()[-3:]
            print(f"FAILED {cloud} {order} {n} (exit {out.returncode}): " + " | ".join(tail), file=sys.stderr)
            failures.append({"cloud": cloud, "order": order, "n_particles": n, "exit_code": out.returncode,
                             "stderr_tail": tail})
            continue
        rec = json.loads(out.stdout.strip().splitlines()[-1])
        rec["load_before"], rec["load_after"] = load0, _uptime()
        records.append(rec)
        print(f"done {cloud} {order} {n}: {rec['median_s']['total']:.3f} s, load {' '.join(rec['load_after'])}",
              file=sys.stderr, flush=True)
    print(f"FEM cold ({a.recovery}, fields {','.join(FIELDS)}), median of {a.repeats} repeats, seconds per stage;"
          " 'total' = compute_strain; RSS = peak RSS growth during the first call per particle")
    hdr = (f"{'cloud':>8} {'order':>8} {'N':>9} " + " ".join(f"{s[:7]:>7}" for s in STAGES)
           + f" {'total':>7} {'B/part':>7} {'rmsE11':>9} {'ovito_s':>8} {'ovitoE11':>9} {'ratio':>6}")
    print(hdr)
    for r in records:
        m = r["median_s"]
        ov = r.get("ovito")
        bpp = r["rss_growth_bytes_per_particle"]
        print(f"{r['cloud']:>8} {r['order']:>8} {r['n_particles']:>9} " + " ".join(f"{m[s]:>7.3f}" for s in STAGES)
              + f" {m['total']:>7.3f} {bpp if bpp is not None else float('nan'):>7.0f} {r['rms']['E11']:>9.2e}"
              + (f" {ov['median_s']:>8.3f} {ov['rms']['E11']:>9.2e} {r['ratio_to_ovito']:>6.2f}" if ov
                 else f"  OVITO skipped: {r.get('ovito_skipped')}"))
        if r.get("stage_peak_mb"):
            print(f"{'':>27} peak RSS growth per stage (MB): "
                  + ", ".join(f"{k} {v:.0f}" for k, v in r["stage_peak_mb"].items()))
    for line in growth_lines(records):
        print(line)
    for f in failures:
        print(f"{f['cloud']:>8} {f['order']:>8} {f['n_particles']:>9} FAILED (exit {f['exit_code']})")
    print(f"load average after: {' '.join(_uptime())}")
    if a.json:
        with fem_strain.atomic_open(a.json, "w") as fh:
            json.dump(records + failures, fh, indent=1)
        print(f"wrote {a.json}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
