"""``compute_strain``: pair two snapshots by id, run a method, evaluate the measures.

The orchestration is the same for every method: validate, pair by id, hand
the paired positions to the method (which returns the displacement gradient
``H`` per particle), evaluate the requested measures once in
:mod:`fem_strain.measures`, mark flagged particles, and wrap everything in a
:class:`~fem_strain.result.StrainResult`.

Reference frame: the strain is total (cumulative) relative to the given
reference. Incremental strain between two snapshots of a series is obtained
by passing the earlier snapshot as the reference; a series API will build on
this function without changing it.
"""
from __future__ import annotations

import logging
import time
import warnings as _warnings
from collections.abc import Callable

import numpy as np

from .errors import InputError
from .measures import evaluate, resolve_fields
from .methods import DEFAULT_METHOD, get_method, no_stage, validate_options
from .result import LazyFields, StrainResult, TriMesh, paired_attributes
from .spatial import bounds_pass, take_rows

__all__ = ["compute_strain", "StrainWarning"]

log = logging.getLogger(__name__)


class StrainWarning(UserWarning):
    """Something in the result deserves attention (inverted elements, particles without a value)."""


def _as_snapshot(obj, role):
    from .snapshot import Snapshot

    if isinstance(obj, Snapshot):
        return obj
    if isinstance(obj, (np.ndarray, list, tuple)):
        try:
            return Snapshot(obj)  # a private copy: the result may hold its positions without another
        except InputError as e:
            raise InputError(f"{role}: {e}") from None
    raise InputError(f"{role} must be a fem_strain.Snapshot or an (N, 2) array of positions, got {type(obj).__name__}")


#: coordinates (m) whose squares and products stay far from float64 overflow and underflow
_COORD_RANGE = (1e-100, 1e100)


def _check_magnitudes(P: np.ndarray, role: str) -> None:
    """InputError for clouds whose coordinates or extent would overflow (or underflow) the arithmetic."""
    lo, hi = _COORD_RANGE
    x0, x1, y0, y1, big = bounds_pass(P)  # one pass (numpy's axis reductions took 90 ms per 1e6 cloud)
    ext = max(x1 - x0, y1 - y0)
    if big > hi or 0.0 < ext < lo:
        raise InputError(
            f"{role} positions span {ext:.3g} m with coordinates up to {big:.3g} m: outside the range "
            f"{lo:g}..{hi:g} m that the methods compute without overflow; rescale the positions "
            "(strain is dimensionless: the same deformation at a sensible scale gives the same fields)")


def _index(index, n):
    """A pairing index as an array (None from ``pair_indices`` is the identity)."""
    return np.arange(n, dtype=np.intp) if index is None else index


def _paired_rows(P, index, *, owned):
    """(M, 2) C-contiguous rows of P in pairing order, never the caller's own array.

    The identity (``index`` None) costs nothing when P belongs to a Snapshot made here from
    the caller's array (``owned``) and one copy otherwise (numpy's: its allocation asks for huge
    pages, which a copy inside a numba kernel does not, and was measured twice as slow cold);
    other orders a parallel gather (numpy's fancy indexing of (N, 2) rows took 4x longer)."""
    if index is None:
        return P if owned else P.copy()
    return take_rows(P, index)


def _paired_values(values, index):
    return values.copy() if index is None else np.ascontiguousarray(values[index])


def _flag_inverted_particles(out, invalid):
    """Per-particle methods (LSQ, FD): flag particles whose F folds (det F <= 0), values kept.

    FEM flags the particles of its folded triangles; this gives every method the same
    ``inverted`` flag (and warning), so counts and summaries mean the same whatever the method.
    """
    H = out.H
    J = 1.0 + (H[:, 0, 0] + H[:, 1, 1]) + (H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] * H[:, 1, 0])
    with np.errstate(invalid="ignore"):
        inverted = (J <= 0.0) & ~invalid
    out.flags["inverted"] = inverted
    if inverted.any():
        out.warnings.append(f"{int(inverted.sum())} particle(s) with det F <= 0 (inverted); their values are "
                            "kept, see flags['inverted']")


