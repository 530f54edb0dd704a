"""Driver of ``dem run sandbox``: reference, shortening, snapshots, metrics, checkpoints, resume.

Output folder (every file written atomically; see :mod:`dem.output`):

``config.toml``        the exact configuration (defaults + ``--config`` + flags)
``reference.dump``     the settled, bonded state before shortening
``snapshot_NNNN.dump`` NNNN = 1, 2, ... every ``snapshot_every`` of shortening
``metrics.json``       ``{"run": {...}, "snapshots": [one record per dump]}``
``broken_bonds.csv``   ``step,x,y,id_i,id_j,mode`` (if the scene has bonds)
``checkpoint.npz``     engine state + progress; every ``checkpoint_every_s``
                       of wall-clock time and at each snapshot

Snapshots fall on exact steps: snapshot k is written after
``round(min(k * interval, total) / (v dt))`` shortening steps, and the loop
advances in chunks that never cross a snapshot, so an interrupted run resumed
from its checkpoint takes exactly the same steps as an uninterrupted one.  For the same reason a
finished run can be extended (``dem run --resume DIR --shortening M``): the snapshot steps of the
longer total begin with those of the shorter one when that lies on the snapshot grid, so the
extended run is the run that had been started with the longer total.

Metrics of each snapshot (lengths in m):

* ``shortening_m`` full-size-equivalent shortening (``wall_displacement_m / scale``)
  and ``wall_displacement_m`` (actual);
* ``step`` (the engine's step counter, which starts with the last settling
  stage, so the reference's step is that stage's length), ``time_s``
  (simulated time since shortening started);
* ``surface_slope_deg``, ``toe_x_m``, ``wedge_length_m`` (wall minus toe):
  :func:`dem.analysis.fit_surface_slope` with the stack top *measured* on the
  reference (``run.stack_top_measured_m``: :func:`dem.analysis.stack_top`, the
  median surface height of the foreland, from 2 grain diameters off the back
  wall to two bands before the wedge) as the undeformed layer top;
* ``n_forward_thrusts``, ``thrust_spacing_m``, ``thrust_x_m``: forward
  thrusts by :func:`dem.analysis.forward_thrusts` from layer offsets that are
  *persistent*: present in this snapshot and in the previous one
  (:func:`dem.analysis.persistent`: carried toward the foreland by at most the
  wall's displacement between them, plus one band of tolerance), so a thrust
  that flickers in one snapshot is not counted; ``n_forward_thrusts_raw`` and
  ``thrust_x_raw_m`` are the single-snapshot detections.  Divided by the
  scale: ``thrust_spacing_fullsize_m`` and ``thrust_from_wall_fullsize_m``
  (distances from the mobile wall, nearest first).  The same from the
  broken-bond map (``n_forward_thrusts_bonds``) and, when ``fem_strain``'s
  strain is available, from ``shear_max`` ridges (``n_forward_thrusts_strain``);
* ``n_back_thrusts``, ``back_thrust_x_m`` (persistent, as the forward ones) and
  ``n_pop_ups``, ``pop_up_x_m``, ``pop_up_from_wall_fullsize_m``: a pop-up is a
  persistent forward thrust with a persistent back thrust on its wall side, no
  thrust between them, at most 4 stack heights apart (:func:`dem.analysis.pop_ups`);
* ``inertial_number_p50``, ``inertial_number_p99``, ``inertial_number_band_median``
  (the 10 % fastest-shearing particles), ``fraction_inertial_above_1e-3``: per-particle
  ``I = gamma_dot d sqrt(rho / P)`` from the local velocity gradient (least squares over
  3 diameters) and the lithostatic pressure below the local surface
  (:func:`dem.analysis.local_inertial_numbers`);
* ``overlap_mean_over_radius`` (all contacts), ``overlap_mean_over_radius_under_wedge``
  and ``overlap_mean_over_radius_wedge_base`` (its bottom two bands): the stiffness
  criterion is ``overlap_mean_over_radius_under_wedge <= 1e-3`` on the reference, and
  ``run.kn_for_overlap_criterion`` the sand stiffness that would meet it (overlap
  scales as 1 / kn);
* ``decollement_uplift_max_m`` / ``decollement_uplift_x_m`` and
  ``decollement_uplift_outside_pop_ups_m`` / ``decollement_uplift_outside_x_m``
  (``..._fullsize_m``: divided by the scale): how far the microbead décollement is
  carried up, by :func:`dem.analysis.decollement_uplift`: the median height of the
  microbeads per x-bin one band wide (from two grain diameters off the back wall
  to one band before the mobile wall) minus their median height on the reference
  (``run.decollement_height_measured_m``), the maximum over every bin and over the
  bins outside the pop-ups (a pop-up's span between its two thrusts' surface traces,
  widened by one band of detection tolerance; the pop-up block narrows downward, so
  its base lies inside that span); None when the scene has no microbeads;
* ``wall_force_x_N_per_m``, ``wall_force_y_N_per_m``: the force of the grains
  on the mobile wall (N per metre of thickness; :meth:`Simulation.wall_force`);
  ``wall_force_x_mean_N_per_m`` (and ``..._std_...``, ``wall_force_mean_samples``,
  ``wall_force_mean_window_m``): its mean over the last ``shortening.wall_force_window``
  (full-size-equivalent m) of shortening before the snapshot, sampled at the end of
  every chunk of ``chunk_steps`` in that window, the snapshot's own step included
  (the window is cut at the previous snapshot; absent on the reference and when the
  window is 0).  One snapshot's force jumps by several N/m as contacts at the wall
  slip; the mean is the quasi-static measure a rate test needs;
* ``n_broken_bonds``, ``n_bonds``; ``kinetic_energy_J`` (per metre of
  thickness); ``contacts_per_particle``;
* ``inertial_number``: ``I = (v / h) d_mean sqrt(rho / P)`` with ``h`` the
  current height of the wedge at the wall (highest surface bin within two bands
  of it) and ``P = phi rho g h / 2`` (:func:`dem.analysis.inertial_number`).
"""
from __future__ import annotations

