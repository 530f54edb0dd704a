"""Same-state rate test: continue one sandbox checkpoint at several wall speeds (and with or without
the contact dashpots) and compare the wall force over the same shortening.

    python benchmarks/rate_step.py CHECKPOINT --factor 0.5 [--no-dashpots] [--local-damping A]
                                   [--distance 0.01] [--window 0.005] [--threads 1] --json OUT.json
    python benchmarks/rate_step.py --report OUT1.json OUT2.json ...      # the table of several

Why: between seeds, or between runs from the same seed at two speeds, the thrust sequences diverge, and
a systematic rate effect of 10 % in the wall force must be told from that scatter.  Continuing the *same*
state (a run's ``checkpoint.npz``, its wall moving at the run's speed) for the same shortening at the
speed ``factor x`` the run's, the only difference between the continuations is the speed (or the
dashpots): the change of the wall force is the rate effect itself, and the time series shows how fast
it builds up.  ``--factor 0`` holds the wall still for as many steps as ``--hold-factor`` (0.5) would
take over the distance: if the force relaxes at rest, part of it is a dynamic overstress.
``--no-dashpots`` sets every material's restitution to 1 (no normal, tangential or bond dashpot) at the
start of the continuation; ``--local-damping A`` changes the Cundall local damping (the run's 0.7).

The wall force is ``Simulation.wall_force('mobile')`` (the elastic force of the grains on the wall,
N per metre, as ``metrics.json``), sampled every ``--sample-every`` steps (200); the JSON has the series (shortening from
the checkpoint, full-size-equivalent m; force), the mean over the last ``--window`` and over the
whole continuation, the kinetic energy per particle at the end, and the surface slope at the end
(``dem.analysis.fit_surface_slope``, as ``metrics.json``).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHUNK = 200


def report(paths) -> int:
    """Markdown table of rate_step records: one row per continuation."""
    print("| continuation | speed factor | dashpots | local damping | steps | wall force, last window "
          "(N/m) | std | whole continuation | slope at the end (deg) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for p in paths:
        d = json.loads(Path(p).read_text())
        print(f"| {Path(p).stem} | {d['factor']:g} | {'no' if d['no_dashpots'] else 'yes'} | "
              f"{d.get('local_damping', 0.7):g} | {d['steps']:,} | {d['wall_force_final_window_mean_N_per_m']:.2f} | "
              f"{d['wall_force_final_window_std_N_per_m']:.2f} | {d['wall_force_mean_N_per_m']:.2f} | "
              f"{d['surface_slope_deg_end']:.2f} |")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", type=Path, nargs="+", metavar="CHECKPOINT",
                    help="one checkpoint.npz; with --report: the JSON files of earlier invocations")
    ap.add_argument("--report", action="store_true", help="print the table of the JSON files given")
    ap.add_argument("--factor", type=float, help="wall speed / the run's (0: hold the wall)")
    ap.add_argument("--hold-factor", type=float, default=0.5,
                    help="--factor 0 runs the steps this speed factor needs for --distance (default 0.5)")
    ap.add_argument("--no-dashpots", action="store_true", help="restitution 1 for every material")
    ap.add_argument("--local-damping", type=float, default=None,
                    help="Cundall local damping of the continuation (default: the run's, 0.7)")
    ap.add_argument("--distance", type=float, default=0.01, help="full-size-equivalent shortening (m)")
    ap.add_argument("--window", type=float, default=0.005, help="full-size m of the final mean (default 5 mm)")
    ap.add_argument("--sample-every", type=int, default=CHUNK, help=f"steps between samples ({CHUNK})")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, help="write the record here (atomically)")
    a = ap.parse_args(argv)
    if a.report:
        return report(a.inputs)
    if len(a.inputs) != 1 or a.factor is None or a.json is None:
        ap.error("one CHECKPOINT, --factor and --json (or --report JSON...)")
    a.checkpoint = a.inputs[0]
    if a.factor < 0 or a.hold_factor <= 0 or a.distance <= 0 or a.window <= 0:
        ap.error("--factor >= 0, --hold-factor, --distance and --window > 0")
    os.environ.setdefault("NUMBA_NUM_THREADS", str(a.threads))
    import numpy as np
    import numba

    from dem import analysis
    from dem.checkpoint import load_checkpoint
    from dem.simulation import Simulation
    from fem_strain import atomic_path
    numba.set_num_threads(a.threads)

    sim_state, run = load_checkpoint(a.checkpoint)
    sim = Simulation.from_state_dict(sim_state)
    scale = float(run["summary"]["scale"])
    v_run = float(run["wall_speed"])
    moving = a.factor if a.factor > 0 else a.hold_factor
    steps = int(round(a.distance * scale / (v_run * moving * sim.dt)))
    win = int(round(a.window * scale / (v_run * moving * sim.dt)))
    sim.set_wall_velocity("mobile", (-v_run * a.factor, 0.0))
    if a.no_dashpots:
        sim.set_materials(sim.materials.with_restitution(1.0))
    if a.local_damping is not None:
        sim.set_local_damping(a.local_damping)
    x0 = float(sim.walls.p0[sim.walls.index("mobile"), 0])
    series_s, series_f = [], []
    t0 = time.perf_counter()
    done = 0
    while done < steps:
        n = min(a.sample_every, steps - done)
        sim.run(n)
        done += n
        series_s.append(done)
        series_f.append(float(sim.wall_force("mobile")[0]))
    wall = time.perf_counter() - t0
    f = np.array(series_f)
    s = np.array(series_s)
    last = s > steps - win
    st = sim.state
    wall_x = float(sim.walls.p0[sim.walls.index("mobile"), 0])
    layer_top = run["summary"].get("stack_top_measured_m")
    fit = analysis.fit_surface_slope(st.pos, st.radius, wall_x, layer_top)
    ke = 0.5 * float(np.sum(st.mass * np.sum(st.vel ** 2, axis=1)) + np.sum(st.inertia * st.omega ** 2))
    rec = {"checkpoint": str(a.checkpoint), "factor": a.factor, "no_dashpots": a.no_dashpots,
           "local_damping": sim.local_damping,
           "wall_speed_m_per_s": v_run * a.factor, "steps": steps, "start_step": int(run["step0"]),
           "checkpoint_step": int(sim.step) - steps,
           "start_shortening_full_size_m": (run["geometry"]["length"] - x0) / scale,
           "wall_force_final_window_mean_N_per_m": float(f[last].mean()),
           "wall_force_final_window_std_N_per_m": float(f[last].std()),
           "wall_force_mean_N_per_m": float(f.mean()),
           "wall_force_first_N_per_m": float(f[0]), "wall_force_last_N_per_m": float(f[-1]),
           "surface_slope_deg_end": float(fit.slope_deg),
           "kinetic_energy_per_particle_J_end": ke / st.n, "wall_seconds": wall,
           "series_shortening_full_size_m": (s * v_run * moving * sim.dt / scale).tolist() if a.factor > 0
           else None, "series_steps": s.tolist(), "series_wall_force_N_per_m": f.tolist()}
    with atomic_path(a.json) as tmp:
        Path(tmp).write_text(json.dumps(rec, indent=1))
    print(f"{a.checkpoint}: factor {a.factor:g}{' no dashpots' if a.no_dashpots else ''}, local damping "
          f"{sim.local_damping:g}, {steps} steps: "
          f"wall force mean over the last {a.window * 1000:g} mm {rec['wall_force_final_window_mean_N_per_m']:.2f} "
          f"N/m (first {f[0]:.2f}, whole {f.mean():.2f}), slope {rec['surface_slope_deg_end']:.2f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