def compute_strain(reference, current, method: str = DEFAULT_METHOD, fields=None, *, common_only: bool = False,
                   warn: bool = True, on_stage: Callable[[str], None] | None = None, **options) -> StrainResult:
    """Finite strain of ``current`` relative to ``reference``.

    reference, current: :class:`~fem_strain.Snapshot` (paired by id, any order)
        or (N, 2) position arrays (paired by row).
    method: ``"fem"`` (default), ``"fd"`` or ``"lsq"``; see ``fem_strain.methods.describe_methods()``.
    fields: names to compute (tuple or comma-separated string); ``None`` gives
        ``measures.DEFAULT_FIELDS``. Only these, and what they need, are computed.
    common_only: analyse the particles present in both snapshots instead of
        refusing snapshots whose ids differ.
    warn: also emit :class:`StrainWarning` for the messages in ``result.warnings``.
    on_stage: called with the name of each stage as it ends (``"pairing"``, then the
        method's stages, ``fem_strain.methods.stages(method)``, then ``"measures"``), e.g.
        to cancel a long call: an exception it raises propagates unchanged and nothing
        is left half-built (the mesh cache only ever holds complete meshes).
    options: method options (e.g. ``recovery="ppr"``, ``alpha=1.5`` for FEM).
    Returns a :class:`~fem_strain.result.StrainResult` in ascending id order.
    """
    t_start = time.perf_counter()
    timings = {}
    mod = get_method(method)
    fields = resolve_fields(fields, method)
    opts = validate_options(method, options)

    t0 = time.perf_counter()
    ref = _as_snapshot(reference, "reference")
    cur = _as_snapshot(current, "current")
    from .snapshot import pair_indices

    ids, ri, ci = pair_indices(ref, cur, common_only=common_only)  # None: the identity
    n = ids.shape[0]
    if n < 3:
        raise InputError(f"at least 3 paired particles are needed to compute strain, got {n}")
    from .snapshot import check_planar_pair

    plane = check_planar_pair(ref, cur, ri, ci)  # 3D data refused unless projected on purpose
    periodic = None
    if any(ref.periodic) or any(cur.periodic):
        # unwrap, canonical images and ghost particles across the seams (fem_strain.periodic)
        from .periodic import drop_ghosts, prepare_pair

        periodic = prepare_pair(ref, cur, _index(ri, n), _index(ci, n), ids, method=method, options=opts)
        X, x = periodic.X, periodic.x
        X_in, x_in, radius = periodic.X_all, periodic.x_all, periodic.radius_all
    else:
        X = X_in = _paired_rows(ref.positions, ri, owned=ref is not reference)
        x = x_in = _paired_rows(cur.positions, ci, owned=cur is not current)
        radius = None if ref.radius is None else _paired_values(ref.radius, ri)
    if ref.attrs or cur.attrs:
        # type, layer, vx... for the writers
        attrs, attr_sources = paired_attributes(ref, ri, cur, ci)
    else:
        attrs, attr_sources = {}, {}
    _check_magnitudes(X_in, "reference")
    _check_magnitudes(x_in, "current")
    timings["pairing"] = time.perf_counter() - t0
    on_stage = on_stage or no_stage
    on_stage("pairing")

    out = mod.compute(X_in, x_in, radius=radius, fields=fields, on_stage=on_stage, **opts)
    if periodic is not None:
        drop_ghosts(out, n)
        out.info.update(periodic.info)
    if plane is not None:
        out.info["plane"] = plane  # the snapshots' 3D positions were projected on this plane
    timings.update(out.timings)

    t0 = time.perf_counter()
    invalid = np.zeros(n, dtype=bool)
    for name in out.invalid_flags:
        invalid |= out.flags[name]
    if "inverted" not in out.flags:
        _flag_inverted_particles(out, invalid)
    # the fields of H and the method's own (out.extra: d2min...) in one call
    values = evaluate(out.H, fields, extra=out.extra)
    if invalid.any():
        for name, arr in values.items():
            if arr is out.H or name == "H":
                arr = arr.copy()
            arr = np.array(arr, copy=False)
            arr[invalid] = np.nan
            values[name] = arr
    # keep the requested order
    values = {f: values[f] for f in fields}
    timings["measures"] = time.perf_counter() - t0
    on_stage("measures")

    element = mesh = None
    element_flags = None
    if out.element is not None:
        element = LazyFields(out.element["H"], fields, extra={"area": out.element["area"]})
        element_flags = out.element.get("flags")
        mesh = TriMesh(points=X, triangles=out.triangles)
    timings["total"] = time.perf_counter() - t_start
    result = StrainResult(
        ids=ids,
        method=method,
        options=opts,
        values=values,
        flags=out.flags,
        valid=~invalid,
        reference_positions=X,
        current_positions=x,
        element=element,
        element_flags=element_flags,
        mesh=mesh,
        grid=out.grid,
        timings=timings,
        warnings=out.warnings,
        info=out.info,
        attrs=attrs,
        attr_sources=attr_sources,
        radius=None if ref.radius is None else (radius[:n] if periodic is None else _paired_values(ref.radius, ri)),
        invalid_flags=out.invalid_flags,
    )
    for msg in out.warnings:
        log.warning(msg)
        if warn:
            _warnings.warn(msg, StrainWarning, stacklevel=2)
    return result
