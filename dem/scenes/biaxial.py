"""The ``biaxial`` scene: a drained biaxial compression test of one material.

What the sandbox's materials *are*, macroscopically: the peak and residual
friction angles, the cohesion and the dilatancy angle, measured the way a
laboratory measures sand (a biaxial / plane-strain test), from the same engine
parts the sandbox uses (contact law, walls, integrator, local damping, time
step), so a calibrated parameter set means the same thing in both scenes.

Procedure (every number in ``[biaxial]`` of ``dem/defaults.toml``):

1. **Sample**: a jittered-lattice packing (``scene/packing.py``) of the radii of
   ``[scene]`` in a rectangle that compacts to about ``width x height``,
   between four rigid, *frictionless* walls (material ``platen``: friction and
   rolling resistance 0, the particle's own stiffness), no gravity (in a 4 cm
   sample gravity would add ~500 Pa, as much as the confinement).
2. **Isotropic compression** at the confining stress ``sigma3`` with friction
   and rolling resistance switched off (frictionless disks slide into a dense
   pack, as the sandbox is settled), the four walls servo-controlled, at the
   contact stiffness ``prep_kn`` when the material is stiffer (:func:`compaction_kn`);
   that jammed pack is then given the material's own stiffness and the servo
   lets the walls back out to ``sigma3`` (an elastic unloading of the same
   contacts).  Why: the loose pack's wall stress during the compaction is
   mostly collisional and grows with kn at a given wall speed while the
   servo's gain falls as 1 / kn, so compacting at the material's stiffness
   creeps in steps ~ kn (155,480 steps at 100 Pa and kn 2e5, 807,940 at
   1.25e6); the unloading takes a few thousand steps at any kn.  Then the
   material's real friction and rolling resistance are switched on in the pack
   at rest, it is brought to ``sigma3`` again and bonded (``bonds = true``:
   the sandbox's bonds, strength ``scene.cohesion x d_mean``, break stretch
   ``scene.bond_break_stretch``).
3. **Shear**: the top platen moves down at a constant speed ``eps_dot H0``
   (the base is fixed); the lateral walls stay servo-controlled at ``sigma3``.
   The strain rate comes from the inertial number: ``eps_dot =
   target_inertial_number / (2 d_mean sqrt(rho / sigma3))`` (shear rate
   ``gamma_dot = eps1_dot - eps3_dot`` taken as ``2 eps_dot``, pressure as
   ``sigma3``: both conservative); the *measured* ``I = gamma_dot d_mean
   sqrt(rho / p)`` (``p = (sigma1 + sigma3) / 2``, rates from the wall speeds)
   is recorded and its maximum reported.

Servo: every ``servo_every_steps`` steps each controlled wall gets the
velocity ``v = G (sigma_measured - sigma_target)`` (outward when the stress is
too high), ``G = servo_gain d_mean / (kn servo_every_steps dt)``, capped at
``servo_max_speed_ratio`` times the platen speed while shearing (at
``prep_max_wall_speed`` while compacting, where a wall that touches nothing
moves in at that cap).  ``kn / d_mean`` is the stiffness per unit wall length of
one layer of wall contacts; the sample behind it is softer, so the loop is
stable and ``servo_gain`` mostly sets how fast it tracks.  Stresses are the
elastic wall forces (``Simulation.wall_force``) over the current wall lengths
(per metre of thickness): ``sigma1`` the top platen's, ``sigma3`` the mean of
the two lateral walls'.

Measures (:func:`analyse_curve`, :func:`mohr_coulomb_fit`): axial strain
``eps_a = (H0 - H) / H0``; volumetric strain ``eps_vol = (A - A0) / A0`` of the
area between the walls (positive = dilation); the **peak** ``max sigma1/sigma3``
of the ratio smoothed over ``smooth_strain`` of axial strain; the **residual**
the mean ratio at ``eps_a >= residual_from_strain``; friction angles from
``sin phi = (R - 1) / (R + 1)`` (no cohesion: one confining stress) and, with
several confining stresses, the Mohr-Coulomb envelope ``sigma1 = N sigma3 +
2 c sqrt(N)``, ``N = (1 + sin phi) / (1 - sin phi)``, fitted by least squares to
the (sigma3, sigma1) pairs (peak and residual separately); the **dilatancy
angle** ``sin psi = r / (2 + r)`` with ``r`` the steepest ``d eps_vol / d eps_a``
(least-squares slope over ``smooth_strain``) before the peak and up to
``residual_from_strain``.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import sys
import time as _time
from pathlib import Path

import numpy as np

from fem_strain.errors import InputError

from ..materials import Material, MaterialTable
from ..output import write_json, write_toml
from ..simulation import Simulation
from ..state import ParticleState
from ..walls import Wall, WallSet
from .packing import lattice_packing
from .sandbox import SettleError, build_materials, softened, softening_slip

log = logging.getLogger(__name__)

__all__ = ["BiaxialResult", "friction_angle_deg", "ratio_for_angle", "mohr_coulomb_fit", "analyse_curve",
           "prepare_sample", "shear_sample", "biaxial_test", "biaxial_series", "run_biaxial",
           "write_biaxial_outputs", "CURVE_COLUMNS"]

#: columns of ``biaxial_curves.csv`` (one row per record, all confining stresses)
CURVE_COLUMNS = ("sigma3_target_pa", "time_s", "axial_strain", "volumetric_strain", "sigma1_pa", "sigma3_pa",
                 "stress_ratio", "sigma1_base_pa", "width_m", "height_m", "inertial_number",
                 "n_intact_bonds", "step")

_WALLS = ("base", "top", "left", "right")


# ------------------------------------------------------------------ Mohr-Coulomb
def friction_angle_deg(ratio) -> np.ndarray:
    """Friction angle (deg) of a cohesionless material failing at ``sigma1/sigma3 = ratio``."""
    r = np.asarray(ratio, dtype=np.float64)
    return np.degrees(np.arcsin((r - 1.0) / (r + 1.0)))


def ratio_for_angle(phi_deg, sigma3=None, cohesion=0.0):
    """``sigma1 / sigma3`` at failure for friction angle ``phi_deg`` (and cohesion
    ``cohesion`` Pa at confining stress ``sigma3`` Pa)."""
    s = math.sin(math.radians(phi_deg))
    n = (1 + s) / (1 - s)
    if cohesion == 0.0:
        return n
    return n + 2 * cohesion * math.sqrt(n) / np.asarray(sigma3, dtype=np.float64)


def mohr_coulomb_fit(sigma3, sigma1, cohesionless: bool = False) -> dict:
    """Mohr-Coulomb envelope through (sigma3, sigma1) failure pairs (Pa).

    Two or more distinct confining stresses: least-squares line ``sigma1 = N
    sigma3 + q``; ``phi = asin((N - 1) / (N + 1))`` and ``c = q / (2 sqrt N)``.
    One confining stress, or ``cohesionless``: ``c = 0`` and the least-squares
    ``N`` of ``sigma1 = N sigma3`` (``sum s1 s3 / sum s3^2``).  Returns
    ``{"phi_deg", "cohesion_pa", "n_points", "rms_pa"}`` (``rms_pa``: residual
    of the fit).
    """
    s3 = np.asarray(sigma3, dtype=np.float64).ravel()
    s1 = np.asarray(sigma1, dtype=np.float64).ravel()
    if s3.shape != s1.shape or s3.size == 0:
        raise InputError(f"mohr_coulomb_fit: need equal, non-empty sigma3 and sigma1, got "
                         f"{s3.size} and {s1.size} values")
    if not (np.all(np.isfinite(s3)) and np.all(np.isfinite(s1)) and np.all(s3 > 0)):
        raise InputError("mohr_coulomb_fit: stresses must be finite and sigma3 > 0")
    if np.unique(s3).size < 2 or cohesionless:
        n, q = float(np.sum(s1 * s3) / np.sum(s3 * s3)), 0.0
    else:
        n, q = (float(v) for v in np.polyfit(s3, s1, 1))
    if n <= 0:
        raise InputError(f"mohr_coulomb_fit: the envelope slope sigma1/sigma3 is {n:.3g} <= 0")
    phi = float(friction_angle_deg(n))
    c = q / (2.0 * math.sqrt(n))
    rms = float(np.sqrt(np.mean((s1 - (n * s3 + q)) ** 2)))
    return {"phi_deg": phi, "cohesion_pa": float(c), "n_points": int(s3.size), "rms_pa": rms}


def _smooth(x, y, width):
    """Mean of y over a window of x-width ``width`` centred on each point."""
    out = np.empty_like(y)
    lo = np.searchsorted(x, x - width / 2, side="left")
    hi = np.searchsorted(x, x + width / 2, side="right")
    c = np.concatenate([[0.0], np.cumsum(y)])
    out[:] = (c[hi] - c[lo]) / np.maximum(hi - lo, 1)
    return out


def _window_slopes(x, y, width):
    """Least-squares slope dy/dx over a window of x-width ``width`` at each point (nan if < 3 points)."""
    out = np.full(x.shape, np.nan)
    for k in range(x.size):
        m = np.abs(x - x[k]) <= width / 2
        if m.sum() >= 3 and np.ptp(x[m]) > 0:
            out[k] = np.polyfit(x[m], y[m], 1)[0]
    return out


def analyse_curve(axial, ratio, vol, *, residual_from: float, smooth: float) -> dict:
    """Peak, residual and dilatancy of one test (see the module docstring).

    axial, ratio, vol: (K,) axial strain, sigma1/sigma3, volumetric strain
    (dilation positive), axial strain increasing.
    """
    a = np.asarray(axial, np.float64)
    r = np.asarray(ratio, np.float64)
    v = np.asarray(vol, np.float64)
    if a.size < 5:
        raise InputError(f"analyse_curve: need at least 5 records, got {a.size}")
    rs = _smooth(a, r, smooth)
    k = int(np.argmax(rs))
    res = a >= residual_from
    if not res.any():
        raise InputError(f"analyse_curve: the test ended at axial strain {a[-1]:.3g}, before the "
                         f"residual window (>= {residual_from:g})")
    slopes = _window_slopes(a, v, smooth)
    use = (a <= residual_from) & np.isfinite(slopes)
    rate = float(np.max(slopes[use])) if use.any() else float("nan")
    psi = float(np.degrees(np.arcsin(rate / (2.0 + rate)))) if np.isfinite(rate) else float("nan")
    return {"peak_ratio": float(rs[k]), "peak_axial_strain": float(a[k]),
            "peak_phi_deg": float(friction_angle_deg(rs[k])),
            "residual_ratio": float(np.mean(r[res])), "residual_ratio_std": float(np.std(r[res])),
            "residual_phi_deg": float(friction_angle_deg(np.mean(r[res]))),
            "max_dilation_rate": rate, "dilatancy_deg": psi,
            "final_volumetric_strain": float(v[-1])}


# ------------------------------------------------------------------ the sample
@dataclasses.dataclass
class BiaxialResult:
    """One test: the confining stress, the curve (dict of CURVE_COLUMNS arrays),
    its analysis (:func:`analyse_curve`) and run numbers."""

    sigma3: float
    curve: dict
    analysis: dict
    info: dict


def _d_mean(cfg):
    return cfg["scene"]["radius_min"] + cfg["scene"]["radius_max"]


def compaction_kn(cfg: dict, kn: float) -> float:
    """Contact stiffness (N/m) of the frictionless compaction of a material of stiffness ``kn``:
    ``biaxial.prep_kn`` when it is softer (module docstring, step 2), else ``kn`` itself."""
    prep = float(cfg["biaxial"]["prep_kn"])
    return kn if prep <= 0 or prep >= kn else prep


def _tables(cfg, material: str):
    """(frictionless table, real table): index 0 the sample material, 1 the platens."""
    table, index = build_materials(cfg)
    if material not in index or material == "wall":
        raise InputError(f"biaxial.material: no particle material {material!r} "
                         f"(have {sorted(k for k in index if k != 'wall')})")
    m = table.materials[index[material]]
    if not cfg["biaxial"]["bonds"]:
        m = dataclasses.replace(m, bond_normal_strength=0.0, bond_shear_strength=0.0)
    platen = Material(name="platen", density=m.density, kn=math.inf, ks_ratio=m.ks_ratio, friction=0.0,
                      restitution=m.restitution, rolling_friction=0.0)
    real = MaterialTable([m, platen])
    smooth = MaterialTable([dataclasses.replace(m, friction=0.0, rolling_friction=0.0, residual_friction=None), platen])
    return smooth, real


def _soft(smooth: MaterialTable, kn: float) -> MaterialTable:
    """The frictionless table with the sample material's contact stiffness set to ``kn``."""
    return smooth if kn == smooth.materials[0].kn else softened(smooth, kn)


