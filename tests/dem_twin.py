"""Slow, obviously correct Python twin of one DEM step (brute force O(N^2)).

Written from the documented laws (dem/contact.py, dem/integrate.py), not from
the kernels: every pair of particles is tested, contact history is a dict keyed
by particle ids, walls are looped over for every particle.  Used by
tests/test_dem_engine.py to check the numba kernels (neighbour list, history
remapping across rebuilds and reorderings, gather, walls, bonds, damping,
integration).
"""
from __future__ import annotations

import math

import numpy as np


def damping_ratio(e):
    le = math.log(e)
    return -le / math.sqrt(math.pi**2 + le**2)


class Twin:
    def __init__(self, sim):
        st = sim.state
        order = np.argsort(st.ids)
        self.ids = st.ids[order].copy()
        self.pos = st.pos[order].copy()
        self.vel = st.vel[order].copy()
        self.omega = st.omega[order].copy()
        self.radius = st.radius[order].copy()
        self.mass = st.mass[order].copy()
        self.inertia = st.inertia[order].copy()
        self.mat = st.material[order].copy()
        self.m = sim.materials
        self.wp0 = sim.walls.p0.copy()
        self.wp1 = sim.walls.p1.copy()
        self.wvel = sim.walls.velocity.copy()
        self.wmat = sim.walls.material.copy()
        self.g = sim.gravity.copy()
        self.alpha = sim.local_damping
        self.dt = sim.dt
        self.rolling = sim.rolling
        self.hist = {}    # (id_a, id_b), a < b -> [xi, theta]
        self.whist = {}   # (id, wall) -> [xi, theta]
        self.bonds = {}   # (id_a, id_b) -> [d0, xi, intact]
        self.step = 0
        self.broken = []
        if sim.bonds is not None:
            b = sim.bonds
            for k in range(len(b)):
                a, c = int(st.ids[b.bi[k]]), int(st.ids[b.bj[k]])
                key = (min(a, c), max(a, c))
                self.bonds[key] = [float(b.d0[k]), float(b.xi[k]), bool(b.intact[k])]

    def row(self, pid):
        return int(np.searchsorted(self.ids, pid))

    def _contact(self, i, x_j, v_j, w_j, r_j, kn, ks, mu, beta, mur, meff, key, hist, wall):
        """Force and torques of one contact; j may be a wall (r_j = 0, w_j = 0)."""
        d_vec = x_j - self.pos[i]
        d = math.hypot(*d_vec)
        ri = self.radius[i]
        rs = ri + r_j
        if d >= rs:
            hist.pop(key, None)
            return None
        n = d_vec / d
        t = np.array([-n[1], n[0]])
        delta = rs - d
        if wall:
            li, lj = d, 0.0
        else:
            li, lj = ri - delta / 2, r_j - delta / 2
        dv = v_j - self.vel[i]
        vn = dv @ n
        vt = dv @ t - (self.omega[i] * li + w_j * lj)
        cn = 2 * beta * math.sqrt(meff * kn)
        cs = 2 * beta * math.sqrt(meff * ks)
        fn = kn * delta - cn * vn
        h = hist.setdefault(key, [0.0, 0.0])
        xi = h[0] + vt * dt_of(self)
        ft = ks * xi + cs * vt
        cap = mu * max(fn, 0.0)
        if abs(ft) > cap:
            ft = math.copysign(cap, ft)
            xi = ft / ks
        h[0] = xi
        f_i = -fn * n + ft * t
        ti, tj = li * ft, lj * ft
        if self.rolling:
            reff = ri * r_j / rs if not wall else ri
            kr = ks * reff**2
            theta = h[1] + (self.omega[i] - w_j) * dt_of(self)
            mr = kr * theta
            mmax = mur * reff * max(fn, 0.0)
            if abs(mr) > mmax:
                mr = math.copysign(mmax, mr)
                theta = mr / kr
            h[1] = theta
            ti -= mr
            tj += mr
        return f_i, ti, tj

    def forces(self):
        n = len(self.ids)
        F = np.zeros((n, 2))
        T = np.zeros(n)
        M = self.m
        for i in range(n):
            for j in range(i + 1, n):
                a, b = self.mat[i], self.mat[j]
                meff = self.mass[i] * self.mass[j] / (self.mass[i] + self.mass[j])
                out = self._contact(i, self.pos[j], self.vel[j], self.omega[j], self.radius[j],
                                    M.kn[a, b], M.ks[a, b], M.mu[a, b], M.beta[a, b], M.mur[a, b],
                                    meff, (self.ids[i], self.ids[j]), self.hist, False)
                if out is not None:
                    f, ti, tj = out
                    F[i] += f
                    F[j] -= f
                    T[i] += ti
                    T[j] += tj
        for i in range(n):
            for w in range(len(self.wp0)):
                e = self.wp1[w] - self.wp0[w]
                s = np.clip((self.pos[i] - self.wp0[w]) @ e / (e @ e), 0, 1)
                c = self.wp0[w] + s * e
                a, b = self.wmat[w], self.mat[i]
                out = self._contact(i, c, self.wvel[w], 0.0, 0.0, M.kn[a, b], M.ks[a, b], M.mu[a, b],
                                    M.beta[a, b], M.mur[a, b], self.mass[i], (self.ids[i], w),
                                    self.whist, True)
                if out is not None:
                    F[i] += out[0]
                    T[i] += out[1]
        for (ia, ib), bd in self.bonds.items():
            if not bd[2]:
                continue
            i, j = self.row(ia), self.row(ib)
            d_vec = self.pos[j] - self.pos[i]
            d = math.hypot(*d_vec)
            n_ = d_vec / d
            t = np.array([-n_[1], n_[0]])
            ri, rj = self.radius[i], self.radius[j]
            li = 0.5 * (d + ri - rj)
            lj = d - li
            dv = self.vel[j] - self.vel[i]
            vn = dv @ n_
            vt = dv @ t - (self.omega[i] * li + self.omega[j] * lj)
            a, b = self.mat[i], self.mat[j]
            meff = self.mass[i] * self.mass[j] / (self.mass[i] + self.mass[j])
            kbn, kbs = M.bond_kn[a, b], M.bond_ks[a, b]
            beta = M.beta[a, b]
            xi = bd[1] + vt * self.dt
            fn_el = kbn * (bd[0] - d)
            ft_el = kbs * xi
            if -fn_el > M.bond_sn[a, b]:
                bd[1], bd[2] = 0.0, False
                self.broken.append((self.step + 1, ia, ib, "tension"))
                continue
            if abs(ft_el) > M.bond_ss[a, b]:
                bd[1], bd[2] = 0.0, False
                self.broken.append((self.step + 1, ia, ib, "shear"))
                continue
            bd[1] = xi
            fn = fn_el - 2 * beta * math.sqrt(meff * kbn) * vn
            ft = ft_el + 2 * beta * math.sqrt(meff * kbs) * vt
            f = -fn * n_ + ft * t
            F[i] += f
            F[j] -= f
            T[i] += li * ft
            T[j] += lj * ft
        F += self.mass[:, None] * self.g
        return F, T

    def step_once(self):
        F, T = self.forces()
        if self.alpha > 0:
            F = F - self.alpha * np.abs(F) * np.sign(self.vel)
            T = T - self.alpha * np.abs(T) * np.sign(self.omega)
        self.vel = self.vel + F / self.mass[:, None] * self.dt
        inv_i = np.where(np.isinf(self.inertia), 0.0, 1.0 / self.inertia)
        self.omega = self.omega + T * inv_i * self.dt
        self.pos = self.pos + self.vel * self.dt
        self.wp0 = self.wp0 + self.wvel * self.dt
        self.wp1 = self.wp1 + self.wvel * self.dt
        self.step += 1


def dt_of(tw):
    return tw.dt
