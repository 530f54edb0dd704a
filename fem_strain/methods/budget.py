"""What a strain computation will cost, estimated from the reference cloud and the options alone.

``estimate_job(method, positions, **options)`` runs in microseconds (bounding
box, particle count, the FD grid geometry) and predicts the peak memory and
the neighbour pairs visited; ``check_job(..., max_bytes=, max_pairs=)`` raises
:class:`JobTooLarge` *before* anything is allocated, naming the option that
drives the cost and the value the limit allows. A service uses it to bound a
request by its budget; a notebook can use it to see what ``grid_shape=(5000,
5000)`` would take before asking for it.

Costs per unit, measured with ``ru_maxrss`` on this project's kernels
(``benchmarks/hostile_load.py`` repeats the check on a running server):

* every method: about 1.6 KB per particle (snapshots, mesh/neighbours, H,
  default fields and an encoded result; FEM at 1e5 and 4e5 particles);
* FD: about 360 B per grid node with the fused cell search (1e6 and 4e6
  nodes, any ``k``), plus about 11 B per node and neighbour with
  ``knn="kdtree"`` (distances and indices of ``k`` neighbours per node);
* LSQ with ``k``: about 24 B per particle and neighbour (the k-d tree query's
  distances and indices, then an int64 copy);
* LSQ with a cutoff: memory is per particle, but the fit visits every pair
  within the cutoff, so a cutoff that covers the whole cloud is O(N^2) time:
  counted as neighbour pairs, ``N * min(N, density * pi * cutoff^2)``; the same
  for a ``smoothing_length`` / ``smoothing_factor`` gauge of FEM and FD (one
  least-squares fit per particle or grid node over the particles within it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["JobEstimate", "JobTooLarge", "estimate_job", "check_job", "BYTES_PER_PARTICLE"]

BYTES_PER_PARTICLE = 2000  # measured ~1.6 KB (FEM 1e5, 4e5), rounded up
FD_BYTES_PER_NODE = 400  # measured ~360 B (1e6 and 4e6 nodes)
FD_KDTREE_BYTES_PER_NEIGHBOUR = 16  # per node and neighbour, measured ~11 B
LSQ_BYTES_PER_NEIGHBOUR = 24  # per particle and neighbour (k-d tree query + int64 copy)


class JobTooLarge(InputError):
    """A computation would exceed a budget; ``option`` drives it (``"particles"`` when it is the cloud itself)."""

    def __init__(self, message: str, option: str, needed: int, limit: int, kind: str):
        super().__init__(message)
        self.option = option
        self.needed = needed
        self.limit = limit
        self.kind = kind  # "bytes" or "pairs"


@dataclass(frozen=True)
class JobEstimate:
    """Predicted peak memory (bytes) and neighbour pairs visited, and what drives each."""

    bytes: int
    pairs: int
    driver: str  # option that dominates the memory, or "particles"
    #: how the driver scales: bytes = fixed + per_unit * units(option value); used to say what a limit allows
    per_unit: float
    fixed: int
    #: option that drives the neighbour pairs when it is not ``driver`` (a smoothing gauge)
    pairs_driver: str | None = None


def estimate_job(method: str, positions, **options) -> JobEstimate:
    """Estimate the cost of ``compute_strain(ref, cur, method, **options)`` from the reference positions."""
    from . import validate_options

    opts = validate_options(method, options)
    X = np.asarray(positions, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 2 or X.shape[0] < 1:
        raise InputError(f"positions must be an (N, 2) array, got shape {X.shape}")
    n = X.shape[0]
    base = BYTES_PER_PARTICLE * n
    from ..spatial import bounds

    lo, hi = bounds(X)
    ext = hi - lo
    if not np.isfinite(ext).all():
        raise InputError("positions must be finite")
    area = max(float(ext[0]), 1e-300) * max(float(ext[1]), 1e-300)
    gauge = _gauge_pairs(X, opts, n)
    if method == "fd":
        from .fd import make_grid
        from ..spatial import mean_spacing

        h = opts["grid_spacing"]
        if h is None and opts["grid_shape"] is None:
            h = mean_spacing(X, lo, hi)
        nx, ny = make_grid(X, h, opts["grid_shape"])[4:]
        per_node = FD_BYTES_PER_NODE
        if opts["knn"] == "kdtree":
            per_node += FD_KDTREE_BYTES_PER_NEIGHBOUR * min(opts["k"], n)
        driver = "grid_shape" if opts["grid_shape"] is not None else "grid_spacing"
        pairs = nx * ny * min(opts["k"], n)
        if gauge is not None:  # the MLS fit per node visits the particles within the gauge
            pairs = max(pairs, int(gauge[1] * nx * ny / max(n, 1)))
        return JobEstimate(base + per_node * nx * ny, pairs, driver, per_node, base,
                           gauge[0] if gauge is not None and pairs > nx * ny * min(opts["k"], n) else None)
    if method == "lsq":
        if opts["k"] is not None:
            k = min(opts["k"], n)
            per = LSQ_BYTES_PER_NEIGHBOUR * (k + 1) * n
            return JobEstimate(base + per, n * k, "k", LSQ_BYTES_PER_NEIGHBOUR * n, base)
        from .lsq import mean_spacing

        rc = opts["cutoff"] if opts["cutoff"] is not None else opts["cutoff_factor"] * mean_spacing(X, lo, hi)
        # disk of radius rc clipped to the box: at most the whole cloud
        covered = min(1.0, (min(2 * rc, float(ext[0]) or 2 * rc) * min(2 * rc, float(ext[1]) or 2 * rc)) / area)
        neighbours = max(1.0, min(float(n), n * covered * math.pi / 4))
        driver = "cutoff" if opts["cutoff"] is not None else "cutoff_factor"
        return JobEstimate(base, int(n * neighbours), driver, 0.0, base)
    if gauge is not None:  # FEM recovery by a least-squares fit over each particle's gauge
        return JobEstimate(base, gauge[1], "particles", BYTES_PER_PARTICLE, 0, gauge[0])
    return JobEstimate(base, 0, "particles", BYTES_PER_PARTICLE, 0)


def _gauge_pairs(X, opts, n):
    """(option name, neighbour pairs) of a ``smoothing_length`` / ``smoothing_factor`` gauge, or None."""
    length, name = opts.get("smoothing_length"), "smoothing_length"
    if length is None and opts.get("smoothing_factor") is not None:
        from .lsq import mean_spacing

        length, name = opts["smoothing_factor"] * mean_spacing(X), "smoothing_factor"
    if length is None:
        return None
    from .lsq import mean_spacing

    per_fit = min(float(n), math.pi * (length / mean_spacing(X)) ** 2)
    return name, int(n * per_fit)


def check_job(method: str, positions, *, max_bytes: int | None = None, max_pairs: int | None = None,
              **options) -> JobEstimate:
    """:func:`estimate_job`, then :class:`JobTooLarge` if it exceeds ``max_bytes`` or ``max_pairs``."""
    est = estimate_job(method, positions, **options)
    n = int(np.asarray(positions).shape[0])
    if max_bytes is not None and est.bytes > max_bytes:
        mb = est.bytes / 2**20
        lim = max_bytes / 2**20
        if est.driver == "particles" or est.fixed >= max_bytes:
            allows = f"about {int(max_bytes // BYTES_PER_PARTICLE):,} particles"
            option = "particles"
        else:
            units = (max_bytes - est.fixed) / est.per_unit
            option = est.driver
            allows = {"grid_shape": f"about {int(units):,} grid nodes (nx * ny)",
                      "grid_spacing": f"about {int(units):,} grid nodes (a grid_spacing about "
                                      f"{math.sqrt(est.bytes - est.fixed) / math.sqrt(max_bytes - est.fixed):.3g}x "
                                      f"the requested {options.get('grid_spacing')!r} or larger)",
                      "k": f"k up to about {max(int(units) - 1, 0):,}"}[est.driver]
        raise JobTooLarge(
            f"method {method!r} with {n:,} particles and {_shown(options)} needs about {mb:,.0f} MiB; "
            f"the limit is {lim:,.0f} MiB, which allows {allows}", option, est.bytes, max_bytes, "bytes")
    if max_pairs is not None and est.pairs > max_pairs:
        per_particle = max(est.pairs / max(n, 1), 1.0)
        allowed = max_pairs / max(n, 1)
        option = est.pairs_driver or (est.driver if est.driver != "particles" else "k")
        if option.startswith(("cutoff", "smoothing")):
            from .lsq import mean_spacing

            spacings = math.sqrt(allowed / math.pi)  # pairs per particle ~ pi (radius / spacing)^2
            hint = (f"a {'cutoff' if option.startswith('cutoff') else 'smoothing length'} up to about "
                    f"{spacings * mean_spacing(np.asarray(positions, dtype=np.float64)):.3g} m "
                    f"({spacings:.3g} mean particle spacings)")
        else:
            hint = f"at most about {int(allowed):,} neighbours per particle"
        raise JobTooLarge(
            f"method {method!r} with {n:,} particles and {_shown(options)} would visit about {est.pairs:,} "
            f"neighbour pairs ({per_particle:,.0f} per particle); the limit is {max_pairs:,}, which allows {hint}",
            option, est.pairs, max_pairs, "pairs")
    return est


def _shown(options: dict) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in options.items()) if options else "default options"