def _walls(x0, x1, y0, y1, reach):
    """Four segment walls; each reaches ``reach`` beyond the corners so the sample
    stays enclosed while the walls move."""
    return WallSet([Wall((x0 - reach, y0), (x1 + reach, y0), 1, name="base"),
                    Wall((x0 - reach, y1), (x1 + reach, y1), 1, name="top"),
                    Wall((x0, y0 - reach), (x0, y1 + reach), 1, name="left"),
                    Wall((x1, y0 - reach), (x1, y1 + reach), 1, name="right")])


def _box(sim):
    p0 = sim.walls.p0
    w = {n: sim.walls.index(n) for n in _WALLS}
    return (float(p0[w["left"], 0]), float(p0[w["right"], 0]), float(p0[w["base"], 1]),
            float(p0[w["top"], 1]))


def _stresses(sim):
    """(sigma_top, sigma_base, sigma_left, sigma_right) Pa, compression positive."""
    x0, x1, y0, y1 = _box(sim)
    width, height = x1 - x0, y1 - y0
    f = sim.wall_forces()
    w = {n: sim.walls.index(n) for n in _WALLS}
    top, base = f[w["top"], 1], -f[w["base"], 1]
    left, right = -f[w["left"], 0], f[w["right"], 0]
    return top / width, base / width, left / height, right / height


