"""The base and wall friction a sandbox run actually mobilises, read off its checkpoint and dumps.

The issue's target is a base and wall friction of 19 deg; the wall material has the contact friction
tan(19 deg) = 0.344 (``[materials.wall]``).  On a flat rigid wall every contact's tangential force is at most
mu times its normal force, so the macroscopic ratio sum |Ft| / sum Fn over a stretch of wall is at most 0.344:
it reaches it only where every contact slides.  This script measures, without running the engine:

1. per run folder's ``checkpoint.npz`` (the state at its last step): for the base, in x-bins, the normal and
   tangential forces of the grains on it (the elastic parts, as ``Simulation.wall_forces``), the ratios
   sum Fx / sum Fn (signed: < 0 when the grains drag the base toward the back wall) and sum |Fx| / sum Fn, the
   fraction of contacts at their Coulomb cap, and the grains' horizontal speed on the base against the
   mobile wall's; the same for the mobile wall (its tangential force is vertical);
2. from two dumps (``--dumps A B``, default the last two snapshots): the horizontal displacement of each
   0.5-cm band (median over the band's grains) in x-bins, per unit of wall displacement, so one sees at
   which height the material under the wedge detaches: between the base and band 0 (sliding on the base),
   inside the microbeads (band 1) or higher.

    python benchmarks/wall_friction_insitu.py RUN [RUN ...] [--bin 0.01] [--json OUT]

Read only: nothing in RUN is written.  Units SI; x is measured from the mobile wall in the tables.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dem.checkpoint import load_checkpoint  # noqa: E402
from dem.materials import MaterialTable  # noqa: E402


def wall_contacts(sim: dict, wall: str):
    """Every grain touching ``wall`` in the state dict ``sim`` (a checkpoint's ``sim:`` members or
    ``Simulation.state_dict()``): a dict of arrays, one entry per contact: ``i`` (particle row), ``fn``
    (normal force, >= 0), ``ft`` (tangential force along the kernel's tangent), ``fx``, ``fy`` (the force
    on the wall), ``mu`` (the pair's friction), the grain's ``x``, ``y``, ``vx``, ``vy``, ``omega``, ``r``.

    The geometry and the elastic force of ``dem.forces.elastic_wall_forces``: Fn = kn (r - d), the
    tangential force ks xi from the stored history (the kernel keeps |ks xi| <= mu Fn_with_dashpot)."""
    names = [str(s) for s in np.asarray(sim["walls/names"]).reshape(-1)]
    w = names.index(wall)
    p0, p1 = np.asarray(sim["walls/p0"])[w], np.asarray(sim["walls/p1"])[w]
    pos = np.asarray(sim["state/pos"])
    r = np.asarray(sim["state/radius"])
    mat = np.asarray(sim["state/material"])
    table = MaterialTable.from_list(json.loads(str(np.asarray(sim["materials"]))))
    wm = int(np.asarray(sim["walls/material"])[w])
    e = p1 - p0
    s = np.clip(((pos - p0) @ e) / (e @ e), 0.0, 1.0)
    closest = p0 + s[:, None] * e
    dvec = closest - pos
    d = np.hypot(dvec[:, 0], dvec[:, 1])
    touch = d < r
    i = np.nonzero(touch)[0]
    n = dvec[i] / d[i, None]                       # unit normal from the centre toward the wall
    kn = table.kn[wm, mat[i]]
    ks = table.ks[wm, mat[i]]
    mu = table.mu[wm, mat[i]]
    fn = kn * (r[i] - d[i])
    ft = ks * np.asarray(sim["xi_w"])[i, w]
    # force on the wall (as elastic_wall_forces): fn n + ft (ny, -nx)
    fx = fn * n[:, 0] + ft * n[:, 1]
    fy = fn * n[:, 1] - ft * n[:, 0]
    return {"i": i, "fn": fn, "ft": ft, "fx": fx, "fy": fy, "mu": mu, "x": pos[i, 0], "y": pos[i, 1],
            "vx": np.asarray(sim["state/vel"])[i, 0], "vy": np.asarray(sim["state/vel"])[i, 1],
            "omega": np.asarray(sim["state/omega"])[i], "r": r[i]}


def base_table(sim, run, bin_w):
    c = wall_contacts(sim, "base")
    names = [str(s) for s in np.asarray(sim["walls/names"]).reshape(-1)]
    mob = names.index("mobile")
    x_wall = float(np.asarray(sim["walls/p0"])[mob, 0])
    v_wall = float(np.asarray(sim["walls/velocity"])[mob, 0])
    dist = x_wall - c["x"]
    keep = dist > 0
    edges = np.arange(0.0, dist[keep].max() + bin_w, bin_w)
    rows = []
    for a, b in zip(edges[:-1], edges[1:]):
        m = keep & (dist >= a) & (dist < b)
        if m.sum() < 3:
            continue
        fn = c["fn"][m].sum()
        # the base is horizontal: its tangential force is fx (on the base; the friction on the grains is -fx)
        at_cap = np.abs(c["ft"][m]) >= 0.99 * c["mu"][m] * c["fn"][m]
        rows.append({"from_wall_m": [float(a), float(b)], "contacts": int(m.sum()),
                     "normal_stress_pa": float(fn / (b - a)),
                     "ratio_signed": float(c["fx"][m].sum() / fn),
                     "ratio_abs": float(np.abs(c["fx"][m]).sum() / fn),
                     "fraction_at_cap": float(at_cap.mean()),
                     "fraction_at_cap_weighted": float(c["fn"][m][at_cap].sum() / fn),
                     "grain_vx_over_wall_median": float(np.median(c["vx"][m]) / v_wall),
                     "angle_signed_deg": math.degrees(math.atan(abs(c["fx"][m].sum() / fn)))})
    # the whole base under the moving material (grains that move at least 10 % of the wall's speed) and
    # the rest
    moving = keep & (c["vx"] / v_wall > 0.1)
    summ = {}
    for name, m in (("moving_grains", moving), ("resting_grains", keep & ~moving), ("all", keep)):
        fn = c["fn"][m].sum()
        summ[name] = {"contacts": int(m.sum()),
                      "ratio_signed": float(c["fx"][m].sum() / fn) if fn > 0 else float("nan"),
                      "ratio_abs": float(np.abs(c["fx"][m]).sum() / fn) if fn > 0 else float("nan"),
                      "fraction_at_cap": float(np.mean(np.abs(c["ft"][m]) >= 0.99 * c["mu"][m] * c["fn"][m]))
                      if m.any() else float("nan")}
    return {"run": str(run), "step": int(np.asarray(sim["step"])), "x_wall_m": x_wall, "v_wall_m_per_s": v_wall,
            "mu_wall": float(c["mu"][0]), "bins": rows, "summary": summ}


def mobile_wall(sim):
    c = wall_contacts(sim, "mobile")
    fn = c["fn"].sum()
    at_cap = np.abs(c["ft"]) >= 0.99 * c["mu"] * c["fn"]
    return {"contacts": int(c["i"].size), "normal_force_n_per_m": float(fn),
            "ratio_signed": float(c["fy"].sum() / fn), "ratio_abs": float(np.abs(c["fy"]).sum() / fn),
            "fraction_at_cap": float(at_cap.mean()),
            "angle_deg": math.degrees(math.atan(abs(c["fy"].sum() / fn)))}


def band_displacements(run: Path, a: str, b: str, x_wall_a: float, x_wall_b: float, bin_w: float):
    """Median horizontal displacement of each band's grains between dumps a and b, per unit of the mobile
    wall's displacement (1 = moves with the wall), in x-bins measured from the wall at dump a."""
    from fem_strain import read_snapshot
    A = read_snapshot(run / a)
    B = read_snapshot(run / b)
    ia = np.argsort(A.ids)
    ib = np.argsort(B.ids)
    common, ja, jb = np.intersect1d(A.ids[ia], B.ids[ib], return_indices=True)
    xa = A.positions[ia][ja]
    ux = B.positions[ib][jb, 0] - xa[:, 0]
    layer = np.asarray(A.attrs["layer"])[ia][ja]
    du_wall = x_wall_b - x_wall_a
    dist = x_wall_a - xa[:, 0]
    edges = np.arange(0.0, 0.30 + bin_w, bin_w)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (dist >= lo) & (dist < hi)
        row = {"from_wall_m": [float(lo), float(hi)]}
        for L in range(0, 4):
            q = m & (layer == L)
            row[f"band{L}"] = float(np.median(ux[q]) / du_wall) if q.sum() >= 5 else None
        # the bottom row of band 0: grains within one largest diameter of the base
        q = m & (layer == 0) & (xa[:, 1] < 1.2e-3)
        row["base_row"] = float(np.median(ux[q]) / du_wall) if q.sum() >= 5 else None
        out.append(row)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN")
    p.add_argument("--bin", type=float, default=0.01, help="x-bin width, m (default 0.01)")
    p.add_argument("--dumps", nargs=2, metavar=("A", "B"), help="dumps for the band displacements "
                   "(default: the last two snapshot_*.dump)")
    p.add_argument("--json", type=Path, help="write every number here")
    args = p.parse_args(argv)
    report = []
    for run in args.runs:
        sim, meta = load_checkpoint(run / "checkpoint.npz")
        base = base_table(sim, run, args.bin)
        mob = mobile_wall(sim)
        dumps = args.dumps or [q.name for q in sorted(run.glob("snapshot_*.dump"))[-2:]]
        metrics = {m["file"]: m for m in meta["metrics"]}
        x0 = 0.35 - metrics[dumps[0]]["wall_displacement_m"]
        x1 = 0.35 - metrics[dumps[1]]["wall_displacement_m"]
        bands = band_displacements(run, dumps[0], dumps[1], x0, x1, args.bin)
        report.append({"run": str(run), "base": base, "mobile_wall": mob, "dumps": dumps, "bands": bands})
        print(f"\n## {run} (checkpoint step {base['step']}, mobile wall at x = {base['x_wall_m']:.4f} m, "
              f"wall friction {base['mu_wall']:.3f} = {math.degrees(math.atan(base['mu_wall'])):.1f} deg)")
        print("base, by distance from the mobile wall: contacts, normal stress, sum Fx / sum Fn (Fx on the "
              "base; < 0: the grains drag it toward the back wall), sum |Fx| / sum Fn, contacts at the cap, "
              "median grain vx / wall speed")
        print("| from wall (cm) | contacts | sigma_n (Pa) | Fx/Fn | |Fx|/Fn | at cap | vx/v_wall |")
        print("|---|---|---|---|---|---|---|")
        for r in base["bins"]:
            a, b = r["from_wall_m"]
            print(f"| {100 * a:.0f}-{100 * b:.0f} | {r['contacts']} | {r['normal_stress_pa']:.0f} | "
                  f"{r['ratio_signed']:+.3f} | {r['ratio_abs']:.3f} | {100 * r['fraction_at_cap']:.0f} % | "
                  f"{r['grain_vx_over_wall_median']:.3f} |")
        for k, s in base["summary"].items():
            print(f"base, {k}: {s['contacts']} contacts, Fx/Fn {s['ratio_signed']:+.3f}, |Fx|/Fn "
                  f"{s['ratio_abs']:.3f}, at cap {100 * s['fraction_at_cap']:.0f} %")
        print(f"mobile wall: {mob['contacts']} contacts, Fn {mob['normal_force_n_per_m']:.1f} N/m, Fy/Fn "
              f"{mob['ratio_signed']:+.3f} ({mob['angle_deg']:.1f} deg), at cap {100 * mob['fraction_at_cap']:.0f} %")
        print(f"band displacement {dumps[0]} -> {dumps[1]}, median ux / wall displacement (1: moves with the "
              "wall); band 0 = base sand, 1 = microbeads, 2-3 sand above; base_row = band-0 grains with y < 1.2 mm")
        print("| from wall (cm) | base row | band 0 | band 1 | band 2 | band 3 |")
        print("|---|---|---|---|---|---|")
        for r in bands:
            a, b = r["from_wall_m"]
            cells = " | ".join("-" if r[k] is None else f"{r[k]:.3f}"
                               for k in ("base_row", "band0", "band1", "band2", "band3"))
            print(f"| {100 * a:.0f}-{100 * b:.0f} | {cells} |")
    if args.json:
        from dem.output import write_json
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
