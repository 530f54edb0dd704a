"""The sandbox shortening experiment (GeoMod2004; Schreurs et al. 2006, Buiter et al. 2006;
the paper's Fig. 6): generation, settling, layering, trimming, bonding, shortening.

Geometry (full size, ``scene.scale = 1``; DESIGN.md section 7)
----------------------------------------------------------------
Box 35 cm long (x), fixed back wall at x = 0, mobile wall at x = 35 cm moving
toward x = 0, base y = 0.  Seven 0.5 cm bands from the base: sand, glass
microbeads (the decollement, lower friction), sand, sand, coloured sand
(band 4), sand, sand (3.5 cm); a sand wedge 10 cm long with a 10 deg surface
slope against the mobile wall (5.26 cm high at the wall).  Each particle has a
``layer`` index, ``floor(y / 0.5 cm)`` of its centre in the settled reference
(bands 7+ are the wedge), and a material (``type`` = material index + 1 in the
dumps: 1 sand, 2 microbeads).  Radii uniform in 0.3-0.6 mm: about 16,000
disks at full size (the paper had 17,154).

Scale
-----
``scene.scale`` multiplies the box length, the band thickness, the wedge
length, the shortening and the snapshot interval; particle radii do not
change.  So ``scale = 0.25`` is an 8.75 cm box, 0.875 cm of layers in bands of
1.25 mm (about 1.4 grain diameters), ~1/16 of the particles; the numbers of
grains across a band and a wedge are then too small for faithful fault
geometry (it is a demo and test size).  Shortening and snapshot intervals are
given in *full-size-equivalent* metres: ``--shortening 0.02`` moves the wall
``0.02 * scale`` and is comparable with the paper's 2 cm stage (same fraction
of the box and of the layer stack).  ``metrics.json`` reports both
(``shortening_m`` full-size equivalent, ``wall_displacement_m`` actual).

Generation (seeded, reproducible; :func:`build_reference`)
------------------------------------------------------------
1. Loose packing: jittered hexagonal lattice (:mod:`dem.scenes.packing`, no
   overlaps by construction) in columns of height ``(surface(x) + margin) /
   compaction``, the margin being ``settle.margin_diameters`` largest
   diameters.  All particles are sand in this stage.
2. Settling under gravity with walls (base, back, mobile) and local damping,
   until the kinetic energy is negligible: mean KE per particle
   ``/ (m_mean g d_mean) < settle.ke_tol`` (1e-6) **and** max speed
   ``/ sqrt(g d_mean) < settle.vmax_tol`` (1e-3), checked every
   ``settle.check_every_steps``; not reached within ``settle.max_time``
   simulated seconds -> :class:`SettleError`.  With ``settle.frictionless_first``
   (the default) this stage is a flat fill without friction or rolling
   resistance, resting by ``settle.frictionless_ke_tol`` / ``frictionless_vmax_tol``,
   at the softer stiffness ``settle.frictionless_kn`` when set (then stiffened
   to the materials' own and rested again: stage "1b"); :func:`build_reference`.
3. Trimming: particles whose centre lies above the target surface (flat
   3.5 cm top plus the 10 deg wedge) are removed.
4. Layering: ``layer = floor(y / band)``, material from
   ``scene.band_materials[layer]`` (sand above the stack).
5. Settling again (same criterion) with the final materials, then bonds
   between touching particles (gap < 1 % of the smaller radius) of cohesive
   materials, at their rest length (no force): the *reference* state
   (``reference.dump``).

Cohesion -> bond strength
-------------------------
A plane through the packing crosses about one contact per mean grain
diameter, so a macroscopic cohesion ``c`` (Pa) is carried by contact bonds of
normal and shear strength ``c * d_mean`` (N per metre of thickness): 10 Pa x
0.9 mm = 9e-3 N/m.  For comparison the contact forces at mid-depth of the
layer stack are ``~ rho g (h/2) d_mean ~ 0.2 N/m``: the bonds (like the
cohesion in the experiment) are weak against friction and break early in a
shear zone, which is what makes the broken-bond map outline the faults.

Micro-parameters and calibration
--------------------------------
Normal stiffness ``kn = 1.25e6 N/m`` per material since 2026-12-24 (pair:
springs in series, 6.25e5 N/m between two grains; a rigid wall gives the
grain's 1.25e6), ``ks = 0.5 kn``; the time step is ``0.2 sqrt(m_min / k_max)
~ 3.66e-6 s``.  The stated criterion (mean overlap under the wedge <= 1e-3 of
a radius on the full-size dense reference; ``run.kn_for_overlap_criterion``
records the stiffness that would meet it, overlap ~ 1 / kn) is met: 0.908e-3
to 0.943e-3 for seeds 1-3 (the former default 2e5 gave 5.7e-3 under the
wedge, 5.5e-3 over all contacts).  Friction and rolling resistance are
calibrated at this stiffness on the biaxial test (README, "Calibration").
Disks without rolling resistance cannot reach a 36 deg friction angle (2D
disks roll); the rolling resistance stands for the angularity of sand grains.
Walls and base: friction tan 19 deg = 0.344 and rolling resistance 0.15
(without it a disk can roll along the base for ever and the packing never
comes to rest).

Calibration check actually run (:func:`repose_angle`: 600 particles of one
material poured as a column 20 diameters wide against the back wall onto the
rough base, settled by the criterion above; slope = least-squares fit of the
heap surface between 20 % and 80 % of its height):

=============  ========  =======  ===========  ================================
material       friction  rolling  repose angle target (Schreurs et al. 2006)
=============  ========  =======  ===========  ================================
sand           0.55      0.15     33.0 deg     36 deg peak, 31 deg stable
microbeads     0.20      0.02     16.6 deg     (first try: too low)
microbeads     0.30      0.05     21.2 deg     22 deg peak, 21 deg stable
=============  ========  =======  ===========  ================================

(``python -c "from dem.scenes import sandbox; print(sandbox.repose_angle())"``;
~40 s.)  A heap's repose angle is close to the friction angle at critical
state, so the sand sits between the benchmark's stable and peak angles and
the beads at their stable angle.  Not calibrated: the peak-to-stable
softening (a biaxial test would be needed) and the stiffness, which only has
to keep overlaps small.

Measured (defaults, seed 1, full size, dense packing: 16,964 disks, 35,225
bonds, bulk solid fraction 0.849, 3.89 contacts per particle;
``dem run sandbox --out DIR``; persistent thrusts, see dem/scenes/run.py)
-------------------------------------------------------------------------
=============  =========  ==========  ====================  ===================
shortening     slope      wedge       forward thrusts       paper (PFC2D)
=============  =========  ==========  ====================  ===================
2 cm           8.6 deg    11.2 cm     0 (1 single-snapshot)  15 deg, pop-up 8 cm
6 cm           12.5 deg   18.7 cm     2, 2.3 cm apart        21 deg
10 cm          11.7 deg   16.6 cm     2, 7.8 cm apart        18 deg, 4, ~3 cm
=============  =========  ==========  ====================  ===================

(wedge = mobile wall minus toe.)  A raised block 4-9 cm from the wall is
visible at 2 cm and detected as a pop-up from 3 cm on; at 10 cm there are two
pop-ups (4.4 and 11.8 cm from the wall) and two back thrusts.  The slope stays
below the PFC2D one and near the continuum codes' (Buiter et al. 2006,
12-14 deg); the wall force implies an effective friction of 25-29 deg.  The
former loose packing (solid fraction 0.775) gave 10.8 / 10.2 / 12.0 deg.
Details, figures and what is missing: README, "Reproducing An & So (2021)".

Quasi-static shortening
-----------------------
Wall speed ``shortening.wall_speed`` (m/s) or ``"auto"``: chosen so that the
inertial number ``I = gamma_dot d sqrt(rho / P)`` equals
``shortening.target_inertial_number`` (1e-3) with ``gamma_dot = v / h``, ``h``
the initial wedge height at the wall and ``P = phi rho g h / 2`` (phi the
measured solid fraction of the reference) -- :func:`dem.analysis.inertial_number`.
The paper moved its wall 1.07e-6 m per step; here it is ``v dt`` (reported).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time as _time
from dataclasses import dataclass

import numpy as np

from fem_strain.errors import InputError

from .. import analysis
from ..materials import Material, MaterialTable
from ..simulation import Simulation
from ..state import ParticleState
from ..walls import Wall, WallSet
from .config import PACKING_MARGIN_RADII, load_config
from .packing import columns_packing

log = logging.getLogger(__name__)

__all__ = ["SettleError", "Geometry", "geometry", "build_materials", "build_reference",
           "settle", "trim_and_layer", "CALIBRATION_NOTE"]

CALIBRATION_NOTE = ("biaxial test (dem calibrate, dem/defaults.toml): sand peak 35.9 deg, residual "
                    "31.9 deg (targets 36 / 31); before it, the heap repose angle (repose_angle, 600 "
                    "particles) of the former sand parameters: 33.0 deg")


class SettleError(RuntimeError):
    """The packing did not come to rest within the configured simulated time."""


@dataclass(frozen=True)
class Geometry:
    """Scaled lengths of the scene (m)."""

    length: float          # box length
    band: float            # band (layer) thickness
    n_bands: int           # bands of the flat stack
    stack: float           # flat stack height (n_bands * band)
    wedge_length: float
    slope_deg: float
    r_min: float
    r_max: float

    @property
    def wedge_height(self) -> float:
        """Total height at the mobile wall (stack + wedge)."""
        return self.stack + self.wedge_length * math.tan(math.radians(self.slope_deg))

    def surface(self, x):
        """Target top surface y(x) (m): flat stack, then the wedge rising to the wall."""
        x = np.asarray(x, dtype=np.float64)
        return self.stack + np.clip(x - (self.length - self.wedge_length), 0.0, None) * \
            math.tan(math.radians(self.slope_deg))


def geometry(cfg: dict) -> Geometry:
    sc = cfg["scene"]
    s = sc["scale"]
    nb = len(sc["band_materials"])
    return Geometry(sc["box_length"] * s, sc["layer_thickness"] * s, nb,
                    nb * sc["layer_thickness"] * s, sc["wedge_length"] * s,
                    sc["wedge_slope_deg"], sc["radius_min"], sc["radius_max"])


def build_materials(cfg: dict) -> tuple[MaterialTable, dict]:
    """Material table from ``cfg["materials"]`` (in file order) and name -> index.

    Particle materials get bond strengths ``cohesion * d_mean`` (N/m) unless
    set explicitly; the ``wall`` material gets none.  With
    ``scene.bond_break_stretch = e > 0`` the bond springs are made soft enough
    that a bond reaches its strength, and breaks, at a stretch (or shear
    displacement) of ``e * d_mean``: pair bond stiffness ``strength / (e d_mean)``
    in both directions (material ``bond_kn`` twice that: springs in series), so
    the cohesion is lost over a fault-scale displacement instead of
    ``strength / kn`` (1e-4 d_mean with the contacts' own stiffness, the
    default ``e = 0``).  Explicit ``bond_kn`` / ``bond_ks_ratio`` win.
    """
    d_mean = cfg["scene"]["radius_min"] + cfg["scene"]["radius_max"]
    strength = cfg["scene"]["cohesion"] * d_mean
    stretch = cfg["scene"].get("bond_break_stretch", 0.0)
    mats, index = [], {}
    for name, props in cfg["materials"].items():
        p = dict(props)
        if name != "wall":
            p.setdefault("bond_normal_strength", strength)
            p.setdefault("bond_shear_strength", strength)
            if stretch > 0 and p["bond_normal_strength"] > 0:
                p.setdefault("bond_kn", 2.0 * p["bond_normal_strength"] / (stretch * d_mean))
                p.setdefault("bond_ks_ratio", p["bond_shear_strength"] / p["bond_normal_strength"])
        try:
            mats.append(Material(name=name, **p))
        except (TypeError, ValueError) as e:
            raise InputError(f"materials.{name}: {e}") from None
        index[name] = len(mats) - 1
    return MaterialTable(mats), index


def _walls(geo: Geometry, height: float, wall_mat: int) -> WallSet:
    return WallSet([Wall((0.0, 0.0), (geo.length, 0.0), wall_mat, name="base"),
                    Wall((0.0, 0.0), (0.0, height), wall_mat, name="back"),
                    Wall((geo.length, 0.0), (geo.length, height), wall_mat, name="mobile")])


def softening_slip(cfg: dict) -> float:
    """Slip scale (m) of slip-softening friction: ``engine.friction_softening_slip x d_mean``."""
    return cfg["engine"]["friction_softening_slip"] * (cfg["scene"]["radius_min"] + cfg["scene"]["radius_max"])


def _sim(state, table, walls, cfg, rolling=None) -> Simulation:
    en = cfg["engine"]
    return Simulation(state, table, walls, dt_safety=en["dt_safety"],
                      gravity=(0.0, -en["gravity"]), local_damping=en["local_damping"],
                      rolling=bool(en["rolling_resistance"]) if rolling is None else rolling,
                      softening_slip=softening_slip(cfg))


def settle(sim: Simulation, cfg: dict, label: str = "settling", progress=None,
           ke_tol: float | None = None, vmax_tol: float | None = None, min_steps: int = 0) -> int:
    """Run until at rest (criterion in the module docstring); returns the steps taken.

    progress: optional callable ``progress(steps_done, ke_ratio, vmax_ratio)``;
    ke_tol, vmax_tol: override ``settle.ke_tol`` / ``settle.vmax_tol``;
    min_steps: the criterion counts only from this many steps on.
    """
    st = dict(cfg["settle"])
    if ke_tol is not None:
        st["ke_tol"] = ke_tol
    if vmax_tol is not None:
        st["vmax_tol"] = vmax_tol
    g = cfg["engine"]["gravity"] or 9.81
    d_mean = 2.0 * float(sim.state.radius.mean())
    m_mean = float(sim.state.mass.mean())
    ke_scale = sim.state.n * m_mean * g * d_mean
    v_scale = math.sqrt(g * d_mean)
    max_steps = int(math.ceil(st["max_time"] / sim.dt))
    every = st["check_every_steps"]
    done = 0
    while True:
        sim.run(every)
        done += every
        ke = sim.kinetic_energy() / ke_scale
        vmax = float(np.sqrt(np.max(np.einsum("ij,ij->i", sim.state.vel, sim.state.vel)))) / v_scale
        if progress is not None:
            progress(done, ke, vmax)
        if ke < st["ke_tol"] and vmax < st["vmax_tol"] and done >= min_steps:
            log.info("%s: at rest after %d steps (KE ratio %.2e, vmax ratio %.2e)", label, done, ke, vmax)
            return done
        if done >= max_steps:
            raise SettleError(
                f"{label}: not at rest after {done} steps ({done * sim.dt:.3g} s simulated): "
                f"KE per particle / (m g d) = {ke:.3g} (needs < {st['ke_tol']:g}), "
                f"max |v| / sqrt(g d) = {vmax:.3g} (needs < {st['vmax_tol']:g}); "
                f"raise settle.max_time or loosen settle.ke_tol / settle.vmax_tol")


def trim_and_layer(pos, radius, geo: Geometry, cfg: dict, index: dict):
    """Mask of particles to keep (centre below the target surface, inside the box),
    their layer index and material index.  pos (N, 2) m."""
    keep = (pos[:, 1] <= geo.surface(pos[:, 0])) & (pos[:, 0] > 0) & (pos[:, 0] < geo.length) \
        & (pos[:, 1] > 0)
    layer = np.floor(pos[:, 1] / geo.band).astype(np.int64)
    layer = np.clip(layer, 0, None)
    bands = np.array([index[b] for b in cfg["scene"]["band_materials"]], dtype=np.int32)
    material = np.where(layer < geo.n_bands, bands[np.minimum(layer, geo.n_bands - 1)], index["sand"])
    return keep, layer, material.astype(np.int32)


def frictionless(table: MaterialTable) -> MaterialTable:
    """The same materials without friction and rolling resistance (dense settling)."""
    return MaterialTable([dataclasses.replace(m, friction=0.0, rolling_friction=0.0, residual_friction=None) for m in table.materials])


def settle_kn(cfg: dict, table: MaterialTable) -> float | None:
    """Contact stiffness (N/m) of the frictionless settling stage: ``settle.frictionless_kn`` when it
    is softer than every particle material, else None (the materials' own stiffness)."""
    kn = float(cfg["settle"].get("frictionless_kn", 0.0))
    stiff = [m.kn for m in table.materials if math.isfinite(m.kn)]
    return kn if kn > 0 and stiff and kn < min(stiff) else None


def softened(table: MaterialTable, kn: float) -> MaterialTable:
    """The same materials with every particle material's normal stiffness set to ``kn``; rigid ones
    (kn = inf: walls and platens, whose contacts take the particle's stiffness) unchanged.  Bonds
    take their stiffness when they are made, so make them at the real stiffness."""
    return MaterialTable([m if math.isinf(m.kn) else dataclasses.replace(m, kn=kn) for m in table.materials])


def packing_window(geo: Geometry) -> tuple[tuple[float, float], tuple[float, float]]:
    """Bulk window of the flat layer stack where the packing is measured: the whole
    box length and stack height, minus two largest diameters from the walls,
    the base and the stack top (so wall and free-surface layering is excluded).  It is empty below
    scale 0.137 at the default sizes and thinner than a grain below 0.172, where validate_config refuses
    the automatic wall speed (which needs the solid fraction)."""
    m = PACKING_MARGIN_RADII * geo.r_max
    return (m, geo.length - m), (m, geo.stack - m)


def measure_packing(sim: Simulation, geo: Geometry) -> dict:
    """Solid fraction and contacts per particle of the settled pack.

    ``solid_fraction``: area of the disks whose centre lies in
    :func:`packing_window` over the window's area (disks crossing the window's
    edge are counted whole on one side and missing on the other: unbiased on
    average); ``contacts_per_particle``: mean particle-particle contacts
    (overlap > 0) of the particles centred in the window, walls excluded, rattlers
    included; ``contacts_per_particle_all``: the same over every particle
    (surface grains have fewer).  ``solid_fraction_nominal``: disk area over the
    area under the target surface (the whole scene).
    """
    st = sim.state
    (x0, x1), (y0, y1) = packing_window(geo)
    inside = (st.pos[:, 0] >= x0) & (st.pos[:, 0] < x1) & (st.pos[:, 1] >= y0) & (st.pos[:, 1] < y1)
    counts = sim.contact_counts()
    window_area = max(x1 - x0, 0.0) * max(y1 - y0, 0.0)
    xs = np.linspace(0, geo.length, 2001)
    area = float(np.trapezoid(geo.surface(xs), xs))
    return {"solid_fraction": (float(np.sum(np.pi * st.radius[inside] ** 2) / window_area)
                               if window_area > 0 else float("nan")),
            "contacts_per_particle": float(counts[inside].mean()) if inside.any() else float("nan"),
            "contacts_per_particle_all": float(counts.mean()) if st.n else float("nan"),
            "solid_fraction_nominal": float(np.sum(np.pi * st.radius ** 2) / area),
            "packing_window_m": [[x0, x1], [y0, y1]]}


def build_reference(cfg: dict, progress=None) -> tuple[Simulation, dict]:
    """Generate the settled, layered, trimmed and bonded reference state.

    With ``settle.frictionless_first`` (the default) the loose packing is a flat
    fill up to the wedge's top (plus the margin) and settles without friction
    or rolling resistance (frictionless disks slide into a dense pack, solid
    fraction ~0.84, instead of locking at ~0.78), is trimmed to the target
    surface, and then settles again with the real materials: the friction is
    switched on in a pack already at rest, so it keeps its density.  A
    frictionless fill cannot hold a slope, hence the flat fill (about 1.5 times
    the final particles in the first stage).  Without it: columns of the target
    profile settled with friction (the former procedure, solid fraction ~0.78).

    Returns the Simulation (mobile wall still at rest) and an info dict
    (particle count, steps, solid fraction, contacts, number of bonds, times).
    ``progress(stage, steps, ke_ratio, vmax_ratio)`` is called while settling.
    """
    geo = geometry(cfg)
    table, index = build_materials(cfg)
    dense = bool(cfg["settle"]["frictionless_first"])
    rng = np.random.default_rng(cfg["scene"]["seed"])
    margin = cfg["settle"]["margin_diameters"] * 2 * geo.r_max
    fill = (lambda x: np.full(np.shape(x), geo.wedge_height)) if dense else geo.surface
    pos, radius = columns_packing(geo.length, fill, geo.r_min, geo.r_max, rng,
                                  compaction=cfg["settle"]["compaction"], margin=margin)
    wall_h = float(pos[:, 1].max() + 4 * geo.r_max)
    stage1 = frictionless(table) if dense else table
    kn_soft = settle_kn(cfg, stage1) if dense else None
    state = ParticleState.create(pos, radius, stage1.densities, material=index["sand"],
                                 attrs={"layer": np.zeros(len(pos), np.int64)})
    info = {"particles_loose": int(len(pos)), "frictionless_first": dense}
    t0 = _time.perf_counter()
    sim = _sim(state, softened(stage1, kn_soft) if kn_soft else stage1, _walls(geo, wall_h, index["wall"]), cfg,
               rolling=False if dense else None)
    cb = (lambda s, k, v: progress("settling", s, k, v)) if progress else None
    if dense:
        # frictionless disks creep for a long time in small avalanches after the
        # pack is already dense: stop at the looser criterion, the frictional
        # settling of stage 2 freezes the rest
        info["settle_steps_1"] = settle(sim, cfg, "settling (loose packing, frictionless)", cb,
                                        ke_tol=cfg["settle"]["frictionless_ke_tol"],
                                        vmax_tol=cfg["settle"]["frictionless_vmax_tol"])
        info["settle_kn_frictionless"] = kn_soft
        info["settle_steps_stiffening"] = 0
        if kn_soft:
            # the soft pack at the real stiffness: the same overlaps carry kn / kn_soft
            # times the force, so it unloads elastically (the fill rises by the overlaps
            # it gives back) and rests again; still frictionless, so nothing locks in
            # the soft pack's deeper overlaps
            sim.state.vel[:] = 0.0
            sim.state.omega[:] = 0.0
            sim = _sim(sim.state, stage1, sim.walls, cfg, rolling=False)
            cb = (lambda s, k, v: progress("settling (stiffening)", s, k, v)) if progress else None
            # the loose rest criterion is met right after the jump of the contact forces has been
            # damped, while a shallow pack still floats apart (quarter scale: 1.9 contacts per
            # particle at 1,000 steps); it counts only once the pack has had time to close again
            info["settle_steps_stiffening"] = settle(
                sim, cfg, "settling (stiffening, frictionless)", cb,
                ke_tol=cfg["settle"]["frictionless_ke_tol"], vmax_tol=cfg["settle"]["frictionless_vmax_tol"],
                min_steps=math.ceil(cfg["settle"]["stiffening_min_time"] / sim.dt))
    else:
        info["settle_steps_1"] = settle(sim, cfg, "settling (loose packing)", cb)

    # trim, layer, assign materials; new state (the final materials change masses)
    st = sim.state
    keep, layer, material = trim_and_layer(st.pos, st.radius, geo, cfg, index)
    # a column that settled below the target surface would leave a hole: say so
    _, settled_top = analysis.surface_profile(st.pos, st.radius, bin_width=4 * geo.r_max,
                                              x_range=(0.0, geo.length))
    xs = np.arange(len(settled_top)) * 4 * geo.r_max + 2 * geo.r_max
    deficit = geo.surface(xs) - settled_top
    if np.nanmax(deficit) > 2 * geo.r_max:
        log.warning("settled packing is up to %.3g mm below the target surface (settle.compaction %g); "
                    "a lower settle.compaction fills it (the frictionless fill settles to 0.600-0.606 "
                    "at full size, hence the default 0.59)",
                    1e3 * float(np.nanmax(deficit)), cfg["settle"]["compaction"])
    pos = st.pos[keep]
    order = np.lexsort((pos[:, 1], pos[:, 0]))  # ids by x then y: deterministic and readable
    sel = np.flatnonzero(keep)[order]
    state2 = ParticleState.create(st.pos[sel], st.radius[sel], table.densities,
                                  material=material[sel], ids=np.arange(sel.size),
                                  attrs={"layer": layer[sel]})
    sim = _sim(state2, table, _walls(geo, wall_h, index["wall"]), cfg)
    cb = (lambda s, k, v: progress("settling (trimmed)", s, k, v)) if progress else None
    info["settle_steps_2"] = settle(sim, cfg, "settling (trimmed, final materials)", cb)
    # bonds last: made at rest length in a packing at rest, they carry no force,
    # so none breaks before the wall moves (bonding before this settling broke
    # ~90 % of them while the trimmed packing relaxed)
    info["bonds"] = int(sim.make_bonds())
    info["settle_seconds"] = _time.perf_counter() - t0
    info["particles"] = int(sim.state.n)
    info.update(measure_packing(sim, geo))
    info["dt"] = float(sim.dt)
    return sim, info


def auto_wall_speed(cfg: dict, solid_fraction: float) -> float:
    """Wall speed (m/s) giving ``shortening.target_inertial_number`` (module docstring)."""
    ws = cfg["shortening"]["wall_speed"]
    if ws != "auto":
        return float(ws)
    geo = geometry(cfg)
    d_mean = geo.r_min + geo.r_max
    rho = cfg["materials"]["sand"]["density"]
    i1 = analysis.inertial_number(1.0, geo.wedge_height, d_mean, rho,
                                  g=cfg["engine"]["gravity"] or 9.81, solid_fraction=solid_fraction)
    return cfg["shortening"]["target_inertial_number"] / i1


def repose_angle(cfg: dict | None = None, n_particles: int = 600, seed: int = 3) -> dict:
    """Calibration check: angle of repose of a sand heap (deg).

    A column of sand particles (material ``sand``), ``n_particles`` in a
    column 20 diameters wide against the back wall on a rough base (the
    ``wall`` material), is released and settles by the criterion of
    :func:`settle`; the heap's free slope is then the least-squares slope of
    the top surface between 20 % and 80 % of its height.  Returns the angle
    and the run's numbers.  Dry sand's angle of repose is close to its
    friction angle at critical state (~31-34 deg for the benchmark sand).
    """
    cfg = load_config() if cfg is None else cfg
    table, index = build_materials(cfg)
    r0, r1 = cfg["scene"]["radius_min"], cfg["scene"]["radius_max"]
    width = 20 * 2 * r1
    rng = np.random.default_rng(seed)
    from .packing import lattice_packing
    a = 2 * r1 * 1.02
    rows = int(math.ceil(n_particles / (width / a))) + 2
    pos, radius = lattice_packing((0.0, width), (0.0, rows * a), r0, r1, rng)
    pos, radius = pos[:n_particles], radius[:n_particles]
    length = 12 * width
    walls = WallSet([Wall((0.0, 0.0), (length, 0.0), index["wall"], name="base"),
                     Wall((0.0, 0.0), (0.0, 2 * rows * a), index["wall"], name="back")])
    st = ParticleState.create(pos, radius, table.densities, material=index["sand"])
    sim = _sim(st, table, walls, cfg)
    t0 = _time.perf_counter()
    steps = settle(sim, cfg, "repose heap")
    p, r = sim.state.pos, sim.state.radius
    x, top = analysis.surface_profile(p, r, bin_width=2 * r1)
    h = np.nanmax(top)
    m = np.isfinite(top) & (top > 0.2 * h) & (top < 0.8 * h) & (x > 4 * r1)
    b = np.polyfit(x[m], top[m], 1)[0]
    return {"angle_deg": float(np.degrees(np.arctan(-b))), "particles": int(sim.state.n),
            "steps": int(steps), "seconds": _time.perf_counter() - t0, "height_m": float(h)}