class _Servo:
    """Proportional-integral stress control of walls (module docstring)."""

    # outward direction of each wall
    OUT = {"top": (0.0, 1.0), "base": (0.0, -1.0), "left": (-1.0, 0.0), "right": (1.0, 0.0)}

    def __init__(self, sim, cfg, every, gain=None, integral=0.0):
        b = cfg["biaxial"]
        kn = float(sim.materials.kn[1, 0])   # particle against a rigid platen
        self.gain = (b["servo_gain"] if gain is None else gain) * _d_mean(cfg) / (kn * every * sim.dt)
        self.integral = float(integral)      # fraction of the error added to the sum per update
        self.every = every
        self.sum = {}

    def apply(self, sim, walls, measured, target, vmax):
        for name, s in zip(walls, measured):
            e = s - target
            acc = self.sum.get(name, 0.0)
            v = self.gain * (e + acc)
            if abs(v) < vmax or (v > 0) != (e > 0):   # no wind-up against the cap
                self.sum[name] = acc + self.integral * e
            v = float(np.clip(v, -vmax, vmax))
            ox, oy = self.OUT[name]
            sim.set_wall_velocity(name, (v * ox, v * oy))


def _sim(state, table, walls, cfg, rolling):
    en = cfg["engine"]
    return Simulation(state, table, walls, dt_safety=en["dt_safety"], gravity=(0.0, 0.0),
                      local_damping=en["local_damping"], rolling=rolling, softening_slip=softening_slip(cfg))