import logging
import math
import sys
import time as _time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from fem_strain.errors import InputError

from .. import analysis
from ..checkpoint import load_checkpoint, save_checkpoint
from ..output import snapshot_name, state_snapshot, write_broken_bonds, write_json, write_snapshot_file, write_toml
from ..simulation import Simulation
from .config import load_config, validate_config
from .sandbox import auto_wall_speed, build_reference, geometry

log = logging.getLogger(__name__)

__all__ = ["run_sandbox", "snapshot_steps", "measure"]

CONFIG_HEADER = ("Exact configuration of this run (dem run sandbox). Re-run with\n"
                 "  dem run sandbox --config config.toml --out NEWDIR")


def snapshot_steps(total: float, interval: float, step_disp: float) -> list[int]:
    """Shortening steps after which each snapshot is written (last one at ``total``).

    total, interval: actual wall displacements (m); step_disp = v dt (m/step).
    """
    if total <= 0:
        return []
    k = int(math.ceil(total / interval - 1e-9))
    steps = [int(round(min(i * interval, total) / step_disp)) for i in range(1, k + 1)]
    out = []
    for s in steps:
        s = max(s, (out[-1] + 1) if out else 1)
        out.append(s)
    return out


def _reconcile_plan(out, cfg: dict, run: dict) -> None:
    """Make a resumed run's snapshot plan that of config.toml's total shortening (an extension).

    The plan of the longer total is :func:`snapshot_steps` of the same interval and wall step, so
    its first entries are the shorter plan's when the shorter total lies on the snapshot grid;
    otherwise a snapshot already written would not be one of the longer run's: refused.
    """
    scale = cfg["scene"]["scale"]
    step_disp = run["wall_speed"] * run["dt"]
    plan = snapshot_steps(cfg["shortening"]["shortening"] * scale,
                          cfg["shortening"]["snapshot_every"] * scale, step_disp)
    if plan == run["plan"]:
        return
    done = run["next_index"] - 1
    if len(plan) < done or plan[:done] != run["plan"][:done]:
        raise InputError(f"{out}: the snapshots written (steps {run['plan'][:done]}) are not the first of "
                         f"the plan for {cfg['shortening']['shortening']:g} m ({plan[:done + 1]}...): the "
                         f"run's total was not a multiple of shortening.snapshot_every; start a new run")
    log.info("%s: extended to %g m, %d snapshots (%d written)", out, cfg["shortening"]["shortening"],
             len(plan), done)
    run["plan"] = plan
    run["summary"]["snapshot_steps"] = plan
    run["summary"]["shortening_total_m"] = cfg["shortening"]["shortening"]


