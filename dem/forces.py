"""Pair loop, bond loop and wall contacts -> per-contact forces, gathered per particle.

Thread safety and determinism: every parallel loop writes only to its own
slots.  The force kernels run over the half list (each contact once) and store
the contact force and the two torques per contact (``f[k] = fx, fy, ti, tj``,
an (P, 4) array: interleaved, so that the gather's indirect reads of a contact
touch one cache line instead of four).  The sum of the contacts where a particle
is the i side (contiguous in the CSR list) is made by the force kernel of its
own row as it goes (``fs[i]``, (N, 6): pairs, then bonds), and ``gather`` then
takes, in the update, the contacts where it is the j side (``rev_k``), always
in the same order (the same sums, to the bit, as summing both sides in the
update: it saves the update a second pass over f and two short loops per
particle, whose unpredictable exits cost more than the adds).  No atomics, no
per-thread buffers, and the result does not depend on the number of threads
(bit for bit), which the checkpoint/resume guarantee relies on.  The cost is
one extra pass over the per-contact arrays, cheaper than computing every
contact twice with a full list.

The contact forces of one row i are ``pair_row`` (its listed pairs) and
``bond_row`` (its bonds): inline functions, called by the ONE step loop
(``integrate.step_loop``, one loop over the rows for pairs and bonds: one
parallel region per step for all contact forces).  Their arguments, the same
for every variant (two of them, reff/mur and mures/slip_c, unused without
rolling or softening: pass any arrays of the right type, e.g. (0,)):
pos, vel (N, 2); omega, radius (N,); material (N,) int32; nmat M; start (N+1,),
pj (P,) the half list; kn_t, ks_t, mu_t, mur_t, mures_t flattened (M*M,) pair
tables (mures_t the residual friction of slip softening, slip_c its slip scale,
m); cn, cs, reff (P,) the pairs' dashpots and effective radii
(``pair_constants``); dt; xi, theta, slip (P,) tangential / rolling /
plastic-slip history, updated in place; f (P, 4) out: per contact force on i
(x, y, N) and torques on i and j (N m); the bonds (CSR by their i particle over
the first bstart[N] bonds, the ones that may still be intact): bstart (N+1,),
bj, d0 (rest distance), xi_b (shear displacement), intact (bool), cbn, cbs
(dashpots, ``bond_constants``) (B,); kbn_t, kbs_t, sn_t, ss_t (M*M,) bond
tables; step (the step number recorded at a break); bf (B, 4) out like f;
break_step, break_mode (1 tension, 2 shear), break_x, break_y (B,): a bond that
breaks gets intact False and these (nothing is counted here, so the step loop
need not stop at a break); fs (N, 6) out: row i's sums of f[k, :3] over its
pairs (columns 0-2, ``pair_row``) and of bf[k, :3] over its bonds (3-5,
``bond_row``).  Rolling resistance and slip-softening friction are
compile-time flags of ``pair_row`` (constants of the step loop's variant), so
the plain variant contains no rolling or softening code.  What does not change
while a list (or bond index) is valid -- dashpots, effective radii -- is
computed once then (``pair_constants``, ``bond_constants``), with the same
arithmetic.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .config import INLINE, NUMBA_OPTS, NUMBA_PAR_OPTS
from .contact import bond_force, contact_law, contact_law_damped, dashpot, dashpots, rolling_torque, softened_friction


@njit(**INLINE)
def pair_row(i, pos, vel, omega, radius, material, nmat, start, pj,
              kn_t, ks_t, mu_t, cn_a, cs_a, reff_a, mur_t, dt, xi, theta, f, rolling,
              softening, mures_t, slip_c, slip, fs):
    xi_ = pos[i, 0]
    yi_ = pos[i, 1]
    ri = radius[i]
    wi = omega[i]
    mat_i = material[i] * nmat
    # the i side's sums of this row's contact forces, in list order (what the update's gather
    # summed first; a pair out of contact adds +0.0, which changes no sum: left out)
    sx = 0.0
    sy = 0.0
    st = 0.0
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
            f[k, 0] = 0.0
            f[k, 1] = 0.0
            f[k, 2] = 0.0
            f[k, 3] = 0.0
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
        fx = -fn * nx - ft * ny
        fy = -fn * ny + ft * nx
        f[k, 0] = fx
        f[k, 1] = fy
        tqi = li * ft
        tqj = lj * ft
        if rolling:
            reff = reff_a[k]
            m, th = rolling_torque(theta[k], wi - omega[j], dt, ks * reff * reff,
                                   mur_t[p] * reff * fnp)
            theta[k] = th
            tqi -= m
            tqj += m
        f[k, 2] = tqi
        f[k, 3] = tqj
        sx += fx
        sy += fy
        st += tqi
    fs[i, 0] = sx
    fs[i, 1] = sy
    fs[i, 2] = st


@njit(**INLINE)
def bond_row(i, pos, vel, omega, radius, material, nmat, bstart, bj,
              d0, xi_b, intact, kbn_t, kbs_t, sn_t, ss_t, cbn_a, cbs_a, dt, step,
              bf, break_step, break_mode, break_x, break_y, fs):
    sx = 0.0   # the i side's sums of this row's bond forces (as pair_row; into fs[i, 3:6])
    sy = 0.0
    st = 0.0
    for k in range(bstart[i], bstart[i + 1]):
        if not intact[k]:
            bf[k, 0] = 0.0
            bf[k, 1] = 0.0
            bf[k, 2] = 0.0
            bf[k, 3] = 0.0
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
        fn, ft, xk, mode = bond_force(d0[k], d, xi_b[k], vn, vt, dt, kbn_t[p], kbs_t[p], cbn_a[k], cbs_a[k],
                                      sn_t[p], ss_t[p])
        xi_b[k] = xk
        if mode != 0:
            intact[k] = False
            break_step[k] = step
            break_mode[k] = mode
            break_x[k] = pos[i, 0] + li * nx
            break_y[k] = pos[i, 1] + li * ny
        fx = -fn * nx - ft * ny
        fy = -fn * ny + ft * nx
        tqi = li * ft
        bf[k, 0] = fx
        bf[k, 1] = fy
        bf[k, 2] = tqi
        bf[k, 3] = lj * ft
        sx += fx
        sy += fy
        st += tqi
    fs[i, 3] = sx
    fs[i, 4] = sy
    fs[i, 5] = st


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


@njit(**NUMBA_OPTS)
def bond_constants(bi, bj, mass, material, nmat, kbn_t, kbs_t, beta_t, cbn, cbs):
    """The dashpots cbn, cbs (kg/s) of each bond k (rows bi[k], bj[k]) into the arrays given:
    like ``pair_constants``, once per bond index (at every particle reordering) instead of
    two square roots and a division per bond and step, with the kernel's former arithmetic
    (no dashpot when the pair's beta is 0), so the forces are the same to the last bit."""
    for k in range(bj.shape[0]):
        i = bi[k]
        j = bj[k]
        p = material[i] * nmat + material[j]
        beta = beta_t[p]
        meff = mass[i] * mass[j] / (mass[i] + mass[j])
        cbn[k] = dashpot(beta, meff, kbn_t[p]) if beta > 0.0 else 0.0
        cbs[k] = dashpot(beta, meff, kbs_t[p]) if beta > 0.0 else 0.0


@njit(**INLINE)
def gather(sx, sy, st, i, rev_start, rev_k, f):
    """The per-contact forces f (P, 4) on particle i where it is the j side, subtracted (torques
    added) in fixed order from its i-side sums (sx, sy, st), which the force kernels summed for its
    own row (``pair_row`` / ``bond_row``: ``fs``).  Returns (Fx, Fy, T)."""
    for q in range(rev_start[i], rev_start[i + 1]):
        k = rev_k[q]
        sx -= f[k, 0]
        sy -= f[k, 1]
        st += f[k, 3]
    return sx, sy, st


@njit(**INLINE)
def wall_gap(px, py, ri, wp0, wp1, w):
    """Particle (centre px, py, radius ri) against wall segment w: (d2, d, nx, ny), d2 the squared
    distance to the segment's closest point; when d2 < ri**2 also d = sqrt(d2) and the unit normal n
    towards the wall (a centre exactly on the wall gets the segment's left normal).  The one geometry
    of the contact kernel and of the elastic wall-force readout."""
    ex = wp1[w, 0] - wp0[w, 0]
    ey = wp1[w, 1] - wp0[w, 1]
    s = ((px - wp0[w, 0]) * ex + (py - wp0[w, 1]) * ey) / (ex * ex + ey * ey)
    s = min(max(s, 0.0), 1.0)
    dx = wp0[w, 0] + s * ex - px
    dy = wp0[w, 1] + s * ey - py
    d2 = dx * dx + dy * dy
    if d2 >= ri * ri:
        return d2, 0.0, 0.0, 0.0
    d = math.sqrt(d2)
    if d > 0.0:
        return d2, d, dx / d, dy / d
    el = math.sqrt(ex * ex + ey * ey)
    return d2, d, ey / el, -ex / el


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
        d2, d, nx, ny = wall_gap(px, py, ri, wp0, wp1, w)
        if d2 >= ri * ri:
            xi_w[i, w] = 0.0
            if rolling:
                theta_w[i, w] = 0.0
            continue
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


@njit(**NUMBA_OPTS)
def elastic_wall_forces(pos, radius, material, nmat, wp0, wp1, wkn_t, wks_t, xi_w):
    """Force (Fx, Fy) of the particles on each wall, (W, 2): the elastic parts of :func:`wall_contacts`
    (``kn * overlap`` along the normal, ``ks * xi`` from the stored history; no dashpots), same geometry
    and tables (``w * nmat + material``), all walls in one pass over the particles."""
    nw = wp0.shape[0]
    out = np.zeros((nw, 2))
    for i in range(pos.shape[0]):
        px = pos[i, 0]
        py = pos[i, 1]
        ri = radius[i]
        for w in range(nw):
            d2, d, nx, ny = wall_gap(px, py, ri, wp0, wp1, w)
            if d2 >= ri * ri:
                continue
            p = w * nmat + material[i]
            fn = wkn_t[p] * (ri - d)
            ft = wks_t[p] * xi_w[i, w]
            # on the particle: -fn n + ft (-ny, nx); on the wall the opposite
            out[w, 0] += fn * nx + ft * ny
            out[w, 1] += fn * ny - ft * nx
    return out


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