def _move_isotropic(sim, v):
    """Top wall at vertical speed ``v`` (outward positive), the lateral walls at
    the speeds that give the same strain rate (the sample keeps its aspect
    ratio)."""
    x0, x1, y0, y1 = _box(sim)
    lateral = v * (x1 - x0) / (2.0 * (y1 - y0))
    sim.set_wall_velocity("top", (0.0, v))
    sim.set_wall_velocity("left", (-lateral, 0.0))
    sim.set_wall_velocity("right", (lateral, 0.0))


def _equilibrate(sim, cfg, sigma3, servo, label, vmax, coupled):
    """Servo the top and lateral walls to ``sigma3`` until the stresses are within
    the tolerance and the kinetic energy is small, for ``hold_steps`` in a row.

    ``coupled`` (the frictionless stage): the three walls move together at
    equal strain rates, driven by the mean stress (at the cap while it is below
    a fifth of ``sigma3``), since a frictionless pack is nearly a fluid and would
    take any shape if each wall followed its own stress; the tolerance applies
    to the mean stress.  Otherwise each wall follows its own stress and each
    must be within the tolerance."""
    b = cfg["biaxial"]
    tol = b["stress_tolerance"]
    walls = ("top", "left", "right")
    max_steps = int(b["prep_max_steps"])
    ke_scale = sim.state.n * sigma3 * (2 * float(sim.state.radius.mean())) ** 2
    done = held = 0
    meas, ke = (), float("nan")
    while done < max_steps:
        s = _stresses(sim)
        meas = (s[0], s[2], s[3])
        p = 0.5 * (s[0] + 0.5 * (s[2] + s[3]))
        ok = abs(p - sigma3) <= tol * sigma3 if coupled else all(abs(x - sigma3) <= tol * sigma3 for x in meas)
        ke = sim.kinetic_energy() / ke_scale
        held = held + servo.every if (ok and ke < b["prep_ke_tol"]) else 0
        if held >= b["hold_steps"]:
            break
        if coupled:
            v = -vmax if p < 0.2 * sigma3 else float(np.clip(servo.gain * (p - sigma3), -vmax, vmax))
            _move_isotropic(sim, v)
        else:
            servo.apply(sim, walls, meas, sigma3, vmax)
        sim.run(servo.every)
        done += servo.every
    else:
        raise SettleError(f"biaxial {label}: walls not at sigma3 = {sigma3:g} Pa within "
                          f"{100 * tol:g} % after {done} steps (stresses {[round(float(x), 1) for x in meas]} "
                          f"Pa, KE ratio {ke:.2e}); raise biaxial.prep_max_steps or change servo_gain")
    for name in _WALLS:
        sim.set_wall_velocity(name, (0.0, 0.0))
    return done


