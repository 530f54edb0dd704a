"""Cost of the full-size sandbox run from a short timed segment of a real run: one and two threads,
at the run's own contact stiffness and at the stiffness of the overlap criterion, extrapolated to 10 cm.

    python benchmarks/sandbox_segment_speed.py CHECKPOINT [--steps N] [--relax N] [--warmup N]
                                               [--kn KN ...] [--threads T ...] [--repeats R] [--json PATH]
                                               [--baseline-tree DIR [--rounds K]] [--no-rebond]

CHECKPOINT is a ``checkpoint.npz`` of ``dem run sandbox`` (copy it out of a live run first: it is
rewritten there).  For each stiffness the engine state is rebuilt from the checkpoint (the run's own
configuration: materials, walls, bonds, wall speed, damping, neighbour lists), then:

* at the run's own stiffness, ``--warmup`` steps untimed, then ``--steps`` timed: the run itself,
  continued (bit for bit the steps the run takes next);
* at another stiffness KN (default: the run's ``kn_for_overlap_criterion``, the sand stiffness whose
  mean overlap under the wedge is 1e-3 of a radius), every particle material's ``kn`` (and the bond
  stiffness that follows it) is multiplied by ``KN / kn_sand``, the time step by ``sqrt(kn_sand / KN)``
  (``dt = dt_safety sqrt(m_min / k_max)`` as the run chooses it) and the runaway threshold by its
  inverse; the wall keeps its speed in m/s.  The pack, settled at the softer contacts, is first relaxed
  for ``--relax`` untimed steps (its overlaps shrink by the stiffness ratio, which stretches and breaks
  nearly every bond), then **re-bonded**: every bond intact in the checkpoint is made intact again at
  its current length (no force, as bonding does), so the stiff pack carries the checkpoint's bonds and
  the timing counts their cost (``--no-rebond``: time the pack as relaxed, bonds mostly broken).

Every repeat starts again from the same state, at each thread count.  Reported: median seconds per step
and particle-steps per second (wall clock; process CPU time for one thread), the 2-thread speed-up, the
shortening steps to 10 cm at that stiffness (the run's plan scaled to 10 cm, x dt_run / dt) and their **extrapolated** wall
time, i.e. steps x median seconds per step: the cost per step changes little along a run (the contact
count is nearly constant) but it is an extrapolation from one point of it, not a measured full run.
Settling is not timed here (it is about 85,000 steps at kn 2e5, more at the stiffer contacts).

``--baseline-tree DIR`` times another checkout of the project (e.g. ``main`` before a change) on the
very same prepared states in the same invocation: the states are prepared once (by this tree), then
each of ``--rounds`` rounds times the baseline's engine and this one in fresh processes, alternating,
and the table gives both and their ratio (medians over rounds x repeats).

Run it under ``/work/wt/_notes/bench`` (or on a quiet machine) after one untimed run has compiled the
kernels; the load average is printed and recorded.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# a --baseline-tree worker imports the engine of that tree (set by the parent), everyone else this one
ENGINE_TREE = Path(os.environ.get("SEGMENT_SPEED_TREE", ROOT)).resolve()
sys.path.insert(0, str(ENGINE_TREE))

import numba  # noqa: E402
import numpy as np  # noqa: E402

from dem.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from dem.simulation import Simulation  # noqa: E402
from fem_strain import atomic_path  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def stiffened(state: dict, factor: float) -> dict:
    """A copy of a Simulation state dict with every finite particle-material kn x factor.

    dt and the runaway threshold follow (dt ~ 1 / sqrt(k)); rigid (infinite) wall stiffness stays.
    """
    d = dict(state)
    mats = json.loads(str(d["materials"]))
    for m in mats:
        if math.isfinite(float(m["kn"])):
            m["kn"] = float(m["kn"]) * factor
            if m.get("bond_kn") is not None:
                m["bond_kn"] = float(m["bond_kn"]) * factor
    d["materials"] = json.dumps(mats)
    d["dt"] = float(d["dt"]) / math.sqrt(factor)
    d["max_speed"] = float(d["max_speed"]) * math.sqrt(factor)
    return d


def sand_kn(state: dict) -> float:
    for m in json.loads(str(state["materials"])):
        if m["name"] == "sand":
            return float(m["kn"])
    raise SystemExit("no material 'sand' in the checkpoint: not a sandbox run")


def rebonded(sim: Simulation, intact_pairs: set) -> int:
    """Make every bond whose particle-id pair is in ``intact_pairs`` intact again at its current
    length (zero force, shear displacement 0, as ``make_bonds`` forms a bond); returns how many were
    broken and are restored.  Used after stiffening, which breaks nearly all bonds."""
    b = sim.bonds
    if b is None:
        return 0
    ids = sim.state.ids
    pos = sim.state.pos
    restore = np.array([not b.intact[k] and (int(ids[b.bi[k]]), int(ids[b.bj[k]])) in intact_pairs
                        for k in range(len(b))], dtype=bool)
    d = np.hypot(*(pos[b.bj] - pos[b.bi]).T)
    b.d0[restore] = d[restore]
    b.xi[restore] = 0.0
    b.intact[restore] = True
    b.break_step[restore] = -1
    b.break_mode[restore] = 0
    b.break_x[restore] = np.nan
    b.break_y[restore] = np.nan
    sim._sort_bonds()      # the kernels' range: intact bonds first (Simulation's own invariant)
    sim._alloc_scratch()
    return int(restore.sum())


def intact_bond_pairs(state: dict) -> set:
    """Particle-id pairs (i < j by row) of the bonds intact in a Simulation state dict."""
    if "bonds/bi" not in state:
        return set()
    ids = np.asarray(state["state/ids"])
    bi, bj, ok = (np.asarray(state[k]) for k in ("bonds/bi", "bonds/bj", "bonds/intact"))
    return {(int(ids[i]), int(ids[j])) for i, j in zip(bi[ok], bj[ok])}


def time_segment(state: dict, threads: int, warmup: int, steps: int) -> tuple[float, float, float]:
    """(wall seconds, process CPU seconds, contacts per particle) of ``steps`` steps after ``warmup``."""
    numba.set_num_threads(threads)
    sim = Simulation.from_state_dict(state)
    sim.run(warmup)
    c0, t0 = time.process_time(), time.perf_counter()
    sim.run(steps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return wall, cpu, sim.contacts_per_particle()


def profile_segment(state: dict, threads: int, warmup: int, steps: int, calls: int) -> dict:
    """Where a step's time goes: a real segment with the rebuilds (and near-wall refreshes) timed,
    then each phase of the step (contact forces; update: gather, walls, integration) alone for
    ``calls`` steps of the run's own step-loop variant in one compiled call, and ``calls // 10``
    rebuilds.  Seconds per step (per call for the rebuild)."""
    from dem import integrate
    numba.set_num_threads(threads)
    sim = Simulation.from_state_dict(state)
    sim.run(warmup)
    spent = {"rebuild": 0.0, "near_walls": 0.0, "advance": 0.0}
    entries = [0]
    for name, attr in (("rebuild", "_rebuild"), ("near_walls", "_refresh_near_walls"), ("advance", "_advance")):
        fn = getattr(sim, attr)

        def timed(*args, fn=fn, name=name):
            t = time.perf_counter()
            r = fn(*args)
            spent[name] += time.perf_counter() - t
            if name == "advance":
                entries[0] += 1
            return r
        setattr(sim, attr, timed)
    r0 = sim.kernel_calls["rebuild"]
    t0 = time.perf_counter()
    sim.run(steps)
    total = time.perf_counter() - t0
    rebuilds = sim.kernel_calls["rebuild"] - r0
    groups = sim._kernel_groups()
    s = groups[-1]
    par = s.parallel
    out = {"threads": threads, "parallel": bool(par), "rolling": bool(s.rolling), "softening": bool(s.softening),
           "bonds": len(sim.bonds or ()), "bonds_intact": sim.bonds.n_intact if sim.bonds is not None else 0,
           "pairs_listed": int(groups[1].pj.shape[0]),
           "segment_steps": steps, "segment_s": total, "segment_s_per_step": total / steps,
           "rebuilds": rebuilds, "rebuild_s": spent["rebuild"], "near_walls_s": spent["near_walls"],
           "compiled_loop_entries": entries[0],
           "steps_per_rebuild": steps / max(rebuilds, 1)}
    # each phase of the step alone: the run's own step loop (integrate.step_loop, the variant the run
    # uses) with the other phase switched off, ``calls`` steps in one compiled call (no Python
    # dispatch between them); the update phase alone moves the particles under frozen forces and
    # may stop early (a particle past half the skin): seconds per step actually done
    for name, phase in (("forces", dict(update=False)), ("update", dict(forces=False))):
        loop = integrate.step_loop(s.rolling, s.softening, par, **phase)
        loop(1, sim.step, sim.time, 0.0, *groups)
        t1 = time.perf_counter()
        done = loop(calls, sim.step, sim.time, 0.0, *groups)[0]
        out[f"{name}_s"] = (time.perf_counter() - t1) / done
    t1 = time.perf_counter()
    for _ in range(max(1, calls // 10)):
        sim._rebuild()
    out["rebuild_call_s"] = (time.perf_counter() - t1) / max(1, calls // 10)
    return out


def steps_to_10cm(run: dict) -> float:
    """Shortening steps of the run's plan scaled to 10 cm (full-size equivalent): a run may stop
    earlier (``--shortening``)."""
    total = float(run.get("summary", {}).get("shortening_total_m") or 0.10)
    return run["plan"][-1] * 0.10 / total


def prepared_states(state: dict, run: dict, kns: list, relax: int, threads: int, rebond: bool) -> list:
    """[(kn, state dict, steps to 10 cm, bonds restored)]: the checkpoint itself at its own stiffness,
    and for every other kn the stiffened pack relaxed (and re-bonded) as the module docstring says."""
    kn0 = sand_kn(state)
    steps_10cm = steps_to_10cm(run)
    out = []
    for kn in [kn0] + [k for k in kns if k != kn0]:
        st, restored = state, 0
        if kn != kn0:
            st = stiffened(state, kn / kn0)
            if relax or rebond:
                numba.set_num_threads(threads)
                sim = Simulation.from_state_dict(st)
                sim.run(relax)
                if rebond:
                    restored = rebonded(sim, intact_bond_pairs(state))
                st = sim.state_dict()
        out.append((kn, st, steps_10cm * float(state["dt"]) / float(st["dt"]), restored))
    return out


def _row(kn, st, steps_10cm, restored, threads, steps, repeats, n, reps, tree):
    wall = statistics.median(r[0] for r in reps)
    cpu = statistics.median(r[1] for r in reps)
    b_intact = int(np.asarray(st["bonds/intact"]).sum()) if "bonds/intact" in st else 0
    return {"kn": kn, "dt_s": float(st["dt"]), "threads": threads, "steps": steps, "repeats": repeats,
            "tree": str(tree), "bonds_intact_at_start": b_intact, "bonds_restored": restored,
            "seconds_per_step": wall / steps, "particle_steps_per_s": n * steps / wall,
            "cpu_particle_steps_per_s": n * steps / cpu, "cpu_per_wall": cpu / wall,
            "contacts_per_particle": reps[-1][2], "walls_s": [r[0] for r in reps], "steps_to_10cm": steps_10cm,
            "extrapolated_shortening_s": steps_10cm * wall / steps, "load_average": os.getloadavg()[0]}


def _worker(a) -> None:
    """--worker: time one prepared state with this process's engine; one JSON line per thread count."""
    import dem
    if not Path(dem.__file__).resolve().is_relative_to(ENGINE_TREE):
        raise SystemExit(f"worker imported {dem.__file__}, not the engine of {ENGINE_TREE}")
    st, meta = load_checkpoint(a.worker)
    n = int(st["state/pos"].shape[0])
    for t in a.threads:
        reps = [time_segment(st, t, a.warmup, a.steps) for _ in range(a.repeats)]
        row = _row(meta["kn"], st, meta["steps_10cm"], meta["restored"], t, a.steps, a.repeats, n, reps,
                   ENGINE_TREE)
        print("ROW " + json.dumps(row), flush=True)