def _mobile_x(sim: Simulation) -> float:
    w = sim.walls.index("mobile")
    return float(sim.walls.p0[w, 0])


def _broken_xy(sim: Simulation) -> np.ndarray:
    bb = sim.broken_bonds
    return np.array([(b.x, b.y) for b in bb], dtype=np.float64).reshape(-1, 2)


def _snapshot(sim: Simulation, time0: float):
    st = sim.state
    return state_snapshot(st.ids, st.pos, st.radius, st.vel, st.omega, st.material, st.attrs["layer"], sim.step,
                          sim.time - time0)


def _strain_thrusts(sim, reference, wall_x, band):
    """Forward thrusts from fem_strain shear_max ridges, or None if unavailable."""
    if reference is None:
        return None
    try:
        import fem_strain
        cur = _snapshot(sim, 0.0)
        import warnings
        lib_log = logging.getLogger("fem_strain")
        level = lib_log.level
        try:
            # inverted elements are expected where grains roll past each other; the
            # flagged particles get shear values the threshold ignores, so the
            # library's warning (and its log record) would only be noise here
            lib_log.setLevel(logging.ERROR)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", fem_strain.StrainWarning)
                res = fem_strain.compute_strain(reference, cur, method="fem", fields=("shear_max",))
        finally:
            lib_log.setLevel(level)
        shear = np.asarray(res["shear_max"], dtype=np.float64)
        ids = np.asarray(res.ids)
        # align with the current rows by id
        pos = {int(i): k for k, i in enumerate(cur.ids)}
        rows = np.array([pos[int(i)] for i in ids], dtype=np.int64)
        th = analysis.forward_thrusts(cur.positions[rows], cur.radius[rows], cur.attrs["layer"][rows],
                                      wall_x, band, shear_max=shear, method="strain")
        return th
    except Exception as e:  # strain is a cross-check only: never lose a snapshot over it
        log.warning("strain-based thrust detection skipped: %s", e)
        return None


