"""Loose, non-overlapping initial packings to be settled under gravity.

The packing is a *jittered hexagonal lattice*: sites on a triangular lattice
of spacing ``a = 2 r_max (1 + gap)``; each site gets a radius drawn uniformly
in ``[r_min, r_max]`` and is shifted by a random vector of length at most
``a / 2 - r`` (uniform in that disk).  Two particles ``i, j`` on neighbouring
sites are then at least ``a - (a/2 - r_i) - (a/2 - r_j) = r_i + r_j`` apart:
no overlap by construction, whatever the draw, so no rejection loop is needed
and the result is vectorised and exactly reproducible from the seed.  The
solid fraction is about 0.5; settling under gravity compacts it to about 0.8
(2D polydisperse disks), i.e. the columns shrink to ~0.62 of their height.
"""
from __future__ import annotations

import numpy as np

__all__ = ["lattice_packing", "columns_packing"]


def lattice_packing(x_range, y_range, r_min: float, r_max: float, rng, gap: float = 0.02,
                    top=None):
    """Jittered hexagonal-lattice packing in a rectangle.

    Parameters
    ----------
    x_range, y_range : (lo, hi), m -- the particles lie entirely inside.
    r_min, r_max : radii bounds, m (uniform distribution in between).
    rng : numpy Generator (the only source of randomness).
    gap : relative extra lattice spacing (0.02: sites 2.04 r_max apart).
    top : optional callable ``top(x) -> y`` (vectorised, m): sites whose
          centre lies above ``top(x) - r_max`` are dropped (columns of
          varying height).

    Returns
    -------
    pos : (N, 2) m, radius : (N,) m
    """
    if not (0 < r_min <= r_max):
        raise ValueError(f"need 0 < r_min <= r_max, got r_min={r_min}, r_max={r_max}")
    (x0, x1), (y0, y1) = x_range, y_range
    a = 2.0 * r_max * (1.0 + gap)
    dy = a * np.sqrt(3.0) / 2.0
    nrow = int(np.floor((y1 - y0 - a) / dy)) + 1
    ncol = int(np.floor((x1 - x0 - a - a / 2) / a)) + 1
    if nrow < 1 or ncol < 1:
        raise ValueError(f"box {x_range} x {y_range} too small for particles of radius {r_max}")
    j, i = np.meshgrid(np.arange(nrow), np.arange(ncol), indexing="ij")
    sx = x0 + a / 2 + i * a + (j % 2) * (a / 2)
    sy = y0 + a / 2 + j * dy
    sites = np.column_stack([sx.ravel(), sy.ravel()])
    if top is not None:
        sites = sites[sites[:, 1] <= np.asarray(top(sites[:, 0])) - r_max]
    n = len(sites)
    radius = rng.uniform(r_min, r_max, n)
    # uniform point in the disk of radius a/2 - r around each site
    free = a / 2.0 - radius
    rho = free * np.sqrt(rng.uniform(0.0, 1.0, n))
    ang = rng.uniform(0.0, 2.0 * np.pi, n)
    pos = sites + np.column_stack([rho * np.cos(ang), rho * np.sin(ang)])
    return pos, radius


def columns_packing(length: float, surface, r_min: float, r_max: float, rng,
                    compaction: float = 0.62, margin: float | None = None, gap: float = 0.02):
    """Loose packing whose columns settle to about ``surface(x) + margin``.

    The lattice is filled in ``[0, length] x [0, (surface(x) + margin) /
    compaction]`` (``compaction``: settled height / loose height, ~0.62 for
    this lattice, see the module docstring).  ``margin`` (default 3 x the
    largest diameter) is the extra height trimmed off after settling, so the
    trimmed surface is everywhere made of settled grains.
    """
    margin = 6.0 * r_max if margin is None else margin
    top = lambda x: (np.asarray(surface(x)) + margin) / compaction
    ymax = float(np.max(top(np.linspace(0.0, length, 512)))) + 2 * r_max
    return lattice_packing((0.0, length), (0.0, ymax), r_min, r_max, rng, gap=gap, top=top)