def _print_row(r, label=""):
    print(f"{label}kn {r['kn']:9.3g}  dt {r['dt_s']:.3g} s  {r['threads']} thread(s): "
          f"{1e3 * r['seconds_per_step']:.3f} ms/step, {r['particle_steps_per_s'] / 1e6:.2f} M particle-steps/s "
          f"(CPU/wall {r['cpu_per_wall']:.2f}), contacts/particle {r['contacts_per_particle']:.2f}, "
          f"{r['bonds_intact_at_start']} bonds intact; {r['steps_to_10cm']:,.0f} steps to 10 cm -> "
          f"{r['extrapolated_shortening_s'] / 60:.1f} min (extrapolated); load {r['load_average']:.2f}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path, nargs="?", help="checkpoint.npz of a dem run sandbox")
    ap.add_argument("--steps", type=int, default=3000, help="timed steps per repeat")
    ap.add_argument("--warmup", type=int, default=200, help="untimed steps before each timed segment")
    ap.add_argument("--relax", type=int, default=3000,
                    help="untimed steps at a changed stiffness before the repeats (the pack re-equilibrates)")
    ap.add_argument("--no-rebond", action="store_true",
                    help="do not restore the checkpoint's intact bonds after stiffening and relaxing")
    ap.add_argument("--kn", type=float, nargs="*", default=None,
                    help="sand stiffnesses (N/m) besides the run's own; default: the run's kn_for_overlap_criterion")
    ap.add_argument("--only-kn", action="store_true", help="time only the --kn stiffnesses, not the run's own")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=RESULTS / "sandbox_segment_speed.json")
    ap.add_argument("--profile", type=int, default=0, metavar="CALLS",
                    help="instead of the timing: where a step's time goes (rebuilds within a --steps segment, "
                         "then each kernel called CALLS times), at the run's stiffness and every --kn")
    ap.add_argument("--baseline-tree", type=Path, default=None, metavar="DIR",
                    help="also time the engine of this checkout on the same states, alternating with this one")
    ap.add_argument("--rounds", type=int, default=2, help="with --baseline-tree: alternations (fresh processes)")
    ap.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.steps < 1 or a.repeats < 1 or a.warmup < 0 or a.relax < 0 or a.rounds < 1:
        raise SystemExit("--steps, --repeats and --rounds must be >= 1, --warmup and --relax >= 0")
    if max(a.threads) > numba.config.NUMBA_NUM_THREADS:
        raise SystemExit(f"--threads {max(a.threads)} above NUMBA_NUM_THREADS={numba.config.NUMBA_NUM_THREADS}")
    if a.worker is not None:
        return _worker(a)
    if a.checkpoint is None:
        raise SystemExit("CHECKPOINT is required")
    if a.baseline_tree is not None and not (a.baseline_tree / "dem" / "simulation.py").is_file():
        raise SystemExit(f"--baseline-tree {a.baseline_tree}: no dem/simulation.py there")
    state, run = load_checkpoint(a.checkpoint)
    kn0 = sand_kn(state)
    done = int(state["step"]) - int(run["step0"])
    extra = a.kn if a.kn is not None else [float(run["summary"]["kn_for_overlap_criterion"])]
    n = int(state["state/pos"].shape[0])
    load0 = os.getloadavg()
    print(f"{a.checkpoint}: {n} disks, shortening step {done} ({steps_to_10cm(run):,.0f} to 10 cm at kn {kn0:.3g}), "
          f"load average {load0[0]:.2f}, {time.strftime('%H:%M:%S', time.gmtime())} UTC", flush=True)
    states = prepared_states(state, run, extra, a.relax, max(a.threads), not a.no_rebond)
    if a.only_kn:
        states = [s for s in states if s[0] != kn0 or kn0 in extra]
    for kn, st, _, restored in states:
        if kn != kn0:
            print(f"kn {kn:.3g}: relaxed {a.relax} steps, {restored} bonds restored, "
                  f"{int(np.asarray(st['bonds/intact']).sum()) if 'bonds/intact' in st else 0} intact", flush=True)
    rows = []
    if a.profile:
        for kn, st, _, _ in states:
            for t in a.threads:
                row = dict(profile_segment(st, t, a.warmup, a.steps, a.profile), kn=kn,
                           load_average=os.getloadavg()[0])
                rows.append(row)
                print(f"kn {kn:9.3g}  {t} thread(s): segment {1e3 * row['segment_s_per_step']:.3f} ms/step, "
                      f"{row['rebuilds']} rebuilds ({row['steps_per_rebuild']:.0f} steps each, "
                      f"{1e3 * row['rebuild_s'] / a.steps:.3f} ms/step), near-wall refreshes "
                      f"{1e3 * row['near_walls_s'] / a.steps:.3f} ms/step, {row['compiled_loop_entries']} entries "
                      f"into the compiled loop; per call: "
                      + ", ".join(f"{k[:-2]} {1e3 * row[k]:.3f} ms" for k in ("forces_s", "update_s",
                                                                              "rebuild_call_s") if k in row)
                      + f"; {row['pairs_listed']} listed pairs, {row['bonds_intact']}/{row['bonds']} bonds intact;"
                      f" load {row['load_average']:.2f}", flush=True)
    elif a.baseline_tree is None:
        for kn, st, steps_10cm, restored in states:
            for t in a.threads:
                reps = [time_segment(st, t, a.warmup, a.steps) for _ in range(a.repeats)]
                row = _row(kn, st, steps_10cm, restored, t, a.steps, a.repeats, n, reps, ENGINE_TREE)
                rows.append(row)
                _print_row(row)
    else:
        trees = [a.baseline_tree.resolve(), ENGINE_TREE]
        with tempfile.TemporaryDirectory() as tmp:
            paths = []
            for q, (kn, st, steps_10cm, restored) in enumerate(states):
                paths.append(Path(tmp) / f"state{q}.npz")
                save_checkpoint(paths[-1], st, {"kn": kn, "steps_10cm": steps_10cm, "restored": restored})
            for rnd in range(a.rounds):
                for path in paths:
                    for tree in trees:
                        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(path),
                               "--steps", str(a.steps), "--warmup", str(a.warmup), "--repeats", str(a.repeats),
                               "--threads", *map(str, a.threads)]
                        out = subprocess.run(cmd, env=dict(os.environ, SEGMENT_SPEED_TREE=str(tree)),
                                             capture_output=True, text=True)
                        if out.returncode:
                            raise SystemExit(f"worker on {tree} failed:\n{out.stderr[-3000:]}")
                        for line in out.stdout.splitlines():
                            if line.startswith("ROW "):
                                row = dict(json.loads(line[4:]), round=rnd)
                                rows.append(row)
                                _print_row(row, f"round {rnd} {'baseline' if tree == trees[0] else 'this    '} ")
        print("medians over rounds x repeats (ms/step): kn, threads, baseline, this tree, baseline/this")
        for kn in sorted({r["kn"] for r in rows}):
            for t in a.threads:
                med = [statistics.median(x for r in rows if r["kn"] == kn and r["threads"] == t
                                         and r["tree"] == str(tree) for x in r["walls_s"]) / a.steps
                       for tree in trees]
                print(f"  kn {kn:.3g}  {t} thread(s): {1e3 * med[0]:.3f}  {1e3 * med[1]:.3f}  {med[0] / med[1]:.3f}x")
    if not a.profile:
        for tree in sorted({r["tree"] for r in rows}):
            for kn in sorted({r["kn"] for r in rows}):
                by_t = {}
                for r in rows:
                    if r["kn"] == kn and r["tree"] == tree:
                        by_t.setdefault(r["threads"], []).append(r["seconds_per_step"])
                if 1 in by_t and 2 in by_t:
                    print(f"{tree}: kn {kn:.3g}: 2 threads "
                          f"{statistics.median(by_t[1]) / statistics.median(by_t[2]):.2f}x one thread")
    a.json.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(a.json) as tmp:
        Path(tmp).write_text(json.dumps({"checkpoint": str(a.checkpoint), "particles": n, "shortening_step": done,
                                         "plan_steps_10cm_run_kn": steps_to_10cm(run), "kn_run": kn0,
                                         "baseline_tree": str(a.baseline_tree) if a.baseline_tree else None,
                                         "utc_end": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                         "load_average_start": load0, "load_average_end": os.getloadavg(),
                                         "rows": rows}, indent=2))
    return rows


if __name__ == "__main__":
    main()
