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

from .config import DT_LIMIT_FACTOR, DT_SAFETY, INLINE, NUMBA_OPTS, NUMBA_PAR_OPTS
from .forces import (
    contact_forces,
    contact_forces_rolling,
    contact_forces_rolling_serial,
    contact_forces_rolling_soft,
    contact_forces_rolling_soft_serial,
    contact_forces_serial,
    contact_forces_soft,
    contact_forces_soft_serial,
    gather,
    wall_contacts,
)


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
                  start, rev_start, rev_k, f,
                  has_bonds, bstart, brev_start, brev_k, bf,
                  has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                  xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad):
    n = pos.shape[0]
    md = 0.0
    b = -1
    for i in range(c * chunk, min(n, (c + 1) * chunk)):
        sx, sy, st = gather(i, start, rev_start, rev_k, f)
        if has_bonds:
            bx, by, bt = gather(i, bstart, brev_start, brev_k, bf)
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


@njit(**NUMBA_PAR_OPTS)
def update(pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
           start, rev_start, rev_k, f,
           has_bonds, bstart, brev_start, brev_k, bf,
           has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
           xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad):
    """Gather forces (pairs, bonds, walls, gravity), damp, and advance one step.

    In place: pos, vel, omega, wall history.  Deterministic chunked reductions
    (fixed ``chunk``, independent of the thread count): returns
    (max squared displacement since ``pos_ref`` (m^2), first row whose speed is
    not finite or above sqrt(vlim2), or -1).  maxd2, bad: (nchunks,) scratch.
    """
    for c in prange(maxd2.shape[0]):
        _update_chunk(c, pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
                      start, rev_start, rev_k, f,
                      has_bonds, bstart, brev_start, brev_k, bf,
                      has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                      xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad)
    return _reduce(maxd2, bad)


@njit(**NUMBA_OPTS)
def update_serial(pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
                  start, rev_start, rev_k, f,
                  has_bonds, bstart, brev_start, brev_k, bf,
                  has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                  xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad):
    """Serial twin of ``update`` (identical results)."""
    for c in range(maxd2.shape[0]):
        _update_chunk(c, pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
                      start, rev_start, rev_k, f,
                      has_bonds, bstart, brev_start, brev_k, bf,
                      has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                      xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad)
    return _reduce(maxd2, bad)


