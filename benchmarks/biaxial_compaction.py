"""Cost of the biaxial sample's frictionless compaction against the contact stiffness: the servo at the
material's own stiffness (``biaxial.prep_kn = 0``, the procedure before session 9) against compaction at
``biaxial.prep_kn`` followed by the stiffening (the default), on the default 960-disk sample.

    python benchmarks/biaxial_compaction.py [--kn 2e5 1.25e6] [--confining 100] [--material sand]
                                            [--threads T] [--json PATH]

For every stiffness, confining stress and procedure it runs ``dem.scenes.biaxial.prepare_sample`` (the
compaction, then friction on and bonding, as ``dem run biaxial`` does before shearing) and prints the
steps (compaction, stiffening, friction-on), the wall time, and the sample it gives: solid fraction,
contacts per particle, the largest wall-stress error against sigma3.  One run per cell (a compaction is a
deterministic sequence of steps; only the wall time varies): report the load with the numbers.  The
procedures alternate within each (kn, sigma3) so both see the same machine.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numba

from dem.scenes import biaxial as B
from dem.scenes.config import load_config
from fem_strain import atomic_path

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


def one(kn: float, sigma3: float, material: str, prep_kn: float) -> dict:
    cfg = load_config(overrides={"materials": {material: {"kn": kn}}, "biaxial": {"prep_kn": prep_kn}})
    t0 = time.perf_counter()
    sim, info = B.prepare_sample(cfg, sigma3, material)
    wall = time.perf_counter() - t0
    st, _, sl, sr = B._stresses(sim)
    return {"kn": kn, "sigma3_pa": sigma3, "prep_kn": prep_kn, "seconds": wall,
            "stress_max_rel_error": max(abs(s - sigma3) / sigma3 for s in (st, sl, sr)),
            **{k: info[k] for k in ("particles", "compaction_kn", "compaction_steps", "stiffening_steps",
                                    "prepare_steps_friction_on", "prepare_steps", "solid_fraction",
                                    "contacts_per_particle", "dt_s")}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kn", type=float, nargs="+", default=[2e5, 1.25e6], help="contact stiffnesses (N/m)")
    ap.add_argument("--confining", type=float, nargs="+", default=[100.0], help="sigma3 (Pa)")
    ap.add_argument("--material", default="sand")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=RESULTS / "biaxial_compaction.json")
    a = ap.parse_args(argv)
    numba.set_num_threads(a.threads)
    prep_default = float(load_config()["biaxial"]["prep_kn"])
    # compile outside the timings: a tiny compaction of each variant
    tiny = load_config(overrides={"biaxial": {"width": 0.006, "height": 0.012, "hold_steps": 20}})
    B.prepare_sample(tiny, 100.0, a.material)
    rows = []
    print(f"{'kn N/m':>9} {'s3 Pa':>6} {'procedure':>22} {'compact':>9} {'stiffen':>8} {'fric on':>8} "
          f"{'steps':>9} {'s':>7} {'solid':>7} {'z':>6} {'s err':>6}")
    for kn in a.kn:
        for s3 in a.confining:
            for prep in (0.0, prep_default):
                r = one(kn, s3, a.material, prep)
                r["load_after"] = os.getloadavg()[0]
                rows.append(r)
                name = "servo at kn" if prep == 0 else f"at {prep:g}, stiffened"
                print(f"{kn:9.3g} {s3:6g} {name:>22} {r['compaction_steps']:9d} {r['stiffening_steps']:8d} "
                      f"{r['prepare_steps_friction_on']:8d} {r['prepare_steps']:9d} {r['seconds']:7.1f} "
                      f"{r['solid_fraction']:7.4f} {r['contacts_per_particle']:6.3f} "
                      f"{100 * r['stress_max_rel_error']:5.2f}%", flush=True)
    a.json.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(a.json) as tmp:
        Path(tmp).write_text(json.dumps({"utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                         "threads": a.threads, "material": a.material, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
