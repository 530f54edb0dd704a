"""How much of the sandbox's contact stress do the viscous contact dashpots carry?

    python benchmarks/dashpot_share.py CHECKPOINT [CHECKPOINT ...] [--json OUT.json]

The hypothesis it tests (issue 11, the rate test): the wall force and the slope fall when the wall
slows down because every contact carries a normal and a tangential dashpot (restitution 0.3: damping
ratio 0.358), whose force grows with the relative velocity of the grains, i.e. with the wall speed.
From a run's checkpoint (the engine state mid-shortening) it takes every particle-particle contact and
splits its force into the parts of the contact law (``dem/contact.py``): the normal spring ``kn delta``
and dashpot ``-cn vn``; the tangential spring ``ks xi`` and dashpot ``cs vt`` of the contacts below the
Coulomb cap, and the capped force of the sliding ones (there the dashpot changes nothing of the force).
From these it forms the contact stress tensor (Love-Weber, ``sigma = -(1/A) sum f (x) l`` over the
branch vectors) of the wedge near the mobile wall (the part that carries the wall force) for each part
and prints the dashpots' share of the mean stress, of the horizontal stress and of the deviatoric
stress.  Grain-wall contacts (the wall force itself) are not split: ``wall_force_x_N_per_m`` is the
walls' elastic force only.  The velocities are those at the step of the checkpoint.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dem.checkpoint import load_checkpoint  # noqa: E402
from dem.simulation import Simulation  # noqa: E402
from fem_strain import atomic_path  # noqa: E402


def contact_parts(sim: Simulation) -> dict:
    """Per contact (particle pairs in touch): rows i, j, the unit normal n (K, 2), branch vector
    x_j - x_i (K, 2), and the force parts on j along n and t (N): normal spring, normal dashpot,
    tangential spring, tangential dashpot (0 where sliding), tangential capped force (sliding only)."""
    if sim._nl is None or sim._list_row_of is not None:
        sim._rebuild()   # the list in the state's rows, xi carried over (as the engine does)
    st, nl, m = sim.state, sim._nl, sim.materials
    i = np.repeat(np.arange(st.n), np.diff(nl["start"]))
    j = nl["pj"]
    d = st.pos[j] - st.pos[i]
    dist = np.hypot(d[:, 0], d[:, 1])
    delta = st.radius[i] + st.radius[j] - dist
    c = delta > 0
    i, j, d, dist, delta = i[c], j[c], d[c], dist[c], delta[c]
    xi = nl["xi"][c]
    cn, cs = nl["cn"][c], nl["cs"][c]
    n = d / dist[:, None]
    t = np.column_stack((-n[:, 1], n[:, 0]))
    dv = st.vel[j] - st.vel[i]
    li = st.radius[i] - delta / 2
    lj = st.radius[j] - delta / 2
    vn = np.einsum("ij,ij->i", dv, n)
    vt = np.einsum("ij,ij->i", dv, t) - (st.omega[i] * li + st.omega[j] * lj)
    p = st.material[i] * len(m) + st.material[j]
    kn, ks, mu = m.kn_flat[p], m.ks_flat[p], m.mu_flat[p]
    fn_spring = kn * delta
    fn_dash = -cn * vn
    fnp = np.maximum(fn_spring + fn_dash, 0.0)
    ft_trial = ks * xi + cs * vt
    sliding = np.abs(ft_trial) >= mu * fnp
    ft_spring = np.where(sliding, 0.0, ks * xi)
    ft_dash = np.where(sliding, 0.0, cs * vt)
    ft_cap = np.where(sliding, np.sign(ft_trial) * mu * fnp, 0.0)
    return {"i": i, "j": j, "n": n, "t": t, "branch": d, "vn": vn, "vt": vt, "sliding": sliding,
            "fn_spring": fn_spring, "fn_dash": fn_dash, "ft_spring": ft_spring, "ft_dash": ft_dash,
            "ft_cap": ft_cap, "cn": cn, "cs": cs}


def stress(parts: dict, sel: np.ndarray, fn: np.ndarray, ft: np.ndarray, area: float) -> np.ndarray:
    """Love-Weber contact stress (Pa, compression positive) of the contacts ``sel`` whose force on j
    is ``fn n + ft t`` (repulsive fn > 0 pushes j away from i along n)."""
    f = fn[sel, None] * parts["n"][sel] + ft[sel, None] * parts["t"][sel]
    return np.einsum("ki,kj->ij", f, parts["branch"][sel]) / area


def analyse(path: Path) -> dict:
    sim_state, run = load_checkpoint(path)
    sim = Simulation.from_state_dict(sim_state)
    geo = run["geometry"]
    wall_x = float(sim.walls.p0[sim.walls.index("mobile"), 0])
    parts = contact_parts(sim)
    mid = sim.state.pos[parts["i"]] + parts["branch"] / 2
    # the wedge near the mobile wall: 10 cm x the wedge height (full-size lengths x scale)
    scale = float(run["summary"]["scale"])
    x0 = wall_x - 0.10 * scale
    sel = mid[:, 0] > x0
    h = float(np.max(sim.state.pos[:, 1] + sim.state.radius))
    area = (wall_x - x0) * h   # a common area: the ratios below do not depend on it
    fn_tot = parts["fn_spring"] + parts["fn_dash"]
    ft_tot = parts["ft_spring"] + parts["ft_dash"] + parts["ft_cap"]
    zero = np.zeros_like(fn_tot)
    s_tot = stress(parts, sel, fn_tot, ft_tot, area)
    s_dash = stress(parts, sel, parts["fn_dash"], parts["ft_dash"], area)
    s_ndash = stress(parts, sel, parts["fn_dash"], zero, area)
    s_tdash = stress(parts, sel, zero, parts["ft_dash"], area)

    def dev(s):
        s = (s + s.T) / 2
        return float(np.hypot((s[0, 0] - s[1, 1]) / 2, s[0, 1]))

    def mean(s):
        return float((s[0, 0] + s[1, 1]) / 2)

    k = np.flatnonzero(sel)
    rel_v = np.hypot(parts["vn"][k], parts["vt"][k])
    fn_k = fn_tot[k]
    top = k[rel_v >= np.quantile(rel_v, 0.9)]
    dash_mag = np.hypot(parts["fn_dash"], parts["ft_dash"])
    out = {"checkpoint": str(path), "step": int(sim.step), "wall_x_m": wall_x,
           "shortening_full_size_m": (geo["length"] - wall_x) / scale,
           "contacts": int(k.size), "sliding_fraction": float(parts["sliding"][k].mean()),
           "bonds_intact": int(sim.bonds.n_intact) if sim.bonds is not None else 0,
           "mean_stress_Pa": mean(s_tot), "sigma_xx_Pa": float(s_tot[0, 0]),
           "deviatoric_Pa": dev(s_tot),
           "dash_share_mean_stress": mean(s_dash) / mean(s_tot),
           "dash_share_sigma_xx": float(s_dash[0, 0] / s_tot[0, 0]),
           "dash_share_deviatoric": dev(s_dash) / dev(s_tot),
           "normal_dash_share_sigma_xx": float(s_ndash[0, 0] / s_tot[0, 0]),
           "tangential_dash_share_sigma_xx": float(s_tdash[0, 0] / s_tot[0, 0]),
           "median_contact_normal_force_N": float(np.median(fn_k)),
           "median_relative_speed_m_per_s": float(np.median(rel_v)),
           "p90_relative_speed_m_per_s": float(np.quantile(rel_v, 0.9)),
           "median_dash_force_fastest10pct_N": float(np.median(dash_mag[top])),
           "median_normal_force_fastest10pct_N": float(np.median(fn_tot[top])),
           "median_cn_kg_per_s": float(np.median(parts["cn"][k])),
           "median_cs_kg_per_s": float(np.median(parts["cs"][k])),
           "wall_speed_m_per_s": float(run["wall_speed"])}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", type=Path, metavar="CHECKPOINT")
    ap.add_argument("--json", type=Path, help="write the records here (atomically)")
    a = ap.parse_args(argv)
    recs = [analyse(p) for p in a.checkpoints]
    keys = ("shortening_full_size_m", "contacts", "sliding_fraction", "mean_stress_Pa", "deviatoric_Pa",
            "dash_share_mean_stress", "dash_share_sigma_xx", "dash_share_deviatoric",
            "normal_dash_share_sigma_xx", "tangential_dash_share_sigma_xx", "median_relative_speed_m_per_s",
            "p90_relative_speed_m_per_s", "median_dash_force_fastest10pct_N",
            "median_normal_force_fastest10pct_N", "median_cn_kg_per_s", "median_cs_kg_per_s")
    print("| quantity | " + " | ".join(p.stem for p in a.checkpoints) + " |")
    print("|---|" + "---|" * len(recs))
    for key in keys:
        print(f"| {key} | " + " | ".join(f"{r[key]:.4g}" for r in recs) + " |")
    if a.json:
        with atomic_path(a.json) as tmp:
            Path(tmp).write_text(json.dumps(recs, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