@njit(**NUMBA_OPTS)
def advance(n_steps, step0, time, wall_travel, particles, contacts, tables, bonds, walls, params):
    """Run up to ``n_steps`` steps without returning to Python.

    The groups are the named structures of ``dem.kernel_args`` (check them with
    ``check_groups`` first: a wrong type would compile a new specialisation);
    particle arrays, contact/bond/wall history and the walls' positions are
    updated in place.

    The loop stops early after a step that (a) produced a bad particle or (b)
    invalidated the neighbour list (a particle moved more than half the skin)
    or the near-wall flags (the walls moved more than half the skin).  Bond
    breaks do not stop it: each broken bond carries its step (``break_step``),
    from which the caller records the breaks of the call in order (stopping
    at every break made the early shortening, with a break every step or two,
    return to Python at nearly every step: about a third of the step time at
    full size).  A step is two parallel regions: the contact forces (pairs and
    bonds in one loop, ``forces.contact_forces*``, the variant chosen by the flags
    ``softening``, ``rolling``, ``parallel``; bond rows skipped without
    ``has_bonds``) and the update (gather, walls, integration); the plain kernel
    contains no rolling or softening code.

    Returns (steps done, time, wall_travel, bad row or -1, rebuild needed,
    number of steps that computed bond forces); the caller
    refreshes the near-wall flags when wall_travel > half_skin.
    """
    p, c, t, b, w, s = particles, contacts, tables, bonds, walls, params
    pos, vel, omega, radius, mass, material = p.pos, p.vel, p.omega, p.radius, p.mass, p.material
    nmat, dt, rolling, parallel, has_bonds = t.nmat, s.dt, s.rolling, s.parallel, s.has_bonds
    half_skin = s.half_skin
    half2 = half_skin * half_skin
    nw = w.p0.shape[0]
    bond_calls = 0
    softening, slip_c = s.softening, s.slip_c
    for k in range(n_steps):
        step = step0 + k + 1
        # one kernel per variant, chosen here (compile-time flags inside each): pairs and bonds
        if softening:
            if rolling:
                if parallel:
                    contact_forces_rolling_soft(
                        pos, vel, omega, radius, material, nmat, c.start, c.pj, t.kn, t.ks, t.mu, c.cn, c.cs, c.reff,
                        t.mur, t.mu_res, slip_c, dt, c.xi, c.theta, c.slip, c.f, has_bonds, b.start, b.bj, b.d0,
                        b.xi, b.intact, b.kn, b.ks, b.sn, b.ss, b.cn, b.cs, step, b.f, b.break_step,
                        b.break_mode, b.break_x, b.break_y)
                else:
                    contact_forces_rolling_soft_serial(
                        pos, vel, omega, radius, material, nmat, c.start, c.pj, t.kn, t.ks, t.mu, c.cn, c.cs, c.reff,
                        t.mur, t.mu_res, slip_c, dt, c.xi, c.theta, c.slip, c.f, has_bonds, b.start, b.bj, b.d0,
                        b.xi, b.intact, b.kn, b.ks, b.sn, b.ss, b.cn, b.cs, step, b.f, b.break_step,
                        b.break_mode, b.break_x, b.break_y)
            elif parallel:
                contact_forces_soft(
                    pos, vel, omega, radius, material, nmat, c.start, c.pj, t.kn, t.ks, t.mu, c.cn, c.cs, c.reff,
                    t.mur, t.mu_res, slip_c, dt, c.xi, c.theta, c.slip, c.f, has_bonds, b.start, b.bj, b.d0,
                    b.xi, b.intact, b.kn, b.ks, b.sn, b.ss, b.cn, b.cs, step, b.f, b.break_step,
                    b.break_mode, b.break_x, b.break_y)
            else:
                contact_forces_soft_serial(
                    pos, vel, omega, radius, material, nmat, c.start, c.pj, t.kn, t.ks, t.mu, c.cn, c.cs, c.reff,
                    t.mur, t.mu_res, slip_c, dt, c.xi, c.theta, c.slip, c.f, has_bonds, b.start, b.bj, b.d0,
                    b.xi, b.intact, b.kn, b.ks, b.sn, b.ss, b.cn, b.cs, step, b.f, b.break_step,
                    b.break_mode, b.break_x, b.break_y)
        elif rolling:
            if parallel:
                contact_forces_rolling(
                    pos, vel, omega, radius, material, nmat, c.start, c.pj, t.kn, t.ks, t.mu, c.cn, c.cs, c.reff,
                    t.mur, t.mu_res, slip_c, dt, c.xi, c.theta, c.slip, c.f, has_bonds, b.start, b.bj, b.d0,
                    b.xi, b.intact, b.kn, b.ks, b.sn, b.ss, b.cn, b.cs, step, b.f, b.break_step,
                    b.break_mode, b.break_x, b.break_y)
            else:
                contact_forces_rolling_serial(
                    pos, vel, omega, radius, material, nmat, c.start, c.pj, t.kn, t.ks, t.mu, c.cn, c.cs, c.reff,
                    t.mur, t.mu_res, slip_c, dt, c.xi, c.theta, c.slip, c.f, has_bonds, b.start, b.bj, b.d0,
                    b.xi, b.intact, b.kn, b.ks, b.sn, b.ss, b.cn, b.cs, step, b.f, b.break_step,
                    b.break_mode, b.break_x, b.break_y)
        elif parallel:
            contact_forces(
                pos, vel, omega, radius, material, nmat, c.start, c.pj, t.kn, t.ks, t.mu, c.cn, c.cs, c.reff,
                t.mur, t.mu_res, slip_c, dt, c.xi, c.theta, c.slip, c.f, has_bonds, b.start, b.bj, b.d0,
                b.xi, b.intact, b.kn, b.ks, b.sn, b.ss, b.cn, b.cs, step, b.f, b.break_step,
                b.break_mode, b.break_x, b.break_y)
        else:
            contact_forces_serial(
                pos, vel, omega, radius, material, nmat, c.start, c.pj, t.kn, t.ks, t.mu, c.cn, c.cs, c.reff,
                t.mur, t.mu_res, slip_c, dt, c.xi, c.theta, c.slip, c.f, has_bonds, b.start, b.bj, b.d0,
                b.xi, b.intact, b.kn, b.ks, b.sn, b.ss, b.cn, b.cs, step, b.f, b.break_step,
                b.break_mode, b.break_x, b.break_y)
        if has_bonds:
            bond_calls += 1
        if parallel:
            md2, bad = update(pos, vel, omega, radius, mass, p.inv_mass, p.inv_inertia, material, nmat,
                              c.start, c.rev_start, c.rev_k, c.f,
                              has_bonds, b.start, b.rev_start, b.rev_k, b.f,
                              s.has_walls, c.near, w.p0, w.p1, w.vel, w.kn, w.ks, w.mu, w.beta, w.mur,
                              w.xi, w.theta, rolling, s.gx, s.gy, s.alpha, dt, c.pos_ref, s.vlim2, s.chunk,
                              c.maxd2, c.bad)
        else:
            md2, bad = update_serial(pos, vel, omega, radius, mass, p.inv_mass, p.inv_inertia, material, nmat,
                                     c.start, c.rev_start, c.rev_k, c.f,
                                     has_bonds, b.start, b.rev_start, b.rev_k, b.f,
                                     s.has_walls, c.near, w.p0, w.p1, w.vel, w.kn, w.ks, w.mu, w.beta, w.mur,
                                     w.xi, w.theta, rolling, s.gx, s.gy, s.alpha, dt, c.pos_ref, s.vlim2,
                                     s.chunk, c.maxd2, c.bad)
        if s.wall_speed > 0.0:
            for q in range(nw):
                for e in range(2):
                    dx = w.vel[q, e] * dt
                    w.p0[q, e] += dx
                    w.p1[q, e] += dx
            wall_travel += s.wall_speed * dt
        time += dt
        if bad >= 0 or md2 > half2 or wall_travel > half_skin:
            return k + 1, time, wall_travel, bad, md2 > half2, bond_calls
    return n_steps, time, wall_travel, -1, False, bond_calls
