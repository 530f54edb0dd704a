"""Contact laws for ONE contact, as small inline numba functions.

Conventions for a contact between i and j (or i and a wall, with j the wall):
``n`` is the unit vector from i to j, ``t = (-n_y, n_x)`` the tangent,
overlap ``delta = r_i + r_j - |x_j - x_i|`` (> 0 in contact).  Relative
velocities are those of j's contact point with respect to i's:

    vn = (v_j - v_i) . n                       (< 0 approaching)
    vt = (v_j - v_i) . t - (omega_i l_i + omega_j l_j)

with lever arms ``l_i = r_i - delta/2``, ``l_j = r_j - delta/2`` to the contact
point in the middle of the overlap (``l_i + l_j = |x_j - x_i|``; for a wall
``l_i`` is the distance to the wall).  Forces returned are scalars along n and t,
acting on i as ``-Fn n + Ft t`` and on j as the opposite; the tangential force
gives torques ``l_i Ft`` on i and ``l_j Ft`` on j (both the same sign), so the
total angular momentum is conserved exactly.

* Normal: linear spring-dashpot ``Fn = kn delta - cn vn``.  The spring never
  pulls (no contact force when delta <= 0).  While delta > 0 the dashpot may
  make Fn slightly negative at the very end of unloading; this is PFC's
  default dashpot mode (full normal) and LAMMPS gran/hooke, and it is what makes
  the restitution exactly ``e`` for ``beta = -ln e / sqrt(pi^2 + ln^2 e)``.
  Friction and rolling caps use ``max(Fn, 0)``.
* Tangential: incremental spring with history ``xi`` (m, scalar along t).  In
  2D the tangent plane is one-dimensional, so keeping xi as a scalar in the
  contact frame *is* the rotation of the history into the current frame (it
  turns with the contact).  ``Ft = ks xi + cs vt``, capped at ``mu max(Fn, 0)``
  (Coulomb); on sliding the spring is reset to ``xi = Ft / ks`` (no elastic
  energy beyond the cap) -- as PFC's slip.
* Slip softening (optional): the friction coefficient of a particle pair
  falls linearly with the plastic slip ``s`` accumulated at the contact (m,
  sum of ``|xi_trial - xi|`` over the steps where the Coulomb cap is hit, reset
  when the contact opens), from ``mu`` to ``mu_res`` over the slip scale
  ``s_c``: ``mu(s) = mu_res + (mu - mu_res) max(0, 1 - s / s_c)``
  (:func:`softened_friction`).  A new contact starts at the peak.
* Rolling resistance (optional): spring-slider on the relative rotation
  ``theta`` (rad) of i with respect to j, ``M = -kr theta`` on i and ``+kr theta``
  on j, with ``kr = ks r_eff^2`` and cap ``mu_r r_eff max(Fn, 0)``,
  ``r_eff = r_i r_j / (r_i + r_j)`` (r_i for a wall); the type-A model of
  Ai et al. (2011) without the viscous part.
* Contact bond (cohesion) acting in parallel with the contact: normal and shear
  springs ``kbn``, ``kbs`` at rest when the bond is made (rest distance d0),
  carrying tension and shear; it breaks irreversibly when its tensile force
  exceeds the normal strength (mode 1, 'tension') or its shear force the shear
  strength (mode 2, 'shear'); strengths in N per metre of thickness.  No bond
  moment (PFC's contact bond).
"""
from __future__ import annotations

import math

from numba import njit

from .config import INLINE



@njit(**INLINE)
def dashpot(beta, m_eff, k):
    """Dashpot coefficient c = 2 beta sqrt(m_eff k) (kg/s)."""
    return 2.0 * beta * math.sqrt(m_eff * k)


@njit(**INLINE)
def normal_force(kn, cn, delta, vn):
    """Normal force magnitude (N, > 0 repulsive) of the spring-dashpot."""
    return kn * delta - cn * vn


@njit(**INLINE)
def dashpots(beta, m_eff, kn, ks):
    """Normal and tangential dashpot coefficients (cn, cs) (kg/s) of damping ratio
    ``beta`` (0: none) for the effective mass ``m_eff``."""
    if beta > 0.0:
        return dashpot(beta, m_eff, kn), dashpot(beta, m_eff, ks)
    return 0.0, 0.0