def _compacted_key(cfg, sigma3, m: Material):
    """What the frictionless compaction depends on (not friction, rolling or bonds)."""
    b = cfg["biaxial"]
    return (float(sigma3), m.density, m.kn, compaction_kn(cfg, m.kn), m.ks_ratio, m.restitution, b["width"],
            b["height"], b["seed"],
            cfg["scene"]["radius_min"], cfg["scene"]["radius_max"], cfg["engine"]["dt_safety"],
            cfg["engine"]["local_damping"], b["servo_gain"], b["servo_every_steps"], b["stress_tolerance"],
            b["prep_ke_tol"], b["hold_steps"], b["prep_max_wall_speed"])


def prepare_sample(cfg: dict, sigma3: float, material: str | None = None, progress=None,
                   cache: dict | None = None) -> tuple[Simulation, dict]:
    """Steps 1-2 of the module docstring: a dense, bonded sample at ``sigma3`` (Pa)
    with the material's real contact parameters, at rest, walls stopped.

    cache: optional dict kept by the caller; the frictionless compacted state
    is stored in it and reused by later calls with the same density,
    stiffness, restitution, geometry and servo settings (``dem calibrate``
    varies friction and rolling resistance only, so it compacts once per
    confining stress)."""
    b = cfg["biaxial"]
    material = material or b["material"]
    smooth, real = _tables(cfg, material)
    t0 = _time.perf_counter()
    key = _compacted_key(cfg, sigma3, real.materials[0])
    if cache is not None and key in cache:
        state, walls, counts = cache[key]
        state, walls = state.copy(), WallSet.from_dict(walls.to_dict())
    else:
        r0, r1 = cfg["scene"]["radius_min"], cfg["scene"]["radius_max"]
        # the jittered lattice has a solid fraction ~0.51 and the pack ~0.84: each side
        # shrinks to ~0.78 of the loose one
        shrink = 0.78
        w0, h0 = b["width"] / shrink, b["height"] / shrink
        rng = np.random.default_rng(b["seed"])
        pos, radius = lattice_packing((0.0, w0), (0.0, h0), r0, r1, rng)
        state = ParticleState.create(pos, radius, smooth.densities, material=0)
        walls = _walls(0.0, w0, 0.0, h0, reach=0.5 * max(w0, h0))
        kn_c = compaction_kn(cfg, smooth.materials[0].kn)
        sim = _sim(state, _soft(smooth, kn_c), walls, cfg, rolling=False)
        servo = _Servo(sim, cfg, int(b["servo_every_steps"]))
        counts = {"compaction_kn": kn_c,
                  "compaction_steps": _equilibrate(sim, cfg, sigma3, servo, "isotropic compression (frictionless)",
                                                   b["prep_max_wall_speed"], coupled=True),
                  "stiffening_steps": 0}
        if kn_c != smooth.materials[0].kn:
            # the jammed soft pack at the real stiffness: the same contacts carry
            # kn / kn_c times the stress; the servo lets the walls back out to sigma3
            # (elastic unloading, few steps at any kn)
            sim.state.vel[:] = 0.0
            sim.state.omega[:] = 0.0
            sim = _sim(sim.state, smooth, sim.walls, cfg, rolling=False)
            servo = _Servo(sim, cfg, int(b["servo_every_steps"]))
            counts["stiffening_steps"] = _equilibrate(sim, cfg, sigma3, servo, "stiffening (frictionless)",
                                                      b["prep_max_wall_speed"], coupled=True)
        state, walls = sim.state, sim.walls
        if cache is not None:
            cache[key] = (state.copy(), WallSet.from_dict(walls.to_dict()), counts)
    steps1 = counts["compaction_steps"] + counts["stiffening_steps"]
    if progress:
        progress("compacted", steps1)
    state.vel[:] = 0.0
    state.omega[:] = 0.0
    rolling = bool(cfg["engine"]["rolling_resistance"]) and real.mur[0, 0] > 0
    sim2 = _sim(state, real, walls, cfg, rolling=rolling)
    servo = _Servo(sim2, cfg, int(b["servo_every_steps"]))
    steps2 = _equilibrate(sim2, cfg, sigma3, servo, "isotropic compression (friction on)",
                          b["prep_max_wall_speed"], coupled=False)
    bonds = int(sim2.make_bonds()) if real.cohesive[0, 0] else 0
    x0, x1, y0, y1 = _box(sim2)
    solid = float(np.sum(np.pi * sim2.state.radius ** 2) / ((x1 - x0) * (y1 - y0)))
    return sim2, {"particles": int(sim2.state.n), "prepare_steps": steps1 + steps2,
                  "prepare_steps_friction_on": steps2, **counts, "bonds": bonds,
                  "solid_fraction": solid, "contacts_per_particle": sim2.contacts_per_particle(),
                  "width_m": x1 - x0, "height_m": y1 - y0, "dt_s": float(sim2.dt),
                  "prepare_seconds": _time.perf_counter() - t0, "material": material}