def measure(sim: Simulation, cfg: dict, run: dict, reference=None) -> dict:
    """Geometry and state metrics of the current state (module docstring)."""
    geo = geometry(cfg)
    st = sim.state
    scale = cfg["scene"]["scale"]
    wall_x = _mobile_x(sim)
    disp = geo.length - wall_x
    layer_top = run["summary"].get("stack_top_measured_m", geo.stack)
    fit = analysis.fit_surface_slope(st.pos, st.radius, wall_x, layer_top)
    th = analysis.forward_thrusts(st.pos, st.radius, st.attrs["layer"], wall_x, geo.band)
    prev = run["metrics"][-1] if run["metrics"] else None
    if prev is not None:
        shift = disp - prev["wall_displacement_m"]
        tol = geo.band
        # (records written before the raw detections were kept hold them in thrust_x_m)
        fwd_keep = analysis.persistent(th.x, prev.get("thrust_x_raw_m", prev.get("thrust_x_m", [])), shift, tol)
        back_keep = analysis.persistent(th.back_x, prev.get("back_thrust_x_raw_m", []), shift, tol)
    else:
        fwd_keep = np.zeros(th.count, bool)
        back_keep = np.zeros(len(th.back_x), bool)
    fwd, back = th.x[fwd_keep], th.back_x[back_keep]
    pops = analysis.pop_ups(fwd, back, max_width=4.0 * layer_top)
    spacing = float(np.mean(np.diff(fwd))) if len(fwd) >= 2 else float("nan")
    broken = _broken_xy(sim)
    thb = analysis.forward_thrusts(st.pos, st.radius, st.attrs["layer"], wall_x, geo.band,
                                   broken_xy=broken, method="bonds")
    ths = _strain_thrusts(sim, reference, wall_x, geo.band)
    x, top = analysis.surface_profile(st.pos, st.radius, x_range=(0.0, wall_x))
    near = (x > wall_x - 2 * geo.band) & np.isfinite(top)
    h = float(np.max(top[near])) if near.any() else geo.wedge_height
    d_mean = 2.0 * float(st.radius.mean())
    inertial = analysis.inertial_number(run["wall_speed"], h, d_mean,
                                        cfg["materials"]["sand"]["density"],
                                        g=cfg["engine"]["gravity"] or 9.81,
                                        solid_fraction=run["info"]["solid_fraction"]) \
        if run["wall_speed"] > 0 else 0.0
    force = sim.wall_force("mobile")
    # local inertial numbers from the velocities (quasi-static check inside the shear bands)
    inum = analysis.local_inertial_numbers(st.pos, st.vel, st.radius, cfg["materials"]["sand"]["density"],
                                           run["info"]["solid_fraction"], g=cfg["engine"]["gravity"] or 9.81)
    fin = np.isfinite(inum)
    rate = inum[fin]
    band = rate >= np.quantile(rate, 0.9) if rate.size else rate.astype(bool)
    ov = overlap_stats(sim, geo, wall_x)
    uplift = decollement_record(sim, geo, run, wall_x, pops, scale, reference)
    rec = {
        "shortening_m": disp / scale,
        "wall_displacement_m": disp,
        "step": int(sim.step),
        "time_s": float(sim.time - run["time0"]),
        "surface_slope_deg": fit.slope_deg,
        "toe_x_m": fit.toe_x,
        "wedge_length_m": wall_x - fit.toe_x,
        # forward thrusts present in this and the previous snapshot (persistent)
        "n_forward_thrusts": int(len(fwd)),
        "thrust_spacing_m": spacing,
        "thrust_x_m": [float(v) for v in fwd],
        # full-size equivalents (divided by the scale), as the paper reports them
        "thrust_spacing_fullsize_m": spacing / scale,
        "thrust_from_wall_fullsize_m": [float(wall_x - v) / scale for v in fwd[::-1]],
        "n_forward_thrusts_raw": th.count,
        "thrust_x_raw_m": [float(v) for v in th.x],
        "n_back_thrusts": int(len(back)),
        "back_thrust_x_m": [float(v) for v in back],
        "back_thrust_x_raw_m": [float(v) for v in th.back_x],
        "n_pop_ups": len(pops),
        "pop_up_x_m": [p.x for p in pops],
        "pop_up_from_wall_fullsize_m": [float(wall_x - p.x) / scale for p in pops[::-1]],
        "n_forward_thrusts_bonds": thb.count,
        "n_forward_thrusts_strain": None if ths is None else ths.count,
        "n_broken_bonds": len(sim.broken_bonds),
        "n_bonds": 0 if sim.bonds is None else len(sim.bonds),
        "kinetic_energy_J": float(sim.kinetic_energy()),
        "contacts_per_particle": float(sim.contacts_per_particle()),
        "wedge_height_m": h,
        "inertial_number": inertial,
        # per particle, from the local velocity gradient and lithostatic pressure
        # (dem.analysis.local_inertial_numbers); "band": the 10 % fastest-shearing particles
        "inertial_number_p50": float(np.median(rate)) if rate.size else float("nan"),
        "inertial_number_p99": float(np.quantile(rate, 0.99)) if rate.size else float("nan"),
        "inertial_number_band_median": float(np.median(rate[band])) if band.any() else float("nan"),
        "fraction_inertial_above_1e-3": float(np.mean(rate > 1e-3)) if rate.size else float("nan"),
        **ov,
        **uplift,
        # force of the grains on the mobile wall, N per metre of thickness
        "wall_force_x_N_per_m": float(force[0]),
        "wall_force_y_N_per_m": float(force[1]),
    }
    return rec


def microbead_mask(sim: Simulation) -> np.ndarray | None:
    """(N,) bool: the particles of material ``microbeads``, or None if the scene has none."""
    try:
        k = sim.materials.index("microbeads")
    except InputError:
        return None
    m = sim.state.material == k
    return m if m.any() else None


def decollement_height(positions, in_layer) -> float:
    """Reference height of a layer (m): the median height of its particles."""
    return float(np.median(np.asarray(positions)[np.asarray(in_layer, bool), 1]))