@njit(**INLINE)
def contact_law(delta, vn, vt, xi, dt, kn, ks, beta, m_eff, mu):
    """The contact law of a particle pair or a particle and a wall, in one place.

    Linear spring-dashpot normal force (damping ratio ``beta`` of the effective
    mass ``m_eff``) and the incremental tangential spring-dashpot with the
    Coulomb cap ``mu * max(Fn, 0)``.  ``delta`` overlap (m), ``vn``/``vt``
    normal/tangential relative velocity, ``xi`` tangential history.
    Returns (Fn, max(Fn, 0), Ft, xi_new); Fn > 0 repulsive.
    """
    cn, cs = dashpots(beta, m_eff, kn, ks)
    return contact_law_damped(delta, vn, vt, xi, dt, kn, ks, cn, cs, mu)


@njit(**INLINE)
def contact_law_damped(delta, vn, vt, xi, dt, kn, ks, cn, cs, mu):
    """``contact_law`` with the dashpot coefficients given (the particle pairs
    compute them once per neighbour list: ``forces.pair_constants``)."""
    fn = normal_force(kn, cn, delta, vn)
    fnp = max(fn, 0.0)
    ft, xi = tangential_force(xi, vt, dt, ks, cs, mu * fnp)
    return fn, fnp, ft, xi


@njit(**INLINE)
def tangential_force(xi, vt, dt, ks, cs, fmax):
    """Incremental tangential spring + dashpot with a Coulomb cap.

    Returns (Ft, xi_new).  fmax = mu * max(Fn, 0) >= 0.
    """
    xi = xi + vt * dt
    ft = ks * xi + cs * vt
    # the cap as selects, not a branch: whether a contact slides is unpredictable in a sheared
    # pack (a mispredicted branch per contact); the same bits as ``if abs(ft) > fmax: ft =
    # copysign(fmax, ft); xi = ft / ks`` for every ft including NaN (fmax = mu max(Fn, 0) >= +0)
    hi = ft > fmax
    lo = ft < -fmax
    fc = fmax if hi else (-fmax if lo else ft)
    xc = fc / ks if ks > 0.0 else 0.0
    return fc, (xc if (hi or lo) else xi)


@njit(**INLINE)
def softened_friction(mu, mu_res, slip, slip_c):
    """Slip-softening friction coefficient: linear from ``mu`` at zero slip to
    ``mu_res`` at ``slip >= slip_c`` (m)."""
    f = 1.0 - slip / slip_c
    if f <= 0.0:
        return mu_res
    return mu_res + (mu - mu_res) * f


@njit(**INLINE)
def rolling_torque(theta, wrel, dt, kr, mmax):
    """Rolling resistance: returns (M, theta_new); torque -M on i, +M on j."""
    theta = theta + wrel * dt
    m = kr * theta
    # selects, as in tangential_force (same bits as the branch with copysign; mmax >= +0)
    hi = m > mmax
    lo = m < -mmax
    mc = mmax if hi else (-mmax if lo else m)
    tc = mc / kr if kr > 0.0 else 0.0
    return mc, (tc if (hi or lo) else theta)


@njit(**INLINE)
def bond_force(d0, dist, xi, vn, vt, dt, kbn, kbs, cbn, cbs, sn, ss):
    """Contact bond in parallel with the contact.

    Returns (Fn, Ft, xi_new, mode): Fn > 0 compressive, Ft along t (as for the
    contact), mode 0 intact, 1 broken in tension, 2 broken in shear.  The
    elastic (spring) parts are compared with the strengths.
    """
    xi = xi + vt * dt
    fn_el = kbn * (d0 - dist)
    ft_el = kbs * xi
    if -fn_el > sn:
        return 0.0, 0.0, 0.0, 1
    if abs(ft_el) > ss:
        return 0.0, 0.0, 0.0, 2
    return fn_el - cbn * vn, ft_el + cbs * vt, xi, 0
