"""Naive reference implementations for the tests: slow, plain loops and textbook formulas, obviously correct.

The library's kernels are tested against these (and against closed forms and other tools); none of them
shares code with ``fem_strain``. Shapes follow the library: positions (N, 2), tensors (N, 2, 2) with
``T[n, i, j]``; ``H = du/dX``, ``F = I + H``.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["green_lagrange", "p1_gradients", "area_average", "lsq_gradients"]


def green_lagrange(F):
    """Green-Lagrange strain ``E = (F^T F - I) / 2`` of one (2, 2) F or of a stack (N, 2, 2)."""
    F = np.asarray(F, dtype=np.float64)
    return 0.5 * (np.swapaxes(F, -1, -2) @ F - np.eye(2))


def p1_gradients(X, x, triangles):
    """Per-triangle P1 displacement gradient, one triangle at a time: ``dU = H dX`` on two edges, solved.

    X, x: (N, 2) reference / current positions; triangles: (M, 3). Returns H (M, 2, 2)."""
    H = np.empty((len(triangles), 2, 2))
    for t, (a, b, c) in enumerate(triangles):
        D = np.column_stack([X[b] - X[a], X[c] - X[a]])  # reference edges as columns
        dU = np.column_stack([(x[b] - X[b]) - (x[a] - X[a]), (x[c] - X[c]) - (x[a] - X[a])])
        H[t] = np.linalg.solve(D.T, dU.T).T  # H D = dU
    return H


def area_average(triangles, area, He, n_points):
    """Per-particle area-weighted mean of the element values ``He`` (M, ...) of the triangles touching it
    (NaN for a particle in no triangle)."""
    out = np.full((n_points,) + He.shape[1:], np.nan)
    for i in range(n_points):
        ts = np.nonzero((np.asarray(triangles) == i).any(axis=1))[0]
        if len(ts):
            w = area[ts]
            out[i] = np.tensordot(w, He[ts], axes=1) / w.sum()
    return out


def lsq_gradients(X, x, cutoff=None, k=None, min_neighbours=3):
    """Per-particle least-squares fit ``d ~ F D`` of the neighbours' relative motion (numpy ``lstsq``),
    with the Falk-Langer residual D2min. Neighbours: within ``cutoff`` (reference), or the ``k`` nearest.

    Returns H (N, 2, 2) and d2min (N,), NaN where fewer than ``min_neighbours`` neighbours."""
    tree = cKDTree(X)
    H = np.full((len(X), 2, 2), np.nan)
    d2 = np.full(len(X), np.nan)
    for i in range(len(X)):
        if k is None:
            nb = [j for j in tree.query_ball_point(X[i], cutoff) if j != i and np.sum((X[j] - X[i]) ** 2) <= cutoff ** 2]
        else:
            nb = [j for j in tree.query(X[i], k + 1)[1] if j != i][:k]
        if len(nb) < min_neighbours:
            continue
        D = X[nb] - X[i]
        d = x[nb] - x[i]
        Ft, *_ = np.linalg.lstsq(D, d, rcond=None)  # d ~ D F^T
        H[i] = Ft.T - np.eye(2)
        d2[i] = np.sum((d - D @ Ft) ** 2)
    return H, d2
