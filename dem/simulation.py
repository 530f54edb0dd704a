"""``Simulation``: orchestration only -- holds state, materials, walls and options,
runs the step loop and the rebuild policy; all computing is in the kernels.

Step (``_step``):

1. rebuild the neighbour list if flagged (sorts the particles by cell, remaps
   contact history by pair identity, refreshes the near-wall flags);
2.-3. contact-force kernel: pairs (plain, or the rolling / softening variants) and,
   only if bonds exist, bonds, in one loop (one parallel region);
4. update kernel: gather forces + walls + gravity, local damping, leapfrog, and
   deterministic reductions of the maximum displacement and of the first
   particle with a non-finite or runaway velocity;
5. move the walls; raise ``SimulationError`` before anyone (callback, output)
   sees a bad state; record broken bonds; flag a rebuild when a particle has
   moved more than skin / 2 since the last one, and refresh only the near-wall
   flags (cheap) when the walls have moved more than skin / 2.

Steps 2-5 run inside one compiled loop (``integrate.step_loop``, the variant of the run's flags), which returns
to Python only for rebuilds, wall-flag refreshes, bond breaks, callbacks and
errors.

Particle rows are reordered at rebuilds: identify particles by ``state.ids``.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass

import numba
import numpy as np

from fem_strain.errors import InputError

from . import config
from . import kernel_args as ka
from . import neighbors as nbl
from .config import (
    BOND_GAP_TOLERANCE,
    DT_SAFETY,
    LOCAL_DAMPING,
    NEIGHBOR_CAPACITY,
    REDUCE_CHUNK,
    RUNAWAY_FRACTION,
    SKIN_FRACTION,
)
from .forces import bond_constants, elastic_wall_forces, overlap_count, pair_constants
from .integrate import check_time_step, default_time_step, step_loop
from .materials import MaterialTable
from .state import ParticleState, take_rows
from .walls import WallSet

log = logging.getLogger(__name__)

STATE_FORMAT = "dem-simulation-1"
BREAK_MODES = {1: "tension", 2: "shear"}


class SimulationError(RuntimeError):
    """The run became unphysical (NaN/Inf or runaway velocity).

    Attributes: step (the step that produced the bad state), particle_id,
    reason.
    """

    def __init__(self, message, step=None, particle_id=None, reason=None):
        super().__init__(message)
        self.step = step
        self.particle_id = particle_id
        self.reason = reason


@dataclass
class BrokenBond:
    step: int
    x: float
    y: float
    i_id: int
    j_id: int
    mode: str


class Bonds:
    """Contact bonds as arrays (B,).

    bi, bj rows (bi < bj); d0 rest distance (m); xi shear displacement (m);
    intact bool; break_step (-1 while intact), break_mode (0, 1 tension,
    2 shear), break_x, break_y (m).  Broken bonds stay in the arrays.

    Order (``Simulation._sort_bonds``, at every particle reordering): the bonds
    intact at that moment first, by (bi, bj), then the broken ones.  The kernels
    see only the first ``Simulation._bond_active`` bonds (those intact at the
    last sort; a bond that breaks later stays in that range, inert, until the
    next sort), so bonds broken long ago cost nothing per step -- late in a
    sandbox run 99 % of the bonds are broken.  The intact bonds keep their
    (bi, bj) order, so every force sum is the same as over all bonds.
    """

    FIELDS = ("bi", "bj", "d0", "xi", "intact", "break_step", "break_mode", "break_x", "break_y")

    def __init__(self, bi, bj, d0):
        b = len(bi)
        self.bi = np.asarray(bi, np.int64)
        self.bj = np.asarray(bj, np.int64)
        self.d0 = np.asarray(d0, np.float64)
        self.xi = np.zeros(b)
        self.intact = np.ones(b, np.bool_)
        self.break_step = np.full(b, -1, np.int64)
        self.break_mode = np.zeros(b, np.int8)
        self.break_x = np.full(b, np.nan)
        self.break_y = np.full(b, np.nan)

    def __len__(self):
        return int(self.bi.shape[0])

    @property
    def n_intact(self) -> int:
        return int(self.intact.sum())

    def take(self, idx) -> None:
        for f in self.FIELDS:
            setattr(self, f, take_rows(getattr(self, f), idx))

    def to_dict(self) -> dict:
        return {f: getattr(self, f).copy() for f in self.FIELDS}

    @classmethod
    def from_dict(cls, d) -> Bonds:
        b = cls(d["bi"], d["bj"], d["d0"])
        for f in cls.FIELDS:
            setattr(b, f, np.array(d[f], dtype=getattr(b, f).dtype))
        return b


def _empty_bonds(n, materials):
    """Bond group of a run without bonds: empty arrays of the kernel's types
    (the bond rows are skipped; the update kernel does not read them)."""
    z = np.zeros(0)
    zi = np.zeros(0, np.int64)
    off = np.zeros(n + 1, np.int64)
    m = materials
    return ka.BondArrays(off, zi, off, zi, z, z, np.zeros(0, np.bool_), m.bond_kn_flat, m.bond_ks_flat,
                         m.bond_sn_flat, m.bond_ss_flat, z, z, np.zeros((0, 4)), zi, np.zeros(0, np.int8), z, z)


class Simulation:
    """A 2D DEM run.

    Parameters
    ----------
    state : ParticleState
    materials : MaterialTable (particles and walls index into it)
    walls : WallSet, list of Wall, or None
    dt : time step (s); default ``dt_safety * sqrt(m_min / k_max)``; a value
        above the stable limit ``2 sqrt(m_min / k_max)`` raises InputError
        (a ValueError) stating the limit.  k_max is the stiffest normal or shear
        stiffness of any pair of materials present (particle-particle and
        particle-wall), plus the bond stiffness for cohesive pairs.
    gravity : (gx, gy) m/s^2, default (0, 0)
    local_damping : Cundall alpha, default 0.7 (PFC); 0 for dynamics
    rolling : rolling resistance on/off; default: on iff a material present has
        rolling_friction > 0
    skin : Verlet skin (m), default SKIN_FRACTION * mean radius
    max_speed : runaway threshold (m/s); default RUNAWAY_FRACTION * r_min / dt
    softening_slip : slip scale (m) of slip-softening contact friction, > 0 to
        enable it when some pair has ``residual_friction`` below its friction
        (contact.py); default 0: off (the pair kernels without it run)
    parallel : use the parallel kernels; default (None): when N >=
        config.PARALLEL_MIN_PARTICLES and numba has more than one thread
        (re-decided at every neighbour-list rebuild).  Results are identical
        either way.
    """

    def __init__(self, state: ParticleState, materials: MaterialTable, walls=None, *, dt=None,
                 dt_safety=DT_SAFETY, gravity=(0.0, 0.0), local_damping=LOCAL_DAMPING,
                 rolling=None, skin=None, max_speed=None, neighbor_capacity=NEIGHBOR_CAPACITY,
                 parallel=None, softening_slip=0.0):
        if not isinstance(state, ParticleState):
            raise InputError("state must be a ParticleState")
        if not isinstance(materials, MaterialTable):
            raise InputError("materials must be a MaterialTable")
        state.validate()
        if walls is None:
            walls = WallSet()
        elif not isinstance(walls, WallSet):
            walls = WallSet(walls)
        nmat = len(materials)
        if state.n and (state.material.min() < 0 or state.material.max() >= nmat):
            raise InputError(f"state.material out of range 0..{nmat - 1}")
        if len(walls) and (walls.material.min() < 0 or walls.material.max() >= nmat):
            raise InputError(f"wall material out of range 0..{nmat - 1}")
        if not np.all(np.isfinite(materials.kn[np.ix_(np.unique(state.material), np.unique(state.material))])):
            raise InputError("particle materials need finite kn (only walls may be rigid)")
        self.state = state
        self.materials = materials
        self.walls = walls
        self.gravity = np.array(gravity, dtype=np.float64).reshape(2)
        self.local_damping = float(local_damping)
        if not 0.0 <= self.local_damping < 1.0:
            raise InputError(f"local_damping must be in [0, 1), got {local_damping}")
        used = np.unique(state.material)
        wused = np.unique(walls.material)
        if rolling is None:
            rolling = bool(np.any(materials.mur[np.ix_(used, used)] > 0)
                           or (len(walls) and np.any(materials.mur[np.ix_(wused, used)] > 0)))
        self.rolling = bool(rolling)
        self.softening_slip = float(softening_slip)
        if not (self.softening_slip >= 0 and math.isfinite(self.softening_slip)):
            raise InputError(f"softening_slip must be a finite length >= 0 (m), got {softening_slip}")
        self.softening = self.softening_slip > 0 and materials.softens
        rmean = float(state.radius.mean()) if state.n else 1.0
        self.skin = float(skin) if skin is not None else SKIN_FRACTION * rmean
        if not self.skin > 0:
            raise InputError(f"skin must be > 0, got {skin}")
        self._cap = int(neighbor_capacity)
        self.parallel = parallel
        self.k_max = self._k_max()
        if dt is None:
            dt = default_time_step(state.mass, self.k_max, dt_safety)
        self.dt = check_time_step(float(dt), state.mass, self.k_max)
        self.max_speed = (float(max_speed) if max_speed is not None
                          else RUNAWAY_FRACTION * float(state.radius.min()) / self.dt)
        self.step = 0
        self.time = 0.0
        self.bonds = None
        self.broken_bonds: list[BrokenBond] = []
        self.kernel_calls = {"rebuild": 0, "pair": 0, "bond": 0, "update": 0}
        w = len(walls)
        n = state.n
        self._xi_w = np.zeros((n, w))
        self._theta_w = np.zeros((n if self.rolling else 0, w))
        self._wall_tables()
        self._nl = None
        self._list_row_of = None   # list row of each current row (None: identity)
        self._need_rebuild = True
        self._wall_travel = 0.0
        self._no_bonds = None        # placeholder bond group of a run without bonds
        self._checked_groups = None  # the last kernel groups that passed check_groups
        self._refresh_inverse()

    # ------------------------------------------------------------------ setup
    def _k_max(self) -> float:
        m = self.materials
        used = np.unique(self.state.material)
        ix = np.ix_(used, used)
        k = max(float(m.kn[ix].max()), float(m.ks[ix].max()))
        kb = m.kn[ix] + m.bond_kn[ix]
        k = max(k, float(kb.max()), float((m.ks[ix] + m.bond_ks[ix]).max()))
        if len(self.walls):
            wix = np.ix_(np.unique(self.walls.material), used)
            k = max(k, float(m.kn[wix].max()), float(m.ks[wix].max()))
        return k

    def _wall_tables(self):
        m = self.materials
        wm = self.walls.material
        self._wkn = np.ascontiguousarray(m.kn[wm].ravel())
        self._wks = np.ascontiguousarray(m.ks[wm].ravel())
        self._wmu = np.ascontiguousarray(m.mu[wm].ravel())
        self._wbeta = np.ascontiguousarray(m.beta[wm].ravel())
        self._wmur = np.ascontiguousarray(m.mur[wm].ravel())
        self._wall_speed = float(np.max(np.hypot(*self.walls.velocity.T))) if len(self.walls) else 0.0

    def _refresh_inverse(self):
        st = self.state
        self._inv_mass = 1.0 / st.mass
        with np.errstate(divide="ignore"):
            self._inv_inertia = np.where(np.isinf(st.inertia), 0.0, 1.0 / st.inertia)

    # ------------------------------------------------------------ neighbours
    def _rebuild(self):
        st = self.state
        par = self._use_parallel()
        nl = nbl.build(st.pos, st.radius, self.skin, self._cap, parallel=par)
        self._cap = nl["cap"]
        order = nl["order"]
        old = self._nl
        st.permute(order)
        self._xi_w = take_rows(self._xi_w, order)
        if self.rolling:
            self._theta_w = take_rows(self._theta_w, order)
        if old is not None:
            old_of_new = order if self._list_row_of is None else self._list_row_of[order]
            remap = nbl.remap_kernel(par)
            xi, theta = remap(nl["start"], nl["pj"], old_of_new, old["start"], old["pj"],
                              old["xi"], old["theta"], self.rolling)
            if self.softening:   # slip is invariant under swapping i and j, as xi
                slip, _ = remap(nl["start"], nl["pj"], old_of_new, old["start"], old["pj"],
                                old["slip"], old["theta"][:0], False)
            else:
                slip = np.zeros(0)
        else:
            p = nl["pj"].shape[0]
            xi, theta = np.zeros(p), np.zeros(p if self.rolling else 0)
            slip = np.zeros(p if self.softening else 0)
        nl["xi"], nl["theta"], nl["slip"] = xi, theta, slip
        if self.bonds is not None:
            new_of_old = np.empty_like(order)
            new_of_old[order] = np.arange(order.shape[0])
            self._reindex_bonds(new_of_old)
        nl["pos_ref"] = st.pos.copy()
        if len(self.walls):
            nl["near"] = nbl.near_walls(st.pos, st.radius, self.walls.p0, self.walls.p1, 1.5 * self.skin)
        else:
            nl["near"] = np.zeros(st.n, np.bool_)
        self._nl = nl
        self._pair_constants()
        self._list_row_of = None
        self._need_rebuild = False
        self._wall_travel = 0.0
        self._refresh_inverse()
        self._alloc_scratch()
        self.kernel_calls["rebuild"] += 1

    def _pair_constants(self):
        """The per-pair dashpots (and effective radii) of the current list (``forces.pair_constants``):
        they depend only on the pair's materials, masses and radii, fixed while the list is valid."""
        st, m, nl = self.state, self.materials, self._nl
        p = nl["pj"].shape[0]
        nl["cn"], nl["cs"] = np.empty(p), np.empty(p)
        nl["reff"] = np.empty(p if self.rolling else 0)
        pair_constants(nl["start"], nl["pj"], st.radius, st.mass, st.material, len(m), m.kn_flat, m.ks_flat,
                       m.beta_flat, self.rolling, nl["cn"], nl["cs"], nl["reff"])

    def _alloc_scratch(self):
        if self._nl is not None:
            p = self._nl["pj"].shape[0]
            self._f = np.empty((p, 4))
        self._fs = np.zeros((self.state.n, 6))
        nch = max(1, -(-self.state.n // REDUCE_CHUNK))
        self._maxd2 = np.empty(nch)
        self._bad = np.empty(nch, np.int64)
        if self.bonds is not None:
            b = len(self.bonds)
            self._bf = np.zeros((b, 4))

    def _reindex_bonds(self, new_of_old):
        """Bond rows after a particle reordering (new_of_old maps old -> new rows)."""
        b = self.bonds
        bi = new_of_old[b.bi]
        bj = new_of_old[b.bj]
        b.bi = np.minimum(bi, bj)   # d0 and xi are invariant under swapping i and j
        b.bj = np.maximum(bi, bj)
        self._sort_bonds()

    def _sort_bonds(self):
        """Intact bonds first, by (bi, bj), then the broken ones (class Bonds), and the index."""
        b = self.bonds
        # the order of np.lexsort((bj, bi, ~intact)) from one int64 key per bond (rows < 2^31): a stable
        # sort of one key is the same permutation, and the bonds arrive nearly sorted (a rebuild moves few
        # rows), which a stable sort of one array exploits and lexsort's three passes do not
        key = (~b.intact).astype(np.int64) << 62 | b.bi << 31 | b.bj
        b.take(np.argsort(key, kind="stable"))
        self._bond_index(b.n_intact)

    def _bond_index(self, active):
        """CSR index of the first ``active`` bonds (the kernels' range; all later ones are broken)."""
        n = self.state.n
        b = self.bonds
        self._bond_active = int(active)
        bi, bj = b.bi[:active], b.bj[:active]
        self._bstart = np.zeros(n + 1, np.int64)
        np.cumsum(np.bincount(bi, minlength=n), out=self._bstart[1:])
        self._brev_start, self._brev_k = nbl.reverse_index(bj, n)
        # the bonds' dashpots, fixed while this index holds (forces.bond_constants)
        m = self.materials
        self._bcn, self._bcs = np.empty(active), np.empty(active)
        bond_constants(bi, bj, self.state.mass, self.state.material, len(m), m.bond_kn_flat, m.bond_ks_flat,
                       m.beta_flat, self._bcn, self._bcs)

    # ----------------------------------------------------------------- steps
    def _use_parallel(self) -> bool:
        if self.parallel is not None:
            return bool(self.parallel) and config.PARALLEL
        return (config.PARALLEL and self.state.n >= config.PARALLEL_MIN_PARTICLES
                and numba.get_num_threads() > 1)

    def _kernel_groups(self):
        """The argument groups of the step loop (dem/kernel_args.py), built here and
        only here, from the current arrays and settings at every entry into the
        compiled loop (nothing to reset when a setting or an array changes), and
        checked whenever they differ from the last checked ones."""
        st, m, nl, w = self.state, self.materials, self._nl, self.walls
        n = st.n
        particles = ka.ParticleArrays(st.pos, st.vel, st.omega, st.radius, st.mass, self._inv_mass,
                                      self._inv_inertia, st.material)
        contacts = ka.ContactArrays(nl["start"], nl["pj"], nl["rev_start"], nl["rev_k"], nl["xi"],
                                    nl["theta"], nl["slip"], nl["cn"], nl["cs"], nl["reff"], self._f, self._fs,
                                    nl["pos_ref"], nl["near"],
                                    self._maxd2, self._bad)
        tables = ka.PairTables(len(m), m.kn_flat, m.ks_flat, m.mu_flat, m.beta_flat, m.mur_flat,
                               m.mu_res_flat)
        if self.bonds is not None:
            b = self.bonds
            bonds = ka.BondArrays(self._bstart, b.bj, self._brev_start, self._brev_k, b.d0, b.xi, b.intact,
                                  m.bond_kn_flat, m.bond_ks_flat, m.bond_sn_flat, m.bond_ss_flat,
                                  self._bcn, self._bcs, self._bf, b.break_step, b.break_mode, b.break_x, b.break_y)
        else:
            bonds = self._no_bonds
            if bonds is None or bonds.start.shape[0] != n + 1 or bonds.kn.shape[0] != len(m) ** 2:
                bonds = self._no_bonds = _empty_bonds(n, m)
        walls = ka.WallArrays(w.p0, w.p1, w.velocity, self._wkn, self._wks, self._wmu, self._wbeta,
                              self._wmur, self._xi_w, self._theta_w)
        params = ka.step_params(parallel=self._use_parallel(), rolling=self.rolling,
                                has_bonds=self.bonds is not None and self._bond_active > 0,
                                has_walls=len(w) > 0, gravity=self.gravity,
                                alpha=self.local_damping, dt=self.dt, max_speed=self.max_speed,
                                chunk=REDUCE_CHUNK, wall_speed=self._wall_speed, skin=self.skin,
                                softening=self.softening,
                                slip_c=self.softening_slip if self.softening else 1.0)
        groups = (particles, contacts, tables, bonds, walls, params)
        if not ka.unchanged(groups, self._checked_groups):
            ka.check_groups(*groups)
            self._checked_groups = groups
        return groups

    def _advance(self, n):
        """Up to n steps in the compiled loop; returns the number done."""
        if self._need_rebuild:
            self._rebuild()
        step0 = self.step
        groups = self._kernel_groups()
        s = groups[-1]
        advance = step_loop(s.rolling, s.softening, s.parallel)   # the variant of the flags
        done, self.time, self._wall_travel, bad, rebuild, bond_calls = advance(
            n, self.step, self.time, self._wall_travel, *groups)
        self.step += done
        self.kernel_calls["pair"] += done
        self.kernel_calls["update"] += done
        self.kernel_calls["bond"] += bond_calls   # counted inside the compiled loop
        if bond_calls:
            self._record_breaks(step0)
        if bad >= 0:
            self._raise_bad(int(bad))
        if rebuild:
            self._need_rebuild = True
        elif self._wall_travel > 0.5 * self.skin:
            self._refresh_near_walls()
        return done

    def _refresh_near_walls(self):
        """Near-wall flags for the current wall positions, in place (the kernel
        argument tuple keeps the same array).  The margin 1.5 skin covers a
        particle displacement up to one skin since the refresh (skin/2 since the
        last rebuild, on both sides) plus wall travel up to skin/2."""
        nl = self._nl
        nl["near"][:] = nbl.near_walls(self.state.pos, self.state.radius, self.walls.p0, self.walls.p1,
                                       1.5 * self.skin)
        self._wall_travel = 0.0

    def _raise_bad(self, row):
        st = self.state
        v = st.vel[row]
        w = st.omega[row]
        finite = bool(np.all(np.isfinite(v)) and np.isfinite(w) and np.all(np.isfinite(st.pos[row])))
        reason = "nan" if not finite else "runaway"
        what = ("non-finite velocity or position" if not finite else
                f"runaway speed |v| = {math.hypot(*v):.4g} m/s, |omega r| = {abs(w) * st.radius[row]:.4g} m/s "
                f"above the limit {self.max_speed:.4g} m/s")
        raise SimulationError(f"step {self.step}: particle id {int(st.ids[row])}: {what}",
                              step=self.step, particle_id=int(st.ids[row]), reason=reason)

    def _record_breaks(self, after_step):
        """Append the bonds broken after step ``after_step`` to ``broken_bonds``, by step and,
        within a step, in bond order (no reordering happens inside one compiled call)."""
        b = self.bonds
        new = np.flatnonzero(b.break_step[:self._bond_active] > after_step)
        new = new[np.argsort(b.break_step[new], kind="stable")]
        ids = self.state.ids
        for k in new:
            self.broken_bonds.append(BrokenBond(int(b.break_step[k]), float(b.break_x[k]), float(b.break_y[k]),
                                                int(ids[b.bi[k]]), int(ids[b.bj[k]]),
                                                BREAK_MODES[int(b.break_mode[k])]))

    def run(self, n_steps: int, callback=None, callback_every: int = 1) -> None:
        """Advance ``n_steps`` steps.

        ``callback(sim)`` is called after every step whose global step number is
        a multiple of ``callback_every`` (so resumed runs call it at the same
        steps).  A callback returning ``False`` stops the run early.  Raises
        SimulationError (the state is then the bad one and must not be written).
        """
        n_steps = int(n_steps)
        if n_steps < 0:
            raise InputError(f"n_steps must be >= 0, got {n_steps}")
        every = int(callback_every)
        if callback is not None and every < 1:
            raise InputError(f"callback_every must be >= 1, got {callback_every}")
        end = self.step + n_steps
        while self.step < end:
            n = end - self.step
            if callback is not None:
                n = min(n, every - self.step % every)
            self._advance(n)
            if callback is not None and self.step % every == 0:
                if callback(self) is False:
                    break

    # ------------------------------------------------------------ diagnostics
    def kinetic_energy(self) -> float:
        """Translational + rotational kinetic energy (J per m of thickness).

        Uses the stored (half-step) velocities.  Particles with infinite inertia
        (rotation suppressed) contribute no rotational energy.
        """
        st = self.state
        ek = 0.5 * float(np.sum(st.mass * np.einsum("ij,ij->i", st.vel, st.vel)))
        fin = np.isfinite(st.inertia)
        return ek + 0.5 * float(np.sum(st.inertia[fin] * st.omega[fin] ** 2))

    def contact_counts(self) -> np.ndarray:
        """Particle-particle contacts (overlap > 0) of each particle, current rows (N,)."""
        if self._nl is None or self._list_row_of is not None:
            self._rebuild()
        st = self.state
        return overlap_count(st.pos, st.radius, self._nl["start"], self._nl["pj"])

    def contact_overlaps(self):
        """Particle-particle contacts now: rows i, j (K,) and overlaps (K,) m (> 0)."""
        if self._nl is None or self._list_row_of is not None:
            self._rebuild()
        st, nl = self.state, self._nl
        i = np.repeat(np.arange(st.n), np.diff(nl["start"]))
        j = nl["pj"]
        d = np.hypot(st.pos[j, 0] - st.pos[i, 0], st.pos[j, 1] - st.pos[i, 1])
        ov = st.radius[i] + st.radius[j] - d
        c = ov > 0
        return i[c], j[c], ov[c]

    def contacts_per_particle(self) -> float:
        """Mean number of particle-particle contacts per particle (walls excluded)."""
        return float(self.contact_counts().mean()) if self.state.n else 0.0

    def wall_forces(self) -> np.ndarray:
        """Force (Fx, Fy) the particles exert on each wall, (W, 2) in the order of ``walls`` (N per metre
        of thickness).

        Elastic parts of the contact law of ``forces.wall_contacts`` at the
        current positions: normal ``kn * overlap`` along the wall normal plus
        tangential ``ks * xi`` from the stored history (dashpots excluded: the
        quasi-static force, not the damping of the current velocities). One
        compiled pass for all walls (a servo asks for four walls every few steps)."""
        st, m = self.state, self.materials
        if not len(self.walls):
            return np.zeros((0, 2))
        wm = self.walls.material
        return elastic_wall_forces(st.pos, st.radius, st.material, len(m), self.walls.p0, self.walls.p1,
                                   np.ascontiguousarray(m.kn[wm].ravel()), np.ascontiguousarray(m.ks[wm].ravel()),
                                   self._xi_w)

    def wall_force(self, key) -> np.ndarray:
        """Force (Fx, Fy) the particles exert on one wall (``walls.index(key)``); see :meth:`wall_forces`."""
        return self.wall_forces()[self.walls.index(key)]

    # ---------------------------------------------------------------- control
    def set_wall_velocity(self, key, velocity) -> None:
        """Prescribed velocity (m/s) of a wall given by name or index."""
        self.walls.set_velocity(key, velocity)
        self._wall_tables()

    def wall_velocity(self, key) -> np.ndarray:
        return self.walls.velocity[self.walls.index(key)].copy()

    def set_gravity(self, gravity) -> None:
        self.gravity = np.array(gravity, dtype=np.float64).reshape(2)

    def set_materials(self, materials: MaterialTable) -> None:
        """Replace the material table in a running simulation (e.g. the contact dashpots switched
        off when loading starts: ``materials.with_restitution``).  The stiffnesses and densities
        must stay (they fix the masses and the time step); friction, rolling, restitution and bond
        strengths may change.  The per-pair and per-bond dashpots are recomputed, and the change is
        part of the state (checkpoints carry the table)."""
        if not isinstance(materials, MaterialTable):
            raise InputError("materials must be a MaterialTable")
        old = self.materials
        if len(materials) != len(old):
            raise InputError(f"set_materials: {len(materials)} materials, the simulation has {len(old)}")
        for f in ("kn", "ks", "bond_kn", "bond_ks"):
            if not np.array_equal(getattr(materials, f), getattr(old, f)):
                raise InputError(f"set_materials: the pair stiffness {f!r} differs (it fixes the time step)")
        if not np.array_equal(materials.densities, old.densities):
            raise InputError("set_materials: the densities differ (they fix the masses)")
        self.materials = materials
        self.softening = self.softening_slip > 0 and materials.softens
        if self._nl is not None and self.softening and self._nl["slip"].shape[0] != self._nl["pj"].shape[0]:
            self._nl["slip"] = np.zeros(self._nl["pj"].shape[0])
        self._wall_tables()
        if self._nl is not None:
            if self._list_row_of is None:
                self._pair_constants()
            else:   # the list is in other rows than the state: the next step rebuilds it
                self._need_rebuild = True
        if self.bonds is not None:
            self._bond_index(self._bond_active)
        self._checked_groups = None

    def set_local_damping(self, alpha) -> None:
        if not 0.0 <= alpha < 1.0:
            raise InputError(f"local_damping must be in [0, 1), got {alpha}")
        self.local_damping = float(alpha)

    def make_bonds(self, mask_or_pairs=None, tolerance: float = BOND_GAP_TOLERANCE) -> int:
        """Bond touching pairs of cohesive particles; returns the number of new bonds.

        mask_or_pairs: None (all particles), a (N,) bool mask over the current
        rows (both particles must be in it), or a (K, 2) array of particle ids
        (those pairs only, if cohesive and touching).  Touching: centre distance
        below ``r_i + r_j + tolerance * min(r_i, r_j)``.  The rest distance of a
        bond is the distance at bonding, so making bonds exerts no force.
        Both materials must be cohesive (bond strengths > 0).
        """
        st = self.state
        n = st.n
        if not tolerance >= 0:
            raise InputError(f"make_bonds: tolerance must be >= 0, got {tolerance}")
        # candidate pairs from a list with skin = the tolerance (current rows)
        cand = nbl.build(st.pos, st.radius, max(tolerance * float(st.radius.max()), 1e-300), 8)
        o = cand["order"]
        a_, b_ = o[np.repeat(np.arange(n), np.diff(cand["start"]))], o[cand["pj"]]
        pi, pj = np.minimum(a_, b_), np.maximum(a_, b_)
        dx = st.pos[pj, 0] - st.pos[pi, 0]
        dy = st.pos[pj, 1] - st.pos[pi, 1]
        d = np.sqrt(dx * dx + dy * dy)   # the kernel's arithmetic: zero bond force at formation
        ok = d < st.radius[pi] + st.radius[pj] + tolerance * np.minimum(st.radius[pi], st.radius[pj])
        ok &= self.materials.cohesive[st.material[pi], st.material[pj]]
        if mask_or_pairs is not None:
            a = np.asarray(mask_or_pairs)
            if a.dtype == np.bool_ and a.shape == (n,):
                ok &= a[pi] & a[pj]
            elif a.ndim == 2 and a.shape[1] == 2:
                row = {int(v): k for k, v in enumerate(st.ids)}
                try:
                    r = np.array([[row[int(x)] for x in p] for p in a], dtype=np.int64).reshape(-1, 2)
                except KeyError as e:
                    raise InputError(f"make_bonds: unknown particle id {e.args[0]}") from None
                key = np.minimum(r[:, 0], r[:, 1]) * n + np.maximum(r[:, 0], r[:, 1])
                ok &= np.isin(pi * n + pj, key)
            else:
                raise InputError("make_bonds expects None, a (N,) bool mask or (K, 2) ids")
        bi, bj, d0 = pi[ok], pj[ok], d[ok]
        if self.bonds is not None:
            b = self.bonds
            fresh = ~np.isin(bi * n + bj, b.bi * n + b.bj)
            bi, bj, d0 = bi[fresh], bj[fresh], d0[fresh]
            merged = Bonds(np.concatenate([b.bi, bi]), np.concatenate([b.bj, bj]), np.concatenate([b.d0, d0]))
            for f in Bonds.FIELDS[3:]:
                old = getattr(b, f)
                setattr(merged, f, np.concatenate([old, getattr(merged, f)[len(b):]]))
            self.bonds = merged
        else:
            if bi.size == 0:
                return 0
            self.bonds = Bonds(bi, bj, d0)
        self._sort_bonds()
        self._alloc_scratch()
        log.info("made %d bonds (%d in all)", bi.size, len(self.bonds))
        return int(bi.size)

    def remove_particles(self, mask) -> int:
        """Remove the particles of a (N,) bool mask over the current rows (and their bonds)."""
        st = self.state
        mask = np.asarray(mask, dtype=np.bool_)
        if mask.shape != (st.n,):
            raise InputError(f"remove_particles: mask must have shape ({st.n},), got {mask.shape}")
        keep = np.flatnonzero(~mask)
        if keep.size == st.n:
            return 0
        st.permute(keep)
        self._xi_w = np.ascontiguousarray(self._xi_w[keep])
        if self.rolling:
            self._theta_w = np.ascontiguousarray(self._theta_w[keep])
        if self._nl is not None:
            prev = np.arange(mask.shape[0]) if self._list_row_of is None else self._list_row_of
            self._list_row_of = prev[keep]
        if self.bonds is not None:
            new_of_old = np.full(mask.shape[0], -1, np.int64)
            new_of_old[keep] = np.arange(keep.size)
            b = self.bonds
            alive = (new_of_old[b.bi] >= 0) & (new_of_old[b.bj] >= 0)
            b.take(np.flatnonzero(alive))
            self._reindex_bonds(new_of_old)
        self._need_rebuild = True
        self._refresh_inverse()
        self.max_speed = min(self.max_speed, RUNAWAY_FRACTION * float(st.radius.min()) / self.dt) \
            if st.n else self.max_speed
        return int(mask.sum())

    # ------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Everything needed to continue the run bit for bit: plain numpy arrays
        and scalars (save with ``np.savez``; restore with ``from_state_dict``)."""
        d = {"format": STATE_FORMAT, "step": self.step, "time": self.time, "dt": self.dt,
             "gravity": self.gravity.copy(), "local_damping": self.local_damping,
             "rolling": self.rolling, "skin": self.skin, "max_speed": self.max_speed,
             "softening_slip": self.softening_slip,
             "cap": self._cap, "need_rebuild": self._need_rebuild, "wall_travel": self._wall_travel,
             "materials": json.dumps(self.materials.to_list())}
        d.update({f"state/{k}": v for k, v in self.state.to_dict().items()})
        d.update({f"walls/{k}": v for k, v in self.walls.to_dict().items()})
        d["xi_w"] = self._xi_w.copy()
        d["theta_w"] = self._theta_w.copy()
        if self._nl is not None:
            for k in ("start", "pj", "rev_start", "rev_k", "xi", "theta", "slip", "pos_ref", "near"):
                d[f"nl/{k}"] = self._nl[k].copy()
        if self._list_row_of is not None:
            d["list_row_of"] = self._list_row_of.copy()
        if self.bonds is not None:
            d.update({f"bonds/{k}": v for k, v in self.bonds.to_dict().items()})
            d["bonds_active"] = self._bond_active
        bb = self.broken_bonds
        d["broken/step"] = np.array([b.step for b in bb], np.int64)
        d["broken/x"] = np.array([b.x for b in bb], np.float64)
        d["broken/y"] = np.array([b.y for b in bb], np.float64)
        d["broken/i_id"] = np.array([b.i_id for b in bb], np.int64)
        d["broken/j_id"] = np.array([b.j_id for b in bb], np.int64)
        d["broken/mode"] = np.array([1 if b.mode == "tension" else 2 for b in bb], np.int8)
        return d

    @classmethod
    def from_state_dict(cls, d) -> Simulation:
        """Rebuild a Simulation from ``state_dict()`` (or an npz loaded from it)."""
        d = dict(d)
        fmt = str(np.asarray(d.get("format", "")))
        if fmt != STATE_FORMAT:
            raise InputError(f"not a {STATE_FORMAT} state (format {fmt!r})")
        mats = MaterialTable.from_list(json.loads(str(np.asarray(d["materials"]))))
        state = ParticleState.from_dict({k[6:]: v for k, v in d.items() if k.startswith("state/")})
        walls = WallSet.from_dict({k[6:]: v for k, v in d.items() if k.startswith("walls/")})
        sim = cls(state, mats, walls, dt=float(d["dt"]), gravity=np.asarray(d["gravity"]),
                  local_damping=float(d["local_damping"]), rolling=bool(d["rolling"]),
                  skin=float(d["skin"]), max_speed=float(d["max_speed"]), neighbor_capacity=int(d["cap"]),
                  softening_slip=float(d.get("softening_slip", 0.0)))
        sim.step = int(d["step"])
        sim.time = float(d["time"])
        sim._need_rebuild = bool(d["need_rebuild"])
        sim._wall_travel = float(d["wall_travel"])
        sim._xi_w = np.array(d["xi_w"], np.float64)
        sim._theta_w = np.array(d["theta_w"], np.float64)
        if "nl/start" in d:
            sim._nl = {k: np.array(d[f"nl/{k}"]) for k in
                       ("start", "pj", "rev_start", "rev_k", "xi", "theta", "pos_ref", "near")}
            # checkpoints from before slip softening have no nl/slip (and no softening)
            slip = np.array(d.get("nl/slip", np.zeros(0)), np.float64)
            p = sim._nl["pj"].shape[0]
            sim._nl["slip"] = slip if slip.shape[0] == (p if sim.softening else 0) else \
                np.zeros(p if sim.softening else 0)
            sim._nl["cap"] = sim._cap
            if "list_row_of" in d:
                sim._list_row_of = np.array(d["list_row_of"], np.int64)
            else:   # (a list in other rows than the state's is rebuilt before any step)
                sim._pair_constants()
        if "bonds/bi" in d:
            sim.bonds = Bonds.from_dict({k[6:]: v for k, v in d.items() if k.startswith("bonds/")})
            # the kernels' range as it was (checkpoints from before it: all bonds, the same forces)
            active = int(np.asarray(d.get("bonds_active", len(sim.bonds))))
            if not 0 <= active <= len(sim.bonds) or sim.bonds.intact[active:].any():
                active = len(sim.bonds)
            sim._bond_index(active)
        modes = np.asarray(d["broken/mode"])
        sim.broken_bonds = [BrokenBond(int(s), float(x), float(y), int(i), int(j), BREAK_MODES[int(m)])
                            for s, x, y, i, j, m in zip(d["broken/step"], d["broken/x"], d["broken/y"],
                                                        d["broken/i_id"], d["broken/j_id"], modes)]
        if sim._nl is not None:
            sim._alloc_scratch()
        return sim