DECOLLEMENT_KEYS = ("decollement_uplift_max_m", "decollement_uplift_x_m", "decollement_uplift_outside_pop_ups_m",
                    "decollement_uplift_outside_x_m", "decollement_uplift_max_fullsize_m",
                    "decollement_uplift_outside_pop_ups_fullsize_m")


def decollement_fields(positions, in_layer, height0, wall_x: float, geo, pops, scale: float) -> dict:
    """The ``decollement_uplift_*`` fields of a snapshot record (module docstring) from the particle
    positions, the microbead mask, their reference height and the snapshot's pop-ups; all None when
    the scene has no microbeads (mask or height None) or the box is too short."""
    lo, hi = 4 * geo.r_max, wall_x - geo.band
    if in_layer is None or height0 is None or not hi > lo + geo.band:
        return dict.fromkeys(DECOLLEMENT_KEYS)
    spans = [(p.forward_x - geo.band, p.back_x + geo.band) for p in pops]
    up = analysis.decollement_uplift(positions, in_layer, height0, (lo, hi), geo.band, exclude=spans)
    vals = (up.max_m, up.x_max_m, up.max_outside_m, up.x_max_outside_m, up.max_m / scale, up.max_outside_m / scale)
    return {k: (float(v) if np.isfinite(v) else None) for k, v in zip(DECOLLEMENT_KEYS, vals)}


def decollement_record(sim: Simulation, geo, run: dict, wall_x: float, pops, scale: float, reference=None) -> dict:
    """:func:`decollement_fields` of the current state."""
    mask = microbead_mask(sim)
    h0 = run["summary"].get("decollement_height_measured_m")
    if h0 is None and mask is not None and reference is not None:
        # runs started before this measure: take it from the reference snapshot (type = material + 1)
        ref_mb = np.asarray(reference.attrs["type"]) == sim.materials.index("microbeads") + 1
        h0 = decollement_height(reference.positions, ref_mb) if ref_mb.any() else None
    return decollement_fields(sim.state.pos, mask, h0, wall_x, geo, pops, scale)


def overlap_stats(sim: Simulation, geo, wall_x: float) -> dict:
    """Mean contact overlap over the mean radius of the pair: of every contact, of the
    contacts under the wedge (within one initial wedge length of the mobile wall: the
    stiffness criterion, mean <= 1e-3 on the reference, is stated there) and of those
    in its bottom two bands (the most loaded)."""
    st = sim.state
    i, j, ov = sim.contact_overlaps()
    rel = ov / (0.5 * (st.radius[i] + st.radius[j]))
    mx = 0.5 * (st.pos[i, 0] + st.pos[j, 0])
    my = 0.5 * (st.pos[i, 1] + st.pos[j, 1])
    under = mx > wall_x - geo.wedge_length
    base = under & (my < 2 * geo.band)
    return {"overlap_mean_over_radius": float(rel.mean()) if rel.size else float("nan"),
            "overlap_mean_over_radius_under_wedge": float(rel[under].mean()) if under.any() else float("nan"),
            "overlap_mean_over_radius_wedge_base": float(rel[base].mean()) if base.any() else float("nan")}


def wall_force_window_steps(cfg: dict, step_disp: float) -> int:
    """Shortening steps of ``shortening.wall_force_window`` (0: no window)."""
    w = cfg["shortening"].get("wall_force_window", 0.0) * cfg["scene"]["scale"]
    return int(round(w / step_disp)) if w > 0 and step_disp > 0 else 0


def sample_wall_force(run: dict, sim: Simulation) -> None:
    """Add the mobile wall's horizontal force now to the window's sums (kept in ``run``, so a
    checkpoint carries them and a resumed run sums the same samples in the same order)."""
    f = float(sim.wall_force("mobile")[0])
    acc = run.setdefault("wall_force_window", {"sum": 0.0, "sum2": 0.0, "n": 0, "first_step": None})
    acc["sum"] += f
    acc["sum2"] += f * f
    acc["n"] += 1
    if acc["first_step"] is None:
        acc["first_step"] = int(sim.step)


