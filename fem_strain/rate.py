"""Strain rate from particle velocities: ``compute_strain_rate``.

The velocity gradient ``L = dv/dx`` is estimated on the snapshot's own (current)
configuration by the very same method code that estimates the displacement
gradient (FEM mesh and filter, gradient, recovery and flags; or FD, LSQ): the
method is handed the positions ``x`` as reference and ``x + s v`` as current
configuration, a virtual step of the velocities. Every method is linear in the
displacement (P1 gradients, patch recovery, grid interpolation and the local
fits all are), so ``H / s = L`` exactly up to round-off, whatever ``s``. ``s`` is
chosen so that the largest relative velocity moves a particle by 5 % of the
typical spacing: far from inverting any triangle. The round-off it costs grows
like ``1e-16 (domain / spacing)^2 / 0.05``: measured 3e-10 relative on an affine
field over 60 spacings (tests/fem_strain/test_series.py), about 1e-7 at 1000 spacings, far
below the noise of DEM velocities.

Fields (per particle, 1/s):

====================  =====================================================
``L``                 velocity gradient ``dv_i/dx_j`` (N, 2, 2)
``D``, ``W``          rate of deformation ``sym L`` and spin ``skew L``
``D11 D22 D12``       components of D
``dilatation_rate``   ``tr D`` (area change rate, 1/s)
``shear_rate_max``    ``(D1 - D2) / 2`` (maximum shear rate)
``vorticity``         ``dv_y/dx - dv_x/dy`` (twice the angular velocity of a
                      rigid rotation)
====================  =====================================================
"""
from __future__ import annotations

import time

import numpy as np

from .errors import InputError
from .methods import DEFAULT_METHOD, get_method, no_stage, validate_options
from .result import StrainResult, TriMesh

__all__ = ["RATE_FIELDS", "compute_strain_rate"]

#: every rate field, in the default order
RATE_FIELDS = ("L", "D", "W", "D11", "D22", "D12", "dilatation_rate", "shear_rate_max", "vorticity")
_TENSORS = {"L", "D", "W"}
_VIRTUAL_STEP = 0.05  # largest relative velocity x s, in typical spacings


def _resolve(fields):
    if fields is None:
        return RATE_FIELDS
    if isinstance(fields, str):
        fields = [f.strip() for f in fields.split(",") if f.strip()]
    out = []
    for f in fields:
        if f not in RATE_FIELDS:
            raise InputError(f"unknown strain-rate field {f!r}; valid: {', '.join(RATE_FIELDS)}")
        if f not in out:
            out.append(f)
    if not out:
        raise InputError(f"no strain-rate fields requested; valid: {', '.join(RATE_FIELDS)}")
    return tuple(out)


def rate_measures(L: np.ndarray, fields) -> dict[str, np.ndarray]:
    """The rate fields from velocity gradients ``L`` (M, 2, 2)."""
    D = 0.5 * (L + L.transpose(0, 2, 1))
    out = {}
    for f in fields:
        if f == "L":
            out[f] = L
        elif f == "D":
            out[f] = D
        elif f == "W":
            out[f] = 0.5 * (L - L.transpose(0, 2, 1))
        elif f == "D11":
            out[f] = np.ascontiguousarray(D[:, 0, 0])
        elif f == "D22":
            out[f] = np.ascontiguousarray(D[:, 1, 1])
        elif f == "D12":
            out[f] = np.ascontiguousarray(D[:, 0, 1])
        elif f == "dilatation_rate":
            out[f] = D[:, 0, 0] + D[:, 1, 1]
        elif f == "shear_rate_max":
            out[f] = np.hypot(0.5 * (D[:, 0, 0] - D[:, 1, 1]), D[:, 0, 1])
        elif f == "vorticity":
            out[f] = L[:, 1, 0] - L[:, 0, 1]
    return out


