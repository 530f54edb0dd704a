"""Time integration of disks: PFC's leapfrog (central differences), Cundall local
damping, and the critical time step.

Scheme (as PFC): velocities live at half steps, positions at full steps.  The
forces at time t use x(t) and v(t - dt/2) (the dashpots and local damping see
the latest velocity), then

    v(t + dt/2) = v(t - dt/2) + F_d(t) / m dt,     x(t + dt) = x(t) + v(t + dt/2) dt

and the same for omega with the torque and I.  Without damping this is the
velocity-Verlet / leapfrog scheme: symplectic, second order, and its energy
error does not drift.

Cundall local damping (per component, translation and rotation):
``F_d = F - alpha |F| sign(v)``, alpha = 0.7 by default (PFC); 0 disables it.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from fem_strain.errors import InputError

from .config import DT_LIMIT_FACTOR, DT_SAFETY, INLINE, NUMBA_OPTS, NUMBA_PAR_OPTS, PARALLEL
from .forces import bond_row, gather, pair_row, wall_contacts


def critical_time_step(mass, kn) -> float:
    """``sqrt(m_min / k_max)`` (s): mass (kg) and stiffness (N/m) arrays or scalars."""
    m = float(np.min(mass))
    k = float(np.max(kn))
    if not (m > 0 and k > 0 and math.isfinite(k)):
        raise InputError(f"critical time step needs m_min > 0 and finite k_max > 0, got {m}, {k}")
    return math.sqrt(m / k)


def default_time_step(mass, kn, safety: float = DT_SAFETY) -> float:
    """``safety * sqrt(m_min / k_max)``, safety 0.2 by default (see config)."""
    return safety * critical_time_step(mass, kn)


def check_time_step(dt: float, mass, kn) -> float:
    """Refuse a time step above the stable limit ``2 sqrt(m_min / k_max)``."""
    limit = DT_LIMIT_FACTOR * critical_time_step(mass, kn)
    if not (dt > 0 and math.isfinite(dt)):
        raise InputError(f"time step must be finite and > 0, got {dt!r}")
    if dt > limit:
        raise InputError(
            f"time step {dt:.6g} s exceeds the stable limit {limit:.6g} s "
            f"(= {DT_LIMIT_FACTOR:g} sqrt(m_min/k_max) with m_min = {float(np.min(mass)):.6g} kg, "
            f"k_max = {float(np.max(kn)):.6g} N/m); the default is {DT_SAFETY:g} sqrt(m_min/k_max) "
            f"= {DT_SAFETY * limit / DT_LIMIT_FACTOR:.6g} s")
    return dt


@njit(**INLINE)
def local_damping(f, v, alpha):
    """Cundall local damping of one component: f - alpha |f| sign(v), sign(0) = 0.

    Branch-free: the sign of a velocity is unpredictable, and mispredicted
    branches cost a third of the update kernel."""
    sgn = np.sign(v)
    return f - alpha * abs(f) * sgn


@njit(**NUMBA_OPTS)
def _update_chunk(c, pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
                  fs, rev_start, rev_k, f,
                  has_bonds, brev_start, brev_k, bf,
                  has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                  xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad):
    n = pos.shape[0]
    md = 0.0
    b = -1
    for i in range(c * chunk, min(n, (c + 1) * chunk)):
        # the i-side sums come from the force loop (fs), the j sides are gathered here
        sx, sy, st = gather(fs[i, 0], fs[i, 1], fs[i, 2], i, rev_start, rev_k, f)
        if has_bonds:
            bx, by, bt = gather(fs[i, 3], fs[i, 4], fs[i, 5], i, brev_start, brev_k, bf)
            sx += bx
            sy += by
            st += bt
        if has_walls and near[i]:
            wx, wy, wt = wall_contacts(i, pos, vel, omega, radius, mass, material[i], nmat,
                                       wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                                       dt, xi_w, theta_w, rolling)
            sx += wx
            sy += wy
            st += wt
        m = mass[i]
        sx += m * gx
        sy += m * gy
        vx = vel[i, 0]
        vy = vel[i, 1]
        w = omega[i]
        if alpha > 0.0:
            sx = local_damping(sx, vx, alpha)
            sy = local_damping(sy, vy, alpha)
            st = local_damping(st, w, alpha)
        im = inv_mass[i] * dt
        vx += sx * im
        vy += sy * im
        w += st * inv_inertia[i] * dt
        vel[i, 0] = vx
        vel[i, 1] = vy
        omega[i] = w
        x = pos[i, 0] + vx * dt
        y = pos[i, 1] + vy * dt
        pos[i, 0] = x
        pos[i, 1] = y
        wr = w * radius[i]
        # written so that NaN fails the test too
        if b < 0 and not (vx * vx + vy * vy <= vlim2 and wr * wr <= vlim2):
            b = i
        ddx = x - pos_ref[i, 0]
        ddy = y - pos_ref[i, 1]
        dd = ddx * ddx + ddy * ddy
        if dd > md:
            md = dd
    maxd2[c] = md
    bad[c] = b


@njit(**INLINE)
def _reduce(maxd2, bad):
    md = 0.0
    first = -1
    for c in range(maxd2.shape[0]):
        if maxd2[c] > md:
            md = maxd2[c]
        if first < 0 and bad[c] >= 0:
            first = bad[c]
    return md, first


#: the step loops compiled in this process, by variant (``step_loop``)
_STEP_LOOPS: dict = {}


def step_loop(rolling: bool, softening: bool, parallel: bool, forces: bool = True, update: bool = True):
    """The compiled step loop of one variant: ``advance(n_steps, step0, time, wall_travel, particles,
    contacts, tables, bonds, walls, params)``.

    ONE implementation for every variant.  The flags are constants of the compiled code: rolling
    resistance and slip-softening friction are compile-time branches of the inline row body
    (``forces.pair_row``), so the plain loop contains no rolling or softening code ("physics a
    scene does not enable costs nothing"), and ``parallel`` chooses ``prange`` or ``range`` over the
    rows (the serial variant has no thread launches; both give the same bits, see ``forces``).
    ``forces`` / ``update`` switch the two phases of a step (both on for a run; one of them alone
    times a phase: ``benchmarks/sandbox_segment_speed.py --profile``, and a test drives the contact
    forces alone).  Without ``update`` nothing moves: no integration, no wall motion.

    Caching: the loop is a closure of this factory whose cells hold only plain values (the flags
    and ``range`` / ``prange``), never a jitted function.  numba's cache index key is the signature
    plus hashes of the bytecode and of the pickled closure cells (numba PR #6097), so each variant
    has its own entry in one cache file and a new process loads it without compiling; a closure
    over a dispatcher would pickle the dispatcher's per-process uuid and recompile in every process
    (numba issue #6264).  The row functions are module globals, resolved at compile time.  The
    parallel option itself is not in numba's key, so the serial and parallel variants must differ in
    a cell: ``rows`` is ``range`` or ``prange``.

    The groups are the named structures of ``dem.kernel_args`` (check them with ``check_groups``
    first: a wrong type would compile a new specialisation); particle arrays, contact/bond/wall
    history and the walls' positions are updated in place.

    The loop stops early after a step that (a) produced a bad particle or (b) invalidated the
    neighbour list (a particle moved more than half the skin) or the near-wall flags (the walls
    moved more than half the skin).  Bond breaks do not stop it: each broken bond carries its step
    (``break_step``), from which the caller records the breaks of the call in order (stopping at
    every break made the early shortening, with a break every step or two, return to Python at
    nearly every step: about a third of the step time at full size).  A step is two loops over the
    rows, parallel regions in the parallel variant: the contact forces (pairs and, with
    ``has_bonds``, bonds in one loop, ``forces.pair_row`` / ``bond_row``) and the update (gather,
    walls, integration, ``_update_chunk``), then the deterministic reductions (``_reduce``).

    Returns (steps done, time, wall_travel, bad row or -1, rebuild needed, number of steps that
    computed bond forces); the caller refreshes the near-wall flags when wall_travel > half_skin.
    """
    key = (bool(rolling), bool(softening), bool(parallel) and PARALLEL, bool(forces), bool(update))
    loop = _STEP_LOOPS.get(key)
    if loop is None:
        loop = _STEP_LOOPS[key] = _make_step_loop(*key)
    return loop


def compiled_step_loops() -> int:
    """Number of compiled specialisations of all step loops made so far (tests: no check may compile)."""
    return sum(len(loop.signatures) for loop in _STEP_LOOPS.values())


def _make_step_loop(rolling, softening, parallel, do_forces, do_update):
    rows = prange if parallel else range

    def advance(n_steps, step0, time, wall_travel, particles, contacts, tables, bonds, walls, params):
        # every field in a local, one assignment each (the parallel loops' bodies then take plain
        # arrays, not the groups; and no alias of the groups: numba 0.68's array analysis then takes the
        # fields of one group for another's, e.g. the (N, W) wall history for the (P,) pair one)
        pos = particles.pos
        vel = particles.vel
        omega = particles.omega
        radius = particles.radius
        mass = particles.mass
        material = particles.material
        inv_mass = particles.inv_mass
        inv_inertia = particles.inv_inertia
        start = contacts.start
        pj = contacts.pj
        rev_start = contacts.rev_start
        rev_k = contacts.rev_k
        f = contacts.f
        fs = contacts.fs
        xi = contacts.xi
        theta = contacts.theta
        slip = contacts.slip
        cn = contacts.cn
        cs = contacts.cs
        reff = contacts.reff
        pos_ref = contacts.pos_ref
        near = contacts.near
        maxd2 = contacts.maxd2
        badc = contacts.bad
        nmat = tables.nmat
        kn_t = tables.kn
        ks_t = tables.ks
        mu_t = tables.mu
        mur_t = tables.mur
        mures_t = tables.mu_res
        bstart = bonds.start
        bj = bonds.bj
        brev_start = bonds.rev_start
        brev_k = bonds.rev_k
        bf = bonds.f
        d0 = bonds.d0
        xi_b = bonds.xi
        intact = bonds.intact
        cbn = bonds.cn
        cbs = bonds.cs
        kbn_t = bonds.kn
        kbs_t = bonds.ks
        sn_t = bonds.sn
        ss_t = bonds.ss
        break_step = bonds.break_step
        break_mode = bonds.break_mode
        break_x = bonds.break_x
        break_y = bonds.break_y
        wp0 = walls.p0
        wp1 = walls.p1
        wvel = walls.vel
        wkn_t = walls.kn
        wks_t = walls.ks
        wmu_t = walls.mu
        wbeta_t = walls.beta
        wmur_t = walls.mur
        xi_w = walls.xi
        theta_w = walls.theta
        has_bonds = params.has_bonds
        has_walls = params.has_walls
        slip_c = params.slip_c
        dt = params.dt
        gx = params.gx
        gy = params.gy
        alpha = params.alpha
        vlim2 = params.vlim2
        chunk = params.chunk
        wall_speed = params.wall_speed
        half_skin = params.half_skin
        half2 = half_skin * half_skin
        n = start.shape[0] - 1
        nch = maxd2.shape[0]
        nw = wp0.shape[0]
        bond_calls = 0
        for k in range(n_steps):
            step = step0 + k + 1
            if do_forces:   # pairs and bonds of each row in one loop: one parallel region
                for i in rows(n):
                    pair_row(i, pos, vel, omega, radius, material, nmat, start, pj, kn_t, ks_t, mu_t, cn, cs,
                              reff, mur_t, dt, xi, theta, f, rolling, softening, mures_t, slip_c, slip, fs)
                    if has_bonds:
                        bond_row(i, pos, vel, omega, radius, material, nmat, bstart, bj, d0, xi_b, intact,
                                  kbn_t, kbs_t, sn_t, ss_t, cbn, cbs, dt, step, bf, break_step, break_mode,
                                  break_x, break_y, fs)
                if has_bonds:
                    bond_calls += 1
            md2 = 0.0
            bad = -1
            if do_update:
                for ch in rows(nch):
                    _update_chunk(ch, pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
                                  fs, rev_start, rev_k, f,
                                  has_bonds, brev_start, brev_k, bf,
                                  has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                                  xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, badc)
                md2, bad = _reduce(maxd2, badc)
                if wall_speed > 0.0:
                    for q in range(nw):
                        for e in range(2):
                            dx = wvel[q, e] * dt
                            wp0[q, e] += dx
                            wp1[q, e] += dx
                    wall_travel += wall_speed * dt
            time += dt
            if bad >= 0 or md2 > half2 or wall_travel > half_skin:
                return k + 1, time, wall_travel, bad, md2 > half2, bond_calls
        return n_steps, time, wall_travel, -1, False, bond_calls

    return njit(**(NUMBA_PAR_OPTS if parallel else NUMBA_OPTS))(advance)