def wall_force_window_record(run: dict, sim: Simulation, step_disp: float, scale: float) -> dict:
    """The window's mean, std and extent for the snapshot now; empties the sums."""
    acc = run.pop("wall_force_window", None)
    if not acc or not acc["n"]:
        return {"wall_force_x_mean_N_per_m": None, "wall_force_x_std_N_per_m": None,
                "wall_force_mean_samples": 0, "wall_force_mean_window_m": None}
    n = acc["n"]
    mean = acc["sum"] / n
    var = max(acc["sum2"] / n - mean * mean, 0.0)
    return {"wall_force_x_mean_N_per_m": mean, "wall_force_x_std_N_per_m": math.sqrt(var),
            "wall_force_mean_samples": n,
            # full-size-equivalent shortening from the first sample to the snapshot
            "wall_force_mean_window_m": (int(sim.step) - acc["first_step"]) * step_disp / scale}


def _write_state(out: Path, name: str, sim: Simulation, cfg: dict, time0: float) -> None:
    st = sim.state
    # the walled box as it is now (the mobile wall has moved in); written with 'ff' boundaries
    box = [[0.0, _mobile_x(sim)], [0.0, float(sim.walls.p1[sim.walls.index("back"), 1])]]
    write_snapshot_file(out / name, st.ids, st.pos, st.radius, st.vel, st.omega, st.material,
                        st.attrs["layer"], sim.step, sim.time - time0, box)


def _write_metrics(out: Path, run: dict) -> None:
    write_json(out / "metrics.json", {"run": run["summary"], "snapshots": run["metrics"]})


def _write_bonds(out: Path, sim: Simulation) -> None:
    if sim.bonds is None:
        return
    bb = sim.broken_bonds
    write_broken_bonds(out / "broken_bonds.csv", {
        "step": [b.step for b in bb], "x": [b.x for b in bb], "y": [b.y for b in bb],
        "id_i": [b.i_id for b in bb], "id_j": [b.j_id for b in bb], "mode": [b.mode for b in bb]})


def _checkpoint(out: Path, sim: Simulation, run: dict) -> float:
    """Save; returns the monotonic clock at saving (for the wall-time schedule)."""
    save_checkpoint(out / "checkpoint.npz", sim.state_dict(), run)
    return _time.monotonic()


def _bars(progress: bool):
    if not progress:
        return None
    from tqdm import tqdm
    return tqdm