def _velocities(snapshot):
    missing = [k for k in ("vx", "vy") if k not in snapshot.attrs]
    if missing:
        have = ", ".join(sorted(snapshot.attrs)) or "none"
        raise InputError(f"strain rate needs the velocity attributes vx and vy; missing {' and '.join(missing)} "
                         f"(the snapshot's attributes: {have})")
    v = np.column_stack([np.asarray(snapshot.attrs["vx"], dtype=np.float64),
                         np.asarray(snapshot.attrs["vy"], dtype=np.float64)])
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise InputError(f"velocities: {int(bad.sum())} particle(s) with NaN/Inf vx/vy")
    return v


def compute_strain_rate(snapshot, method: str = DEFAULT_METHOD, fields=None, *, warn: bool = True,
                        on_stage=None, **options) -> StrainResult:
    """Velocity gradient and strain-rate fields of one snapshot from its ``vx``, ``vy``.

    snapshot: :class:`~fem_strain.Snapshot` with attributes ``vx`` and ``vy`` (m/s).
    method: ``"fem"`` (default), ``"fd"`` or ``"lsq"``; options as for
        :func:`~fem_strain.compute_strain` (``recovery=``, ``alpha=``...).
    fields: names from :data:`RATE_FIELDS` (default: all).
    Returns a :class:`~fem_strain.StrainResult` in ascending id order whose
    reference and current positions are both the snapshot's positions; its
    ``flags`` are the method's (``no_element``...), except ``inverted``, which
    does not apply to a rate.
    on_stage: as for :func:`~fem_strain.compute_strain` (the method's stages, then ``"measures"``).
    """
    import warnings as _warnings

    from .snapshot import Snapshot
    from .strain import StrainWarning

    if not isinstance(snapshot, Snapshot):
        raise InputError(f"compute_strain_rate expects a fem_strain.Snapshot, got {type(snapshot).__name__}")
    t_start = time.perf_counter()
    fields = _resolve(fields)
    mod = get_method(method)
    opts = validate_options(method, options)
    if snapshot.n_particles < 3:
        raise InputError(f"at least 3 particles are needed to compute a strain rate, got {snapshot.n_particles}")
    order = np.argsort(snapshot.ids, kind="stable")
    x = np.ascontiguousarray(snapshot.positions[order])
    v = _velocities(snapshot)[order]
    radius = None if snapshot.radius is None else np.ascontiguousarray(snapshot.radius[order])

    dv = v - v.mean(axis=0)  # a uniform translation has no gradient
    vmax = float(np.abs(dv).max())
    if radius is not None:
        h = 2.0 * float(np.median(radius))
    else:
        span = np.ptp(x, axis=0)
        h = float(np.sqrt(max(span[0] * span[1], span.max() ** 2 * 1e-6) / x.shape[0]))
    s = _VIRTUAL_STEP * h / vmax if vmax > 0 else 1.0
    on_stage = on_stage or no_stage
    out = mod.compute(x, x + s * dv, radius=radius, fields=("H",), on_stage=on_stage, **opts)
    L = out.H / s

    invalid = np.zeros(x.shape[0], dtype=bool)
    for name in out.invalid_flags:
        invalid |= out.flags[name]
    values = rate_measures(L, fields)
    for name, arr in values.items():
        if invalid.any():
            arr = np.array(arr, dtype=np.float64, copy=True)
            arr[invalid] = np.nan
            values[name] = arr
    on_stage("measures")
    flags = {k: f for k, f in out.flags.items() if k != "inverted"}
    warnings = [w for w in out.warnings if "inverted" not in w]
    mesh = None
    if out.triangles is not None:
        mesh = TriMesh(points=x, triangles=out.triangles)
    timings = dict(out.timings)
    timings["total"] = time.perf_counter() - t_start
    result = StrainResult(
        ids=snapshot.ids[order], method=method, options=opts, values=values, flags=flags, valid=~invalid,
        reference_positions=x, current_positions=x, mesh=mesh, grid=out.grid, timings=timings,
        warnings=warnings, info={**out.info, "virtual_step_s": s},
    )
    if warn:
        for msg in warnings:
            _warnings.warn(msg, StrainWarning, stacklevel=2)
    return result
