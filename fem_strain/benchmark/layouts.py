"""Particle layouts for benchmarks and tests.

``jittered``: a square lattice with uniform random jitter (a fraction of the spacing).
``packing``: an irregular, disk-packing-like cloud: polydisperse disks
(radii uniform in [r, 2r], as DEM sands) inserted at random and relaxed by
pairwise overlap removal on a cell grid until nearly touching; radii are
returned so the FEM filter can use them.
``sandbox``: the packing cut by an irregular free surface (a layered sandbox
with a wedge and a bumpy top), for boundary-heavy tests.

Each layout knows the distance of a point to its domain boundary, which the
benchmarks use to split errors into a boundary band and the interior.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from ..errors import InputError
from ..numba_config import NUMBA_OPTS

__all__ = ["Layout", "make_layout", "LAYOUTS"]

LAYOUTS = ("jittered", "packing", "sandbox")


@dataclass
class Layout:
    name: str
    positions: np.ndarray  # (N, 2)
    radius: np.ndarray | None  # (N,)
    spacing: float  # mean particle spacing
    width: float
    height: float
    surface: object = None  # callable x -> top surface height, or None (flat top at `height`)

    def boundary_distance(self, X):
        """Distance of reference points X (N, 2) to the domain boundary (>= 0 inside)."""
        d = np.minimum.reduce([X[:, 0], self.width - X[:, 0], X[:, 1]])
        top = self.height if self.surface is None else self.surface(X[:, 0])
        # vertical distance to the top: an upper bound of the true distance, exact for flat tops
        return np.minimum(d, top - X[:, 1])


@numba.njit(**NUMBA_OPTS)
def _relax(pos, rad, width, height, sweeps, cell):
    n = pos.shape[0]
    nx = max(1, int(width / cell))
    ny = max(1, int(height / cell))
    for _ in range(sweeps):
        head = -np.ones(nx * ny, dtype=np.int64)
        nxt = np.empty(n, dtype=np.int64)
        for i in range(n):
            cx = min(nx - 1, max(0, int(pos[i, 0] / width * nx)))
            cy = min(ny - 1, max(0, int(pos[i, 1] / height * ny)))
            c = cy * nx + cx
            nxt[i] = head[c]
            head[c] = i
        for i in range(n):
            cx = min(nx - 1, max(0, int(pos[i, 0] / width * nx)))
            cy = min(ny - 1, max(0, int(pos[i, 1] / height * ny)))
            for oy in range(-1, 2):
                yy = cy + oy
                if yy < 0 or yy >= ny:
                    continue
                for ox in range(-1, 2):
                    xx = cx + ox
                    if xx < 0 or xx >= nx:
                        continue
                    j = head[yy * nx + xx]
                    while j >= 0:
                        if j > i:
                            dx = pos[j, 0] - pos[i, 0]
                            dy = pos[j, 1] - pos[i, 1]
                            d2 = dx * dx + dy * dy
                            s = rad[i] + rad[j]
                            if d2 < s * s:
                                d = np.sqrt(d2) + 1e-300
                                push = 0.5 * (s - d) / d
                                pos[i, 0] -= push * dx
                                pos[i, 1] -= push * dy
                                pos[j, 0] += push * dx
                                pos[j, 1] += push * dy
                        j = nxt[j]
            pos[i, 0] = min(width - rad[i], max(rad[i], pos[i, 0]))
            pos[i, 1] = min(height - rad[i], max(rad[i], pos[i, 1]))
    return pos


def _packing(n, width, height, rng, sweeps=40):
    area = width * height
    # radii uniform in [r, 2r]; choose r so the disks fill ~ 0.82 of the area (dense 2D random packing)
    u = rng.uniform(1.0, 2.0, n)
    r = np.sqrt(0.82 * area / (np.pi * np.sum(u * u)))
    rad = u * r
    pos = np.column_stack([rng.uniform(0, width, n), rng.uniform(0, height, n)])
    pos = _relax(pos, rad, width, height, sweeps, 4.0 * r)
    return pos, rad


def make_layout(name: str, n: int, *, seed: int = 0, width: float = 1.0, height: float = 1.0,
                jitter: float = 0.25) -> Layout:
    """About ``n`` particles in a ``width`` x ``height`` domain."""
    if name not in LAYOUTS:
        raise InputError(f"unknown layout {name!r}; valid: {', '.join(LAYOUTS)}")
    n = int(n)
    if n < 4:
        raise InputError(f"a layout needs at least 4 particles, got {n}")
    rng = np.random.default_rng(seed)
    if name == "jittered":
        nx = max(2, int(round(np.sqrt(n * width / height))))
        ny = max(2, int(round(n / nx)))
        hx, hy = width / (nx - 1), height / (ny - 1)
        gx, gy = np.meshgrid(np.arange(nx) * hx, np.arange(ny) * hy)
        X = np.column_stack([gx.ravel(), gy.ravel()])
        X += rng.uniform(-jitter, jitter, X.shape) * np.array([hx, hy])
        X = np.clip(X, 0.0, [width, height])
        return Layout(name, X, None, float(np.sqrt(hx * hy)), width, height)
    if name == "packing":
        X, rad = _packing(n, width, height, rng)
        return Layout(name, X, rad, float(np.sqrt(width * height / n)), width, height)
    # sandbox: a 3.5 x 1 box (a 35 cm sandbox scaled) with a wedge and a bumpy free surface
    w, h = 3.5 * height if width == 1.0 else width, height

    def surface(x):
        base = 0.5 * h + 0.03 * h * np.sin(9.0 * x / h) + 0.02 * h * np.sin(23.0 * x / h + 1.0)
        wedge = np.clip((x - (w - 1.0 * h)) * np.tan(np.deg2rad(25.0)), 0.0, None)
        return np.minimum(base + wedge, h)

    X, rad = _packing(int(n / 0.6), w, h, rng)
    keep = X[:, 1] + 0.0 <= surface(X[:, 0])
    return Layout(name, X[keep], rad[keep], float(np.sqrt(w * h / (n / 0.6))), w, h, surface)
