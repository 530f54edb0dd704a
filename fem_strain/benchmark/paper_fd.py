"""The paper's finite-difference procedure (An & So 2021, section 2.3), as written, for reference.

The benchmark's yardstick for ``method="fd"``: what the paper describes, not
what ``fem_strain.methods.fd`` does.

1. A regular grid over the bounding box of the reference positions, spacing
   the mean particle spacing (the same grid as :func:`fem_strain.methods.fd.make_grid`).
2. The displacement at every node is the inverse-distance-weighted mean of
   the **4 nearest** particles (the paper's figure 3a shows four, a-d, at
   distances r1-r4; the exponent is not given, we take the usual 2). No
   masking: nodes outside the material get the IDW value of their four
   nearest particles too.
3. ``H = du/dX`` by **central differences** in x and y at every interior node;
   the outermost rows and columns, which have no central difference, **copy**
   the whole ``H`` of their inner neighbour row / column (corners the
   diagonal interior node).
4. Node values back to the particles: the paper "transfers the node values
   back to the particles" without saying how; we use bilinear interpolation in
   the particle's grid cell (as the library's FD path does).

Plain numpy + ``scipy.spatial.cKDTree``; meant for benchmarks, not for speed.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..methods.fd import make_grid
from ..spatial import mean_spacing

__all__ = ["paper_fd_gradient", "PAPER_K", "PAPER_POWER"]

PAPER_K = 4
PAPER_POWER = 2.0


def paper_fd_gradient(X, x, *, grid_spacing=None, k=PAPER_K, power=PAPER_POWER):
    """H (N, 2, 2) per particle by the paper's FD procedure; X, x: (N, 2) reference / current positions."""
    X = np.asarray(X, dtype=np.float64)
    u = np.asarray(x, dtype=np.float64) - X
    h = mean_spacing(X) if grid_spacing is None else float(grid_spacing)
    x0, y0, hx, hy, nx, ny = make_grid(X, h)
    gx = x0 + np.arange(nx) * hx
    gy = y0 + np.arange(ny) * hy
    nodes = np.column_stack([np.tile(gx, ny), np.repeat(gy, nx)])
    k = min(k, len(X))
    dist, idx = cKDTree(X).query(nodes, k=k)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    with np.errstate(divide="ignore"):
        w = 1.0 / dist ** power
    hit = dist[:, 0] <= 1e-12 * min(hx, hy)
    w[hit] = 0.0
    w[hit, 0] = 1.0
    Un = (np.einsum("mk,mkc->mc", w, u[idx]) / w.sum(axis=1)[:, None]).reshape(ny, nx, 2)

    if nx < 3 or ny < 3:
        raise ValueError(f"the paper's central differences need at least 3 x 3 grid nodes, got {nx} x {ny}")
    # central differences at the interior nodes, then the edge rows and columns copied from
    # their inner neighbours (np.pad "edge"; the corners take the diagonal interior node)
    Hi = np.empty((ny - 2, nx - 2, 2, 2))
    for c in range(2):
        f = Un[..., c]
        Hi[..., c, 0] = (f[1:-1, 2:] - f[1:-1, :-2]) / (2.0 * hx)
        Hi[..., c, 1] = (f[2:, 1:-1] - f[:-2, 1:-1]) / (2.0 * hy)
    Hn = np.pad(Hi, ((1, 1), (1, 1), (0, 0), (0, 0)), mode="edge")

    # bilinear interpolation to the particles
    sx = (X[:, 0] - x0) / hx
    sy = (X[:, 1] - y0) / hy
    i = np.clip(np.floor(sx).astype(np.int64), 0, nx - 2)
    j = np.clip(np.floor(sy).astype(np.int64), 0, ny - 2)
    fx = np.clip(sx - i, 0.0, 1.0)[:, None, None]
    fy = np.clip(sy - j, 0.0, 1.0)[:, None, None]
    return ((1 - fx) * (1 - fy) * Hn[j, i] + fx * (1 - fy) * Hn[j, i + 1]
            + (1 - fx) * fy * Hn[j + 1, i] + fx * fy * Hn[j + 1, i + 1])