def strain_rate(cfg: dict, sigma3: float, material: str) -> float:
    """Axial strain rate (1/s) of the shear stage (module docstring)."""
    rho = cfg["materials"][material]["density"]
    return cfg["biaxial"]["target_inertial_number"] / (2.0 * _d_mean(cfg) * math.sqrt(rho / sigma3))


def shear_sample(sim: Simulation, cfg: dict, sigma3: float, material: str, progress=None) -> dict:
    """Step 3: compress axially to ``biaxial.axial_strain``; returns the curve
    (dict of CURVE_COLUMNS arrays).  ``progress(axial_strain)`` after each record."""
    b = cfg["biaxial"]
    every = int(b["servo_every_steps"])
    servo = _Servo(sim, cfg, every, b["servo_gain"], b["servo_integral"])
    x0, x1, y0, y1 = _box(sim)
    w0, h0 = x1 - x0, y1 - y0
    area0 = w0 * h0
    rate = strain_rate(cfg, sigma3, material)
    v_top = rate * h0
    vmax = b["servo_max_speed_ratio"] * v_top
    rho = cfg["materials"][material]["density"]
    d = _d_mean(cfg)
    sim.set_wall_velocity("top", (0.0, -v_top))
    sim.set_local_damping(cfg["engine"]["loading_local_damping"])
    rows = {c: [] for c in CURVE_COLUMNS}
    next_rec = 0.0
    # the same servo law as during preparation, lateral walls only; the
    # velocities applied over the last chunk give the strain rates of I
    while True:
        x0, x1, y0, y1 = _box(sim)
        w, h = x1 - x0, y1 - y0
        axial = (h0 - h) / h0
        st, sb, sl, sr = _stresses(sim)
        if axial >= next_rec - 1e-12:
            s3 = 0.5 * (sl + sr)
            vals = (sigma3, sim.time, axial, (w * h - area0) / area0, st, s3, st / s3 if s3 > 0 else np.nan,
                    sb, w, h, np.nan, sim.bonds.n_intact if sim.bonds is not None else 0, sim.step)
            for c, v in zip(CURVE_COLUMNS, vals):
                rows[c].append(v)
            if progress:
                progress(axial)
            next_rec += b["record_every_strain"]
            if axial >= b["axial_strain"] - 1e-12:
                break
        servo.apply(sim, ("left", "right"), (sl, sr), sigma3, vmax)
        sim.run(every)
    for name in _WALLS:
        sim.set_wall_velocity(name, (0.0, 0.0))
    curve = {c: np.asarray(v, dtype=np.int64 if c in ("n_intact_bonds", "step") else np.float64)
             for c, v in rows.items()}
    # I = gamma_dot d sqrt(rho / p): gamma_dot = eps1_dot - eps3_dot from the
    # record-to-record changes of the sample's height and width (not the servo's
    # instantaneous wall speeds), p = (sigma1 + sigma3) / 2
    t = curve["time_s"]
    if t.size >= 2:
        gamma = -np.gradient(np.log(curve["height_m"]), t) + np.gradient(np.log(curve["width_m"]), t)
        p = 0.5 * (curve["sigma1_pa"] + curve["sigma3_pa"])
        with np.errstate(invalid="ignore", divide="ignore"):
            curve["inertial_number"] = np.where(p > 0, np.abs(gamma) * d * np.sqrt(rho / np.abs(p)), np.nan)
    return curve


