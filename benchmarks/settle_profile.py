"""Where the sandbox settling's steps go: both stages' rest measures at every check, and in the
frictional stage every ``--measure-every`` steps the dense-packing measures and the overlap criterion.

    python benchmarks/settle_profile.py [--scale S] [--seed N] [--config FILE] [--threads T]
                                        [--measure-every STEPS] [--json PATH]

It runs ``dem.scenes.sandbox.build_reference`` (the settling ``dem run sandbox`` does, with the same
configuration: defaults, then ``--config``) with its ``settle`` wrapped to record, at every check
(``settle.check_every_steps``), the kinetic energy per particle / (m g d) and the fastest disk /
sqrt(g d) against the stage's tolerances (stage "1b": the stiffening after a softer frictionless stage,
``settle.frictionless_kn``), and in stage 2 (the trimmed pack with friction) the solid
fraction and contacts per particle (``sandbox.measure_packing``) and the mean contact overlap under the
wedge (``run.overlap_stats``).  Printed: per stage the steps taken, the first check at which the KE
criterion alone was met, and the stage-2 measures over the steps; the JSON holds every check.  The
engine is bit-identical on any thread count, so the steps are those of ``dem run sandbox``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numba

from dem.scenes import run as runmod
from dem.scenes import sandbox
from dem.scenes.config import load_config
from fem_strain import atomic_path

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


def profile(cfg: dict, measure_every: int) -> tuple[list, dict]:
    """(rows, info): one row per settling check, and build_reference's info."""
    geo = sandbox.geometry(cfg)
    rows = []
    t0 = time.perf_counter()
    plain = sandbox.settle

    def recorded(sim, cfg_, label="settling", progress=None, ke_tol=None, vmax_tol=None, min_steps=0):
        # 1: the frictionless fill, "1b": its stiffening (settle.frictionless_kn), 2: the trimmed pack
        stage = 2 if "trimmed" in label else "1b" if "stiffening" in label else 1

        def cb(done, ke, vmax):
            rec = {"stage": stage, "steps": done, "ke_ratio": ke, "vmax_ratio": vmax, "particles": sim.state.n,
                   "wall_s": time.perf_counter() - t0}
            if stage == 2 and done % measure_every == 0:
                rec.update(sandbox.measure_packing(sim, geo))
                rec.update(runmod.overlap_stats(sim, geo, geo.length))
            rows.append(rec)
        return plain(sim, cfg_, label, cb, ke_tol, vmax_tol, min_steps)

    sandbox.settle = recorded
    try:
        _, info = sandbox.build_reference(cfg)
    finally:
        sandbox.settle = plain
    return rows, info


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--config", type=Path, default=None, help="TOML overrides, as dem run --config")
    ap.add_argument("--threads", type=int, default=numba.config.NUMBA_NUM_THREADS)
    ap.add_argument("--measure-every", type=int, default=10000, help="stage-2 steps between packing measures")
    ap.add_argument("--json", type=Path, default=RESULTS / "settle_profile.json")
    a = ap.parse_args(argv)
    if a.measure_every < 1 or not 1 <= a.threads <= numba.config.NUMBA_NUM_THREADS:
        raise SystemExit("--measure-every must be >= 1 and --threads within 1..NUMBA_NUM_THREADS")
    numba.set_num_threads(a.threads)
    cfg = load_config(a.config)
    cfg["scene"]["seed"] = a.seed
    cfg["scene"]["scale"] = a.scale
    rows, info = profile(cfg, a.measure_every)
    st = cfg["settle"]
    for stage, tol in ((1, st["frictionless_ke_tol"]), ("1b", st["frictionless_ke_tol"]), (2, st["ke_tol"])):
        mine = [r for r in rows if r["stage"] == stage]
        if not mine:
            continue
        ke_met = next((r["steps"] for r in mine if r["ke_ratio"] < tol), None)
        print(f"stage {stage}: {mine[-1]['steps']:,} steps, {mine[-1]['particles']:,} disks; KE criterion "
              f"(< {tol:g}) first met at step {ke_met if ke_met is None else f'{ke_met:,}'}")
    for r in rows:
        if "solid_fraction" in r:
            print(f"  stage 2 step {r['steps']:>7,}: KE {r['ke_ratio']:.2g}, vmax {r['vmax_ratio']:.2g}, solid "
                  f"fraction {r['solid_fraction']:.5f}, contacts {r['contacts_per_particle']:.3f}, overlap under "
                  f"the wedge {r['overlap_mean_over_radius_under_wedge']:.4g}")
    keep = {k: v for k, v in info.items() if isinstance(v, (int, float, bool))}
    print("settled:", json.dumps(keep))
    a.json.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(a.json) as tmp:
        Path(tmp).write_text(json.dumps({"config": str(a.config), "seed": a.seed, "scale": a.scale,
                                         "info": keep, "checks": rows}, indent=1))


if __name__ == "__main__":
    main()
