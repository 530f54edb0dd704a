"""Pair loop, bond loop and wall contacts -> per-contact forces, gathered per particle.

Thread safety and determinism: every parallel loop writes only to its own
slots.  The pair (and bond) kernels run over the half list (each contact once)
and store the contact force and the two torques per contact (``fx, fy, ti,
tj``, arrays of the list's length); ``gather`` then sums, for each particle, the
contacts where it is the i side (contiguous in the CSR list) and those where
it is the j side (``rev_k``), always in the same order.  No atomics, no
per-thread buffers, and the result does not depend on the number of threads
(bit for bit), which the checkpoint/resume guarantee relies on.  The cost is
one extra pass over the per-contact arrays, cheaper than computing every
contact twice with a full list.

Rolling resistance is a separate kernel (``pair_forces_rolling``) sharing the
inline body with a compile-time constant, so the plain kernel contains no
rolling code; slip-softening friction likewise (``pair_forces_soft``,
``pair_forces_rolling_soft``).  Without bonds the bond kernel is never called.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .config import INLINE, NUMBA_OPTS, NUMBA_PAR_OPTS
from .contact import bond_force, contact_law, contact_law_damped, dashpot, dashpots, rolling_torque, softened_friction



@njit(**INLINE)
def _pair_row(i, pos, vel, omega, radius, mass, material, nmat, start, pj,
              kn_t, ks_t, mu_t, cn_a, cs_a, reff_a, mur_t, dt, xi, theta, fx, fy, ti, tj, rolling,
              softening, mures_t, slip_c, slip):
    xi_ = pos[i, 0]
    yi_ = pos[i, 1]
    ri = radius[i]
    wi = omega[i]
    mat_i = material[i] * nmat
    for k in range(start[i], start[i + 1]):
        j = pj[k]
        dx = pos[j, 0] - xi_
        dy = pos[j, 1] - yi_
        rj = radius[j]
        rs = ri + rj
        d2 = dx * dx + dy * dy
        if d2 >= rs * rs:
            xi[k] = 0.0
            if rolling:
                theta[k] = 0.0
            if softening:
                slip[k] = 0.0
            fx[k] = 0.0
            fy[k] = 0.0
            ti[k] = 0.0
            tj[k] = 0.0
            continue
        d = math.sqrt(d2)
        if d > 0.0:
            nx = dx / d
            ny = dy / d
        else:  # coincident centres: any direction will do, pick x
            nx = 1.0
            ny = 0.0
        delta = rs - d
        # lever arms to the contact point (middle of the overlap): li + lj = d,
        # so the contact torques balance x_i x F_i + x_j x F_j exactly
        li = ri - 0.5 * delta
        lj = rj - 0.5 * delta
        dvx = vel[j, 0] - vel[i, 0]
        dvy = vel[j, 1] - vel[i, 1]
        vn = dvx * nx + dvy * ny
        vt = dvy * nx - dvx * ny - (wi * li + omega[j] * lj)
        p = mat_i + material[j]
        kn = kn_t[p]
        ks = ks_t[p]
        if softening:
            mu = softened_friction(mu_t[p], mures_t[p], slip[k], slip_c)
        else:
            mu = mu_t[p]
        fn, fnp, ft, xk = contact_law_damped(delta, vn, vt, xi[k], dt, kn, ks, cn_a[k], cs_a[k], mu)
        if softening:   # plastic slip: what the Coulomb cap took off the trial spring
            slip[k] += abs(xi[k] + vt * dt - xk)
        xi[k] = xk
        fx[k] = -fn * nx - ft * ny
        fy[k] = -fn * ny + ft * nx
        tqi = li * ft
        tqj = lj * ft
        if rolling:
            reff = reff_a[k]
            m, th = rolling_torque(theta[k], wi - omega[j], dt, ks * reff * reff,
                                   mur_t[p] * reff * fnp)
            theta[k] = th
            tqi -= m
            tqj += m
        ti[k] = tqi
        tj[k] = tqj


@njit(**NUMBA_PAR_OPTS)
def pair_forces(pos, vel, omega, radius, mass, material, nmat, start, pj,
                kn_t, ks_t, mu_t, cn, cs, dt, xi, fx, fy, ti, tj):
    """Contact forces of all listed pairs (no rolling resistance), parallel.

    pos, vel (N, 2); omega, radius, mass (N,); material (N,) int32; start (N+1,),
    pj (P,) half list; *_t flattened (M*M,) pair tables; cn, cs (P,) the pairs'
    dashpots (``pair_constants``); xi (P,) tangential history, updated in place.  Outputs (P,): fx, fy force on i (N), ti, tj
    torques on i and j (N m).
    """
    n = start.shape[0] - 1
    dummy = xi[:0]
    for i in prange(n):
        _pair_row(i, pos, vel, omega, radius, mass, material, nmat, start, pj,
                  kn_t, ks_t, mu_t, cn, cs, dummy, cn, dt, xi, dummy, fx, fy, ti, tj, False,
                  False, mu_t, 1.0, dummy)


@njit(**NUMBA_OPTS)
def pair_forces_serial(pos, vel, omega, radius, mass, material, nmat, start, pj,
                       kn_t, ks_t, mu_t, cn, cs, dt, xi, fx, fy, ti, tj):
    """Serial twin of ``pair_forces`` (small systems: no thread launch cost)."""
    n = start.shape[0] - 1
    dummy = xi[:0]
    for i in range(n):
        _pair_row(i, pos, vel, omega, radius, mass, material, nmat, start, pj,
                  kn_t, ks_t, mu_t, cn, cs, dummy, cn, dt, xi, dummy, fx, fy, ti, tj, False,
                  False, mu_t, 1.0, dummy)


@njit(**NUMBA_PAR_OPTS)
def pair_forces_rolling(pos, vel, omega, radius, mass, material, nmat, start, pj,
                        kn_t, ks_t, mu_t, cn, cs, reff, mur_t, dt, xi, theta, fx, fy, ti, tj):
    """As ``pair_forces`` plus rolling resistance (theta (P,) rolling history, reff (P,)
    the pairs' effective radii from ``pair_constants``)."""
    n = start.shape[0] - 1
    for i in prange(n):
        _pair_row(i, pos, vel, omega, radius, mass, material, nmat, start, pj,
                  kn_t, ks_t, mu_t, cn, cs, reff, mur_t, dt, xi, theta, fx, fy, ti, tj, True,
                  False, mu_t, 1.0, theta[:0])


@njit(**NUMBA_OPTS)
def pair_forces_rolling_serial(pos, vel, omega, radius, mass, material, nmat, start, pj,
                               kn_t, ks_t, mu_t, cn, cs, reff, mur_t, dt, xi, theta, fx, fy, ti, tj):
    """Serial twin of ``pair_forces_rolling``."""
    n = start.shape[0] - 1
    for i in range(n):
        _pair_row(i, pos, vel, omega, radius, mass, material, nmat, start, pj,
                  kn_t, ks_t, mu_t, cn, cs, reff, mur_t, dt, xi, theta, fx, fy, ti, tj, True,
                  False, mu_t, 1.0, theta[:0])


@njit(**NUMBA_PAR_OPTS)
def pair_forces_soft(pos, vel, omega, radius, mass, material, nmat, start, pj,
                     kn_t, ks_t, mu_t, cn, cs, mures_t, slip_c, dt, xi, slip, fx, fy, ti, tj):
    """As ``pair_forces`` with slip-softening friction (``mures_t`` (M*M,) residual
    friction, ``slip_c`` slip scale (m), ``slip`` (P,) accumulated plastic slip,
    updated in place; contact.py)."""
    n = start.shape[0] - 1
    dummy = xi[:0]
    for i in prange(n):
        _pair_row(i, pos, vel, omega, radius, mass, material, nmat, start, pj,
                  kn_t, ks_t, mu_t, cn, cs, dummy, cn, dt, xi, dummy, fx, fy, ti, tj, False,
                  True, mures_t, slip_c, slip)


@njit(**NUMBA_OPTS)
def pair_forces_soft_serial(pos, vel, omega, radius, mass, material, nmat, start, pj,
                            kn_t, ks_t, mu_t, cn, cs, mures_t, slip_c, dt, xi, slip, fx, fy, ti, tj):
    """Serial twin of ``pair_forces_soft``."""
    n = start.shape[0] - 1
    dummy = xi[:0]
    for i in range(n):
        _pair_row(i, pos, vel, omega, radius, mass, material, nmat, start, pj,
                  kn_t, ks_t, mu_t, cn, cs, dummy, cn, dt, xi, dummy, fx, fy, ti, tj, False,
                  True, mures_t, slip_c, slip)


@njit(**NUMBA_PAR_OPTS)
def pair_forces_rolling_soft(pos, vel, omega, radius, mass, material, nmat, start, pj,
                             kn_t, ks_t, mu_t, cn, cs, reff, mur_t, mures_t, slip_c, dt, xi, theta, slip,
                             fx, fy, ti, tj):
    """Rolling resistance and slip-softening friction."""
    n = start.shape[0] - 1
    for i in prange(n):
        _pair_row(i, pos, vel, omega, radius, mass, material, nmat, start, pj,
                  kn_t, ks_t, mu_t, cn, cs, reff, mur_t, dt, xi, theta, fx, fy, ti, tj, True,
                  True, mures_t, slip_c, slip)


@njit(**NUMBA_OPTS)
def pair_forces_rolling_soft_serial(pos, vel, omega, radius, mass, material, nmat, start, pj,
                                    kn_t, ks_t, mu_t, cn, cs, reff, mur_t, mures_t, slip_c, dt, xi, theta, slip,
                                    fx, fy, ti, tj):
    """Serial twin of ``pair_forces_rolling_soft``."""
    n = start.shape[0] - 1
    for i in range(n):
        _pair_row(i, pos, vel, omega, radius, mass, material, nmat, start, pj,
                  kn_t, ks_t, mu_t, cn, cs, reff, mur_t, dt, xi, theta, fx, fy, ti, tj, True,
                  True, mures_t, slip_c, slip)


@njit(**NUMBA_OPTS)
def pair_constants(start, pj, radius, mass, material, nmat, kn_t, ks_t, beta_t, rolling, cn, cs, reff):
    """What the contact law of each listed pair needs that does not change while the list is
    valid: the dashpots cn, cs (kg/s) and, with rolling, the effective radius reff (m), into
    the (P,) arrays given (reff (0,) without rolling).  Once per neighbour list instead of
    in every step (two square roots and two divisions per contact and step), with the same
    arithmetic, so the forces are the same to the last bit."""
    n = start.shape[0] - 1
    for i in range(n):
        ri = radius[i]
        mi = mass[i]
        mat_i = material[i] * nmat
        for k in range(start[i], start[i + 1]):
            j = pj[k]
            p = mat_i + material[j]
            mj = mass[j]
            cn[k], cs[k] = dashpots(beta_t[p], mi * mj / (mi + mj), kn_t[p], ks_t[p])
            if rolling:
                rj = radius[j]
                reff[k] = ri * rj / (ri + rj)


@njit(**INLINE)
def _bond_row(i, pos, vel, omega, radius, mass, material, nmat, bstart, bj,
              d0, xi_b, intact, kbn_t, kbs_t, sn_t, ss_t, beta_t, dt, step,
              fx, fy, ti, tj, break_step, break_mode, break_x, break_y):
    for k in range(bstart[i], bstart[i + 1]):
        if not intact[k]:
            fx[k] = 0.0
            fy[k] = 0.0
            ti[k] = 0.0
            tj[k] = 0.0
            continue
        j = bj[k]
        dx = pos[j, 0] - pos[i, 0]
        dy = pos[j, 1] - pos[i, 1]
        d = math.sqrt(dx * dx + dy * dy)
        if d > 0.0:
            nx = dx / d
            ny = dy / d
        else:
            nx = 1.0
            ny = 0.0
        ri = radius[i]
        rj = radius[j]
        li = 0.5 * (d + ri - rj)   # lever arms to the bond's contact point, li + lj = d
        lj = d - li
        dvx = vel[j, 0] - vel[i, 0]
        dvy = vel[j, 1] - vel[i, 1]
        vn = dvx * nx + dvy * ny
        vt = dvy * nx - dvx * ny - (omega[i] * li + omega[j] * lj)
        p = material[i] * nmat + material[j]
        kbn = kbn_t[p]
        kbs = kbs_t[p]
        beta = beta_t[p]
        meff = mass[i] * mass[j] / (mass[i] + mass[j])
        cbn = dashpot(beta, meff, kbn) if beta > 0.0 else 0.0
        cbs = dashpot(beta, meff, kbs) if beta > 0.0 else 0.0
        fn, ft, xk, mode = bond_force(d0[k], d, xi_b[k], vn, vt, dt, kbn, kbs, cbn, cbs,
                                      sn_t[p], ss_t[p])
        xi_b[k] = xk
        if mode != 0:
            intact[k] = False
            break_step[k] = step
            break_mode[k] = mode
            break_x[k] = pos[i, 0] + li * nx
            break_y[k] = pos[i, 1] + li * ny
        fx[k] = -fn * nx - ft * ny
        fy[k] = -fn * ny + ft * nx
        ti[k] = li * ft
        tj[k] = lj * ft


@njit(**NUMBA_PAR_OPTS)
def bond_forces(pos, vel, omega, radius, mass, material, nmat, bstart, bj,
                d0, xi_b, intact, kbn_t, kbs_t, sn_t, ss_t, beta_t, dt, step,
                fx, fy, ti, tj, break_step, break_mode, break_x, break_y):
    """Forces of the contact bonds (CSR by their i particle like the pairs).

    bstart (N+1,) over the first bstart[N] bonds (the ones that may still be
    intact; later ones are broken and inert), bj (B,); d0 (B,) rest distance
    (m); xi_b (B,) bond shear displacement; intact (B,) bool.  A bond that
    breaks this step gets intact False, break_step = step, break_mode 1
    (tension) / 2 (shear) and break_x/y the contact point: the caller finds
    the breaks of a call by ``break_step`` (nothing is counted here, so the
    step loop need not stop at a break and no per-step scratch is allocated).
    Bond tables are the flattened (M*M,) pair tables.
    """
    n = bstart.shape[0] - 1
    for i in prange(n):
        _bond_row(i, pos, vel, omega, radius, mass, material, nmat, bstart, bj,
                  d0, xi_b, intact, kbn_t, kbs_t, sn_t, ss_t, beta_t, dt, step,
                  fx, fy, ti, tj, break_step, break_mode, break_x, break_y)


@njit(**NUMBA_OPTS)
def bond_forces_serial(pos, vel, omega, radius, mass, material, nmat, bstart, bj,
                       d0, xi_b, intact, kbn_t, kbs_t, sn_t, ss_t, beta_t, dt, step,
                       fx, fy, ti, tj, break_step, break_mode, break_x, break_y):
    """Serial twin of ``bond_forces``."""
    n = bstart.shape[0] - 1
    for i in range(n):
        _bond_row(i, pos, vel, omega, radius, mass, material, nmat, bstart, bj,
                  d0, xi_b, intact, kbn_t, kbs_t, sn_t, ss_t, beta_t, dt, step,
                  fx, fy, ti, tj, break_step, break_mode, break_x, break_y)


@njit(**INLINE)
def gather(i, start, rev_start, rev_k, fx, fy, ti, tj):
    """Sum of the per-contact forces on particle i (fixed order). Returns (Fx, Fy, T)."""
    sx = 0.0
    sy = 0.0
    st = 0.0
    for k in range(start[i], start[i + 1]):
        sx += fx[k]
        sy += fy[k]
        st += ti[k]
    for q in range(rev_start[i], rev_start[i + 1]):
        k = rev_k[q]
        sx -= fx[k]
        sy -= fy[k]
        st += tj[k]
    return sx, sy, st


@njit(**INLINE)
def wall_contacts(i, pos, vel, omega, radius, mass, mat_i, nmat, wp0, wp1, wvel,
                  wkn_t, wks_t, wmu_t, wbeta_t, wmur_t, dt, xi_w, theta_w, rolling):
    """Forces of all walls on particle i; history xi_w/theta_w (N, W) row i updated.

    Wall tables are flattened (W*M,) with entry ``w * nmat + material``.
    Returns (Fx, Fy, T).
    """
    sx = 0.0
    sy = 0.0
    st = 0.0
    px = pos[i, 0]
    py = pos[i, 1]
    ri = radius[i]
    for w in range(wp0.shape[0]):
        ex = wp1[w, 0] - wp0[w, 0]
        ey = wp1[w, 1] - wp0[w, 1]
        s = ((px - wp0[w, 0]) * ex + (py - wp0[w, 1]) * ey) / (ex * ex + ey * ey)
        s = min(max(s, 0.0), 1.0)
        dx = wp0[w, 0] + s * ex - px
        dy = wp0[w, 1] + s * ey - py
        d2 = dx * dx + dy * dy
        if d2 >= ri * ri:
            xi_w[i, w] = 0.0
            if rolling:
                theta_w[i, w] = 0.0
            continue
        d = math.sqrt(d2)
        if d > 0.0:
            nx = dx / d
            ny = dy / d
        else:  # centre exactly on the wall: push along the segment's left normal
            el = math.sqrt(ex * ex + ey * ey)
            nx = ey / el
            ny = -ex / el
        delta = ri - d
        dvx = wvel[w, 0] - vel[i, 0]
        dvy = wvel[w, 1] - vel[i, 1]
        vn = dvx * nx + dvy * ny
        vt = dvy * nx - dvx * ny - omega[i] * d   # lever arm: centre to the wall contact point
        p = w * nmat + mat_i
        kn = wkn_t[p]
        ks = wks_t[p]
        beta = wbeta_t[p]
        fn, fnp, ft, xk = contact_law(delta, vn, vt, xi_w[i, w], dt, kn, ks, beta, mass[i], wmu_t[p])
        xi_w[i, w] = xk
        sx += -fn * nx - ft * ny
        sy += -fn * ny + ft * nx
        st += d * ft
        if rolling:
            mr, th = rolling_torque(theta_w[i, w], omega[i], dt, ks * ri * ri, wmur_t[p] * ri * fnp)
            theta_w[i, w] = th
            st -= mr
    return sx, sy, st


@njit(**NUMBA_PAR_OPTS)
def overlap_count(pos, radius, start, pj):
    """Number of listed pairs in contact (overlap > 0) per particle (N,) int64 (both sides)."""
    n = start.shape[0] - 1
    cnt = np.zeros(n, np.int64)
    for i in prange(n):
        for k in range(start[i], start[i + 1]):
            j = pj[k]
            dx = pos[j, 0] - pos[i, 0]
            dy = pos[j, 1] - pos[i, 1]
            rs = radius[i] + radius[j]
            if dx * dx + dy * dy < rs * rs:
                cnt[i] += 1
    # j sides serially (few operations; keeps the parallel loop race free)
    for i in range(n):
        for k in range(start[i], start[i + 1]):
            j = pj[k]
            dx = pos[j, 0] - pos[i, 0]
            dy = pos[j, 1] - pos[i, 1]
            rs = radius[i] + radius[j]
            if dx * dx + dy * dy < rs * rs:
                cnt[j] += 1
    return cnt
