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
from .forces import (bond_forces, bond_forces_serial, gather, pair_forces, pair_forces_rolling,
                     pair_forces_rolling_serial, pair_forces_serial, wall_contacts)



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
                  start, rev_start, rev_k, fx, fy, ti, tj,
                  has_bonds, bstart, brev_start, brev_k, bfx, bfy, bti, btj,
                  has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                  xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad):
    n = pos.shape[0]
    md = 0.0
    b = -1
    for i in range(c * chunk, min(n, (c + 1) * chunk)):
        sx, sy, st = gather(i, start, rev_start, rev_k, fx, fy, ti, tj)
        if has_bonds:
            bx, by, bt = gather(i, bstart, brev_start, brev_k, bfx, bfy, bti, btj)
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
           start, rev_start, rev_k, fx, fy, ti, tj,
           has_bonds, bstart, brev_start, brev_k, bfx, bfy, bti, btj,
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
                      start, rev_start, rev_k, fx, fy, ti, tj,
                      has_bonds, bstart, brev_start, brev_k, bfx, bfy, bti, btj,
                      has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                      xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad)
    return _reduce(maxd2, bad)


@njit(**NUMBA_OPTS)
def update_serial(pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
                  start, rev_start, rev_k, fx, fy, ti, tj,
                  has_bonds, bstart, brev_start, brev_k, bfx, bfy, bti, btj,
                  has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                  xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad):
    """Serial twin of ``update`` (identical results)."""
    for c in range(maxd2.shape[0]):
        _update_chunk(c, pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
                      start, rev_start, rev_k, fx, fy, ti, tj,
                      has_bonds, bstart, brev_start, brev_k, bfx, bfy, bti, btj,
                      has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                      xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad)
    return _reduce(maxd2, bad)


@njit(**NUMBA_OPTS)
def advance(n_steps, step0, parallel, rolling, has_bonds,
            pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
            start, pj, rev_start, rev_k, xi, theta,
            kn_t, ks_t, mu_t, beta_t, mur_t, fx, fy, ti, tj,
            bstart, bj, brev_start, brev_k, d0, xi_b, intact, kbn_t, kbs_t, sn_t, ss_t,
            bfx, bfy, bti, btj, break_step, break_mode, break_x, break_y,
            has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t, xi_w, theta_w,
            gx, gy, alpha, dt, time, pos_ref, vlim2, chunk, maxd2, bad,
            wall_speed, wall_travel, half_skin):
    """Run up to ``n_steps`` steps without returning to Python.

    The loop stops early after a step that (a) produced a bad particle, (b)
    broke bonds (so the caller records them), or (c) invalidated the neighbour
    list (a particle moved more than half the skin) or the near-wall flags (the
    walls moved more than half the skin).  The
    specialised kernels are chosen by the flags once per step (``rolling``,
    ``has_bonds``, ``parallel``): the bond kernel is not called without bonds
    and the plain pair kernel contains no rolling code.

    Returns (steps done, time, wall_travel, bad row or -1, bonds broken in the
    last step, rebuild needed, number of bond-kernel calls); the caller
    refreshes the near-wall flags when wall_travel > half_skin.
    """
    half2 = half_skin * half_skin
    nw = wp0.shape[0]
    bond_calls = 0
    for s in range(n_steps):
        if rolling:
            if parallel:
                pair_forces_rolling(pos, vel, omega, radius, mass, material, nmat, start, pj,
                                    kn_t, ks_t, mu_t, beta_t, mur_t, dt, xi, theta, fx, fy, ti, tj)
            else:
                pair_forces_rolling_serial(pos, vel, omega, radius, mass, material, nmat, start, pj,
                                           kn_t, ks_t, mu_t, beta_t, mur_t, dt, xi, theta, fx, fy, ti, tj)
        else:
            if parallel:
                pair_forces(pos, vel, omega, radius, mass, material, nmat, start, pj,
                            kn_t, ks_t, mu_t, beta_t, dt, xi, fx, fy, ti, tj)
            else:
                pair_forces_serial(pos, vel, omega, radius, mass, material, nmat, start, pj,
                                   kn_t, ks_t, mu_t, beta_t, dt, xi, fx, fy, ti, tj)
        nbroken = 0
        if has_bonds:
            bond_calls += 1
            if parallel:
                nbroken = bond_forces(pos, vel, omega, radius, mass, material, nmat, bstart, bj,
                                      d0, xi_b, intact, kbn_t, kbs_t, sn_t, ss_t, beta_t, dt, step0 + s + 1,
                                      bfx, bfy, bti, btj, break_step, break_mode, break_x, break_y)
            else:
                nbroken = bond_forces_serial(pos, vel, omega, radius, mass, material, nmat, bstart, bj,
                                             d0, xi_b, intact, kbn_t, kbs_t, sn_t, ss_t, beta_t, dt,
                                             step0 + s + 1, bfx, bfy, bti, btj, break_step, break_mode,
                                             break_x, break_y)
        if parallel:
            md2, b = update(pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
                            start, rev_start, rev_k, fx, fy, ti, tj,
                            has_bonds, bstart, brev_start, brev_k, bfx, bfy, bti, btj,
                            has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                            xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk, maxd2, bad)
        else:
            md2, b = update_serial(pos, vel, omega, radius, mass, inv_mass, inv_inertia, material, nmat,
                                   start, rev_start, rev_k, fx, fy, ti, tj,
                                   has_bonds, bstart, brev_start, brev_k, bfx, bfy, bti, btj,
                                   has_walls, near, wp0, wp1, wvel, wkn_t, wks_t, wmu_t, wbeta_t, wmur_t,
                                   xi_w, theta_w, rolling, gx, gy, alpha, dt, pos_ref, vlim2, chunk,
                                   maxd2, bad)
        if wall_speed > 0.0:
            for w in range(nw):
                for c in range(2):
                    dx = wvel[w, c] * dt
                    wp0[w, c] += dx
                    wp1[w, c] += dx
            wall_travel += wall_speed * dt
        time += dt
        if b >= 0 or nbroken > 0 or md2 > half2 or wall_travel > half_skin:
            return s + 1, time, wall_travel, b, nbroken, md2 > half2, bond_calls
    return n_steps, time, wall_travel, -1, 0, False, bond_calls
