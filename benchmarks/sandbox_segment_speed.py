"""Cost of the full-size sandbox run from a short timed segment of a real run: one and two threads,
at the run's own contact stiffness and at the stiffness of the overlap criterion, extrapolated to 10 cm.

    python benchmarks/sandbox_segment_speed.py CHECKPOINT [--steps N] [--relax N] [--warmup N]
                                               [--kn KN ...] [--threads T ...] [--repeats R] [--json PATH]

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
  for ``--relax`` untimed steps (its overlaps shrink by the stiffness ratio), then warmed up and timed.

Every repeat starts again from the same state, at each thread count.  Reported: median seconds per step
and particle-steps per second (wall clock; process CPU time for one thread), the 2-thread speed-up, the
shortening steps to 10 cm at that stiffness (``plan[-1] x dt_run / dt``) and their **extrapolated** wall
time, i.e. steps x median seconds per step: the cost per step changes little along a run (the contact
count is nearly constant) but it is an extrapolation from one point of it, not a measured full run.
Settling is not timed here (it is about 85,000 steps at kn 2e5, more at the stiffer contacts).
Run it under ``/work/wt/_notes/bench`` (or on a quiet machine) after one untimed run has compiled the
kernels; the load average is printed and recorded.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numba  # noqa: E402

from dem.checkpoint import load_checkpoint  # noqa: E402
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
    then each compiled kernel of the step called ``calls`` times on its own (same arrays, same
    kernel variant as the run uses).  Seconds per call; a Python-level call adds a few microseconds
    of dispatch, measured on the cheapest kernel-sized call (``dispatch_s``)."""
    from dem import forces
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
    p, c, t, b, w, s = sim._kernel_groups()
    par = s.parallel
    if s.softening:
        raise SystemExit("--profile: slip softening is not profiled")

    def pair():
        if s.rolling:
            k = forces.pair_forces_rolling if par else forces.pair_forces_rolling_serial
            k(p.pos, p.vel, p.omega, p.radius, p.mass, p.material, t.nmat, c.start, c.pj,
              t.kn, t.ks, t.mu, c.cn, c.cs, c.reff, t.mur, s.dt, c.xi, c.theta, c.fx, c.fy, c.ti, c.tj)
        else:
            k = forces.pair_forces if par else forces.pair_forces_serial
            k(p.pos, p.vel, p.omega, p.radius, p.mass, p.material, t.nmat, c.start, c.pj,
              t.kn, t.ks, t.mu, c.cn, c.cs, s.dt, c.xi, c.fx, c.fy, c.ti, c.tj)

    def bond():
        k = forces.bond_forces if par else forces.bond_forces_serial
        k(p.pos, p.vel, p.omega, p.radius, p.mass, p.material, t.nmat, b.start, b.bj,
          b.d0, b.xi, b.intact, b.kn, b.ks, b.sn, b.ss, t.beta, s.dt, sim.step,
          b.fx, b.fy, b.ti, b.tj, b.break_step, b.break_mode, b.break_x, b.break_y)

    def update():
        k = integrate.update if par else integrate.update_serial
        k(p.pos, p.vel, p.omega, p.radius, p.mass, p.inv_mass, p.inv_inertia, p.material, t.nmat,
          c.start, c.rev_start, c.rev_k, c.fx, c.fy, c.ti, c.tj,
          s.has_bonds, b.start, b.rev_start, b.rev_k, b.fx, b.fy, b.ti, b.tj,
          s.has_walls, c.near, w.p0, w.p1, w.vel, w.kn, w.ks, w.mu, w.beta, w.mur,
          w.xi, w.theta, s.rolling, s.gx, s.gy, s.alpha, s.dt, c.pos_ref, s.vlim2, s.chunk, c.maxd2, c.bad)

    kernels = {"pair": pair, "update": update}
    if s.has_bonds:
        kernels["bond"] = bond
    out = {"threads": threads, "parallel": bool(par), "rolling": bool(s.rolling), "bonds": len(sim.bonds or ()),
           "bonds_intact": sim.bonds.n_intact if sim.bonds is not None else 0, "pairs_listed": int(c.pj.shape[0]),
           "segment_steps": steps, "segment_s": total, "segment_s_per_step": total / steps,
           "rebuilds": rebuilds, "rebuild_s": spent["rebuild"], "near_walls_s": spent["near_walls"],
           "compiled_loop_entries": entries[0],
           "steps_per_rebuild": steps / max(rebuilds, 1)}
    for name, fn in kernels.items():
        fn()
        t1 = time.perf_counter()
        for _ in range(calls):
            fn()
        out[f"{name}_s"] = (time.perf_counter() - t1) / calls
    t1 = time.perf_counter()
    for _ in range(max(1, calls // 10)):
        sim._rebuild()
    out["rebuild_call_s"] = (time.perf_counter() - t1) / max(1, calls // 10)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path, help="checkpoint.npz of a dem run sandbox")
    ap.add_argument("--steps", type=int, default=3000, help="timed steps per repeat")
    ap.add_argument("--warmup", type=int, default=200, help="untimed steps before each timed segment")
    ap.add_argument("--relax", type=int, default=3000,
                    help="untimed steps at a changed stiffness before the repeats (the pack re-equilibrates)")
    ap.add_argument("--kn", type=float, nargs="*", default=None,
                    help="sand stiffnesses (N/m) besides the run's own; default: the run's kn_for_overlap_criterion")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=RESULTS / "sandbox_segment_speed.json")
    ap.add_argument("--profile", type=int, default=0, metavar="CALLS",
                    help="instead of the timing: where a step's time goes (rebuilds within a --steps segment, "
                         "then each kernel called CALLS times), at the run's stiffness and every --kn")
    a = ap.parse_args(argv)
    if a.steps < 1 or a.repeats < 1 or a.warmup < 0 or a.relax < 0:
        raise SystemExit("--steps and --repeats must be >= 1, --warmup and --relax >= 0")
    if max(a.threads) > numba.config.NUMBA_NUM_THREADS:
        raise SystemExit(f"--threads {max(a.threads)} above NUMBA_NUM_THREADS={numba.config.NUMBA_NUM_THREADS}")
    state, run = load_checkpoint(a.checkpoint)
    kn0 = sand_kn(state)
    plan = run["plan"]
    done = int(state["step"]) - int(run["step0"])
    extra = a.kn if a.kn is not None else [float(run["summary"]["kn_for_overlap_criterion"])]
    n = int(state["state/pos"].shape[0])
    load0 = os.getloadavg()
    print(f"{a.checkpoint}: {n} disks, shortening step {done} of {plan[-1]} (10 cm at kn {kn0:.3g}), "
          f"load average {load0[0]:.2f}", flush=True)
    rows = []
    for kn in [kn0] + [k for k in extra if k != kn0]:
        st = state if kn == kn0 else stiffened(state, kn / kn0)
        if kn != kn0 and a.relax:
            numba.set_num_threads(max(a.threads))
            sim = Simulation.from_state_dict(st)
            sim.run(a.relax)
            st = sim.state_dict()
        steps_10cm = plan[-1] * float(state["dt"]) / float(st["dt"])
        if a.profile:
            for t in a.threads:
                row = dict(profile_segment(st, t, a.warmup, a.steps, a.profile), kn=kn,
                           load_average=os.getloadavg()[0])
                rows.append(row)
                print(f"kn {kn:9.3g}  {t} thread(s): segment {1e3 * row['segment_s_per_step']:.3f} ms/step, "
                      f"{row['rebuilds']} rebuilds ({row['steps_per_rebuild']:.0f} steps each, "
                      f"{1e3 * row['rebuild_s'] / a.steps:.3f} ms/step), near-wall refreshes "
                      f"{1e3 * row['near_walls_s'] / a.steps:.3f} ms/step, {row['compiled_loop_entries']} entries "
                      f"into the compiled loop; per call: "
                      + ", ".join(f"{k[:-2]} {1e3 * row[k]:.3f} ms" for k in ("pair_s", "bond_s", "update_s",
                                                                              "rebuild_call_s") if k in row)
                      + f"; {row['pairs_listed']} listed pairs, {row['bonds_intact']}/{row['bonds']} bonds intact;"
                      f" load {row['load_average']:.2f}", flush=True)
            continue
        for t in a.threads:
            reps = [time_segment(st, t, a.warmup, a.steps) for _ in range(a.repeats)]
            wall = statistics.median(r[0] for r in reps)
            cpu = statistics.median(r[1] for r in reps)
            row = {"kn": kn, "dt_s": float(st["dt"]), "threads": t, "steps": a.steps, "repeats": a.repeats,
                   "seconds_per_step": wall / a.steps, "particle_steps_per_s": n * a.steps / wall,
                   "cpu_particle_steps_per_s": n * a.steps / cpu, "contacts_per_particle": reps[-1][2],
                   "walls_s": [r[0] for r in reps], "steps_to_10cm": steps_10cm,
                   "extrapolated_shortening_s": steps_10cm * wall / a.steps, "load_average": os.getloadavg()[0]}
            rows.append(row)
            print(f"kn {kn:9.3g}  dt {row['dt_s']:.3g} s  {t} thread(s): {1e3 * row['seconds_per_step']:.3f} ms/step, "
                  f"{row['particle_steps_per_s'] / 1e6:.2f} M particle-steps/s (CPU {row['cpu_particle_steps_per_s'] / 1e6:.2f} M), "
                  f"contacts/particle {row['contacts_per_particle']:.2f}; {steps_10cm:,.0f} steps to 10 cm -> "
                  f"{row['extrapolated_shortening_s'] / 60:.1f} min (extrapolated); load {row['load_average']:.2f}",
                  flush=True)
    for kn in sorted({r["kn"] for r in rows}):
        by_t = {r["threads"]: r for r in rows if r["kn"] == kn}
        if 1 in by_t and 2 in by_t and not a.profile:
            by_t[2]["speedup_vs_1_thread"] = by_t[1]["seconds_per_step"] / by_t[2]["seconds_per_step"]
            print(f"kn {kn:.3g}: 2 threads {by_t[2]['speedup_vs_1_thread']:.2f}x one thread")
    a.json.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(a.json) as tmp:
        Path(tmp).write_text(json.dumps({"checkpoint": str(a.checkpoint), "particles": n, "shortening_step": done,
                                         "plan_steps_10cm_run_kn": plan[-1], "kn_run": kn0,
                                         "load_average_start": load0, "load_average_end": os.getloadavg(),
                                         "rows": rows}, indent=2))
    return rows


if __name__ == "__main__":
    main()