def biaxial_test(cfg: dict, sigma3: float, material: str | None = None, progress=None,
                 cache: dict | None = None) -> BiaxialResult:
    """One biaxial test of ``material`` (default ``biaxial.material``) at ``sigma3`` Pa
    (``cache``: see :func:`prepare_sample`)."""
    b = cfg["biaxial"]
    material = material or b["material"]
    if not sigma3 > 0:
        raise InputError(f"biaxial: the confining stress must be > 0 Pa, got {sigma3!r}")
    sim, info = prepare_sample(cfg, sigma3, material, cache=cache)
    t0 = _time.perf_counter()
    step0 = sim.step
    curve = shear_sample(sim, cfg, sigma3, material, progress)
    info["shear_steps"] = int(sim.step - step0)
    info["shear_seconds"] = _time.perf_counter() - t0
    info["axial_strain_rate_per_s"] = strain_rate(cfg, sigma3, material)
    i = curve["inertial_number"]
    info["inertial_number_max"] = float(np.nanmax(i))
    info["inertial_number_median"] = float(np.nanmedian(i))
    s3 = curve["sigma3_pa"][1:]
    info["sigma3_max_rel_error"] = float(np.max(np.abs(s3 - sigma3)) / sigma3)
    info["sigma3_mean_rel_error"] = float(np.mean(np.abs(s3 - sigma3)) / sigma3)
    ana = analyse_curve(curve["axial_strain"], curve["stress_ratio"], curve["volumetric_strain"],
                        residual_from=b["residual_from_strain"], smooth=b["smooth_strain"])
    ana["peak_sigma1_pa"] = ana["peak_ratio"] * sigma3
    ana["residual_sigma1_pa"] = ana["residual_ratio"] * sigma3
    return BiaxialResult(float(sigma3), curve, ana, info)


def summarize(results, cfg: dict, material: str) -> dict:
    """Envelopes (peak, residual) and the per-test table of a series of tests."""
    s3 = [r.sigma3 for r in results]
    out = {"material": material, "date": _time.strftime("%Y-%m-%d", _time.gmtime()),
           "contact": {k: cfg["materials"][material].get(k) for k in ("friction", "rolling_friction", "kn")},
           "cohesion_bonds_pa": cfg["scene"]["cohesion"] if cfg["biaxial"]["bonds"] else 0.0,
           "bond_break_stretch": cfg["scene"]["bond_break_stretch"],
           "target_inertial_number": cfg["biaxial"]["target_inertial_number"],
           "peak": mohr_coulomb_fit(s3, [r.analysis["peak_sigma1_pa"] for r in results]),
           "residual": mohr_coulomb_fit(s3, [r.analysis["residual_sigma1_pa"] for r in results]),
           # the residual is reached after the bonds broke: its envelope through the origin
           # (the free-cohesion fit of three noisy residuals swings by several degrees)
           "residual_cohesionless": mohr_coulomb_fit(s3, [r.analysis["residual_sigma1_pa"] for r in results],
                                                     cohesionless=True),
           "dilatancy_deg_mean": float(np.nanmean([r.analysis["dilatancy_deg"] for r in results])),
           "tests": [{"sigma3_pa": r.sigma3, **r.analysis, **r.info} for r in results]}
    out["peak_phi_deg_mean_no_cohesion"] = float(np.mean([r.analysis["peak_phi_deg"] for r in results]))
    out["residual_phi_deg_mean_no_cohesion"] = float(np.mean([r.analysis["residual_phi_deg"] for r in results]))
    return out