def run_sandbox(out, cfg: dict | None = None, *, resume: bool = False, progress: bool = True,
                stop_after_snapshot: int | None = None, checkpoint_every_s: float | None = None,
                shortening: float | None = None) -> dict:
    """Run (or resume) the sandbox experiment into folder ``out``; returns metrics.json's content.

    cfg: a validated configuration (``load_config``); ignored on resume, where
    ``out/config.toml`` is the configuration.  ``stop_after_snapshot=k`` stops
    right after snapshot k and its checkpoint (simulates a killed run; tests).
    ``shortening`` (resume only; full-size-equivalent m): extend the run, finished or not,
    to this total; config.toml records it and the run continues from its last checkpoint
    with the snapshot plan of that total, as if it had been started with it (the steps of
    the snapshots already written must be that plan's first ones: :func:`_reconcile_plan`).
    """
    out = Path(out)
    tqdm = _bars(progress)
    ckpt = out / "checkpoint.npz"
    run = None
    if resume:
        if not (out / "config.toml").is_file():
            raise InputError(f"{out}: nothing to resume (no config.toml)")
        cfg = load_config(out / "config.toml")
        extend = shortening is not None and shortening != cfg["shortening"]["shortening"]
        if extend:
            if shortening < cfg["shortening"]["shortening"]:
                raise InputError(f"{out}: --shortening {shortening:g} is below the run's "
                                 f"{cfg['shortening']['shortening']:g} m: a run can be extended, not cut")
            cfg["shortening"]["shortening"] = shortening
            validate_config(cfg)
        if ckpt.is_file():
            sim_state, run = load_checkpoint(ckpt)
            sim = Simulation.from_state_dict(sim_state)
            # before config.toml records a longer total: a refused extension leaves the run as it was
            _reconcile_plan(out, cfg, run)
            log.info("resumed %s at step %d (snapshot %d done)", out, sim.step, run["next_index"] - 1)
        else:
            log.warning("%s: no checkpoint yet; starting the run again from its config", out)
        if extend:
            # first the configuration, then (at the next snapshot) the checkpoint: a run killed in
            # between is reconciled from config.toml when resumed again
            write_toml(out / "config.toml", cfg, CONFIG_HEADER)
    else:
        if shortening is not None:
            raise InputError("shortening= extends a resumed run; for a new run set shortening.shortening")
        if cfg is None:
            cfg = load_config()
        if ckpt.exists() or (out / "metrics.json").exists():
            raise InputError(f"{out} already holds a run; use --resume {out} or another --out")
        out.mkdir(parents=True, exist_ok=True)
        write_toml(out / "config.toml", cfg, CONFIG_HEADER)
    if checkpoint_every_s is None:
        checkpoint_every_s = cfg["shortening"]["checkpoint_every_s"]
    geo = geometry(cfg)
    scale = cfg["scene"]["scale"]
    reference = None

    if run is None:
        bar = tqdm(desc="settling", unit="step", file=sys.stderr, leave=False) if tqdm else None

        last = {"stage": None, "steps": 0}

        def settle_progress(stage, steps, ke, vmax):
            if bar is not None:
                if stage != last["stage"]:
                    bar.set_description(stage, refresh=False)
                    last.update(stage=stage, steps=0)
                bar.set_postfix_str(f"KE/(m g d) {ke:.1e}, vmax/sqrt(g d) {vmax:.1e}", refresh=False)
                bar.update(steps - last["steps"])
                last["steps"] = steps

        sim, info = build_reference(cfg, settle_progress)
        if bar is not None:
            bar.close()
        v = auto_wall_speed(cfg, info["solid_fraction"])
        total = cfg["shortening"]["shortening"] * scale
        plan = snapshot_steps(total, cfg["shortening"]["snapshot_every"] * scale, v * sim.dt)
        sim.set_wall_velocity("mobile", (-v, 0.0))
        sim.set_local_damping(cfg["engine"]["loading_local_damping"])
        summary = {"scene": "sandbox", "scale": scale, "seed": cfg["scene"]["seed"],
                   "particles": info["particles"], "bonds_made": info["bonds"],
                   "solid_fraction": info["solid_fraction"],
                   "solid_fraction_nominal": info["solid_fraction_nominal"],
                   "contacts_per_particle": info["contacts_per_particle"],
                   "contacts_per_particle_all": info["contacts_per_particle_all"],
                   "packing_window_m": info["packing_window_m"],
                   "frictionless_first": info["frictionless_first"], "dt_s": sim.dt,
                   "wall_speed_m_per_s": v, "wall_step_m": v * sim.dt,
                   "box_length_m": geo.length, "stack_height_m": geo.stack,
                   "band_m": geo.band, "wedge_height_m": geo.wedge_height,
                   "settle_steps": (info["settle_steps_1"] + info.get("settle_steps_stiffening", 0)
                                    + info["settle_steps_2"]),
                   # the fill frictionless (at settle_kn_frictionless_n_per_m when softer), its
                   # stiffening, the trimmed pack with friction
                   "settle_steps_stages": [info["settle_steps_1"], info.get("settle_steps_stiffening", 0),
                                           info["settle_steps_2"]],
                   "settle_kn_frictionless_n_per_m": info.get("settle_kn_frictionless"),
                   "settle_wall_seconds": info["settle_seconds"],
                   "shortening_total_m": cfg["shortening"]["shortening"],
                   "snapshot_steps": plan}
        foreland = (4 * geo.r_max, geo.length - geo.wedge_length - 2 * geo.band)
        summary["stack_top_measured_m"] = analysis.stack_top(sim.state.pos, sim.state.radius, foreland) \
            if foreland[1] > foreland[0] + 4 * geo.r_max else geo.stack
        mb = microbead_mask(sim)
        summary["decollement_height_measured_m"] = None if mb is None else decollement_height(sim.state.pos, mb)
        run = {"phase": "shortening", "wall_speed": v, "dt": sim.dt, "step0": int(sim.step),
               "time0": float(sim.time), "plan": plan, "next_index": 1, "metrics": [],
               "info": info, "summary": summary, "geometry": asdict(geo),
               "shorten_wall_seconds": 0.0}
        _write_state(out, "reference.dump", sim, cfg, run["time0"])
        reference = _snapshot(sim, run["time0"])
        rec = measure(sim, cfg, run, reference)
        rec["file"] = "reference.dump"
        # the stiffness criterion (issue 11): mean overlap under the wedge <= 1e-3 radius on the reference
        summary["kn_sand_n_per_m"] = float(cfg["materials"]["sand"]["kn"])
        summary["overlap_criterion_met"] = bool(rec["overlap_mean_over_radius_under_wedge"] <= 1e-3)
        summary["kn_for_overlap_criterion"] = (cfg["materials"]["sand"]["kn"]
                                               * rec["overlap_mean_over_radius_under_wedge"] / 1e-3)
        run["metrics"].append(rec)
        _write_metrics(out, run)
        _write_bonds(out, sim)
        _checkpoint(out, sim, run)
    else:
        try:
            import fem_strain
            reference = fem_strain.read_snapshot(out / "reference.dump")
        except Exception as e:
            log.warning("could not read %s for strain cross-checks: %s", out / "reference.dump", e)

    plan = run["plan"]
    chunk = cfg["shortening"]["chunk_steps"]
    step_disp = run["wall_speed"] * run["dt"]
    window = wall_force_window_steps(cfg, step_disp)
    total_cm = (plan[-1] * step_disp / scale * 100) if plan else 0.0
    done_steps = sim.step - run["step0"]
    bar = tqdm(total=round(total_cm, 4), unit="cm", desc="shortening (full-size cm)", file=sys.stderr,
               initial=round(done_steps * step_disp / scale * 100, 4),
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.3f}/{total:.3f} cm "
                          "[{elapsed}<{remaining}{postfix}]") if tqdm else None  # tqdm prefixes ", "
    last_ckpt = _time.monotonic()
    t_start = _time.perf_counter()
    rate_t, rate_s = _time.perf_counter(), done_steps
    try:
        while run["next_index"] <= len(plan):
            k = run["next_index"]
            target = plan[k - 1]
            done_steps = sim.step - run["step0"]
            n = min(chunk, target - done_steps)
            if n > 0:
                sim.run(n)
                done_steps += n
                if bar is not None:
                    now = _time.perf_counter()
                    if now - rate_t > 2.0:
                        bar.set_postfix_str(f"{(done_steps - rate_s) / (now - rate_t):.0f} steps/s",
                                            refresh=False)
                        rate_t, rate_s = now, done_steps
                    # absolute position, clipped to the total: summed float increments overshoot it
                    # by rounding and tqdm then warns "clamping frac" at the end
                    done_cm = min(bar.total, done_steps * step_disp / scale * 100)
                    bar.update(max(0.0, done_cm - bar.n))  # tqdm redraws at most every 0.1 s
            if window and n > 0 and done_steps > target - window:
                sample_wall_force(run, sim)
            if done_steps >= target:
                rec = measure(sim, cfg, run, reference)
                if window:
                    rec.update(wall_force_window_record(run, sim, step_disp, scale))
                name = snapshot_name(k)
                rec["file"] = name
                _write_state(out, name, sim, cfg, run["time0"])
                run["metrics"].append(rec)
                run["next_index"] = k + 1
                run["shorten_wall_seconds"] += _time.perf_counter() - t_start
                t_start = _time.perf_counter()
                run["summary"]["shorten_wall_seconds"] = run["shorten_wall_seconds"]
                _write_metrics(out, run)
                _write_bonds(out, sim)
                last_ckpt = _checkpoint(out, sim, run)
                if stop_after_snapshot is not None and k >= stop_after_snapshot:
                    break
            elif _time.monotonic() - last_ckpt > checkpoint_every_s:
                run["shorten_wall_seconds"] += _time.perf_counter() - t_start
                t_start = _time.perf_counter()
                last_ckpt = _checkpoint(out, sim, run)
    finally:
        if bar is not None:
            bar.close()
    return {"run": run["summary"], "snapshots": run["metrics"]}