def biaxial_series(cfg: dict, material: str | None = None, sigma3_list=None, progress=None,
                   cache: dict | None = None):
    """Tests at each confining stress (default ``biaxial.confining_stresses``);
    returns (results, summary).  ``progress(k, sigma3, axial_strain)``; ``cache``:
    see :func:`prepare_sample`."""
    material = material or cfg["biaxial"]["material"]
    sigma3_list = list(cfg["biaxial"]["confining_stresses"] if sigma3_list is None else sigma3_list)
    results = []
    for k, s3 in enumerate(sigma3_list):
        cb = (lambda a, k=k, s3=s3: progress(k, s3, a)) if progress else None
        results.append(biaxial_test(cfg, float(s3), material, cb, cache))
        log.info("biaxial %s sigma3 %g Pa: peak %.1f deg, residual %.1f deg", material, s3,
                 results[-1].analysis["peak_phi_deg"], results[-1].analysis["residual_phi_deg"])
    return results, summarize(results, cfg, material)


# ------------------------------------------------------------------ outputs
def write_curves_csv(path, results) -> None:
    from fem_strain import atomic_open
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(",".join(CURVE_COLUMNS) + "\n")
        for r in results:
            for k in range(len(r.curve["axial_strain"])):
                fh.write(",".join(repr(int(r.curve[c][k])) if c in ("n_intact_bonds", "step")
                                  else f"{float(r.curve[c][k]):.9g}" for c in CURVE_COLUMNS) + "\n")


def plot_biaxial(path, results, summary, title=None) -> None:
    """Stress ratio and volumetric strain against axial strain, one line per sigma3 (PNG, atomic)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fem_strain import atomic_path
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 7.2), sharex=True)
    for r in results:
        c = r.curve
        lab = (f"σ3 = {r.sigma3:g} Pa: peak {r.analysis['peak_phi_deg']:.1f}°, "
               f"residual {r.analysis['residual_phi_deg']:.1f}°")
        ax1.plot(100 * c["axial_strain"], c["stress_ratio"], lw=1, label=lab)
        ax2.plot(100 * c["axial_strain"], 100 * c["volumetric_strain"], lw=1,
                 label=f"σ3 = {r.sigma3:g} Pa: ψ = {r.analysis['dilatancy_deg']:.1f}°")
    pk, rs = summary["peak"], summary.get("residual_cohesionless", summary["residual"])
    ax1.set_ylabel("σ1 / σ3")
    ax1.set_title(title or (f"{summary['material']}: envelope peak φ {pk['phi_deg']:.1f}° c {pk['cohesion_pa']:.1f} Pa, "
                            f"residual φ {rs['phi_deg']:.1f}° (c = 0)"), fontsize=9)
    ax1.legend(fontsize=7)
    ax1.grid(alpha=0.3)
    ax2.set_xlabel("axial strain (%)")
    ax2.set_ylabel("volumetric strain (%, dilation +)")
    ax2.legend(fontsize=7)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def write_biaxial_outputs(out, results, summary, prefix="biaxial") -> None:
    out = Path(out)
    write_curves_csv(out / f"{prefix}_curves.csv", results)
    write_json(out / f"{prefix}.json", summary)
    plot_biaxial(out / f"{prefix}.png", results, summary)


CONFIG_HEADER = ("Exact configuration of this run (dem run biaxial). Re-run with\n"
                 "  dem run biaxial --config config.toml --out NEWDIR")


def run_biaxial(out, cfg: dict, *, progress: bool = True, sigma3_list=None) -> dict:
    """``dem run biaxial``: the series of tests into folder ``out`` (config.toml,
    biaxial_curves.csv, biaxial.json, biaxial.png); returns the summary."""
    out = Path(out)
    if (out / "biaxial.json").exists() or (out / "metrics.json").exists():
        raise InputError(f"{out} already holds a run; use another --out")
    out.mkdir(parents=True, exist_ok=True)
    write_toml(out / "config.toml", cfg, CONFIG_HEADER)
    sigma3_list = list(cfg["biaxial"]["confining_stresses"] if sigma3_list is None else sigma3_list)
    bar = None
    cb = None
    if progress:
        from tqdm import tqdm
        total = cfg["biaxial"]["axial_strain"] * 100 * len(sigma3_list)
        bar = tqdm(total=round(total, 3), unit="% strain", desc="biaxial", file=sys.stderr,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]")
        seen = {"k": -1, "a": 0.0}

        def cb(k, s3, a):
            if k != seen["k"]:
                seen.update(k=k, a=0.0)
                bar.set_description(f"biaxial σ3 {s3:g} Pa", refresh=False)
            bar.update(100 * (a - seen["a"]))
            seen["a"] = a
    try:
        results, summary = biaxial_series(cfg, None, sigma3_list, cb)
    finally:
        if bar is not None:
            bar.close()
    write_biaxial_outputs(out, results, summary)
    return summary
