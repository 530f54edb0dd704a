"""The one implementation of the finite-strain measures (DESIGN.md section 3).

Every method (FEM, FD, LSQ) estimates the displacement gradient ``H = du/dX``
and hands it here; nothing else in the package computes a strain measure.

All functions are vectorised over a leading axis: ``H`` is ``(M, 2, 2)`` and
scalar fields come back as ``(M,)``, tensor fields as ``(M, 2, 2)``.
Everything is evaluated in closed form for 2x2 matrices (no ``eig``/``svd``),
so it is fast, branch-free and exact for rigid motions up to round-off.

Only what is asked for is computed: :func:`evaluate` resolves the requested
names through their dependencies, so ``fields=("J",)`` never touches the
principal directions or the polar decomposition.

Precision note: ``E`` is formed as ``(H + H^T + H^T H) / 2`` rather than
``(F^T F - I) / 2``; the latter subtracts numbers close to 1 and loses all
digits of a strain of 1e-12.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numba
import numpy as np

from .errors import InputError, did_you_mean
from .methods import DEFAULT_METHOD
from .numba_config import PARALLEL_OPTS


__all__ = [
    "FIELDS",
    "DEFAULT_FIELDS",
    "Field",
    "evaluate",
    "resolve_fields",
    "field_info",
    "describe_fields",
    "is_h_field",
]


@dataclass(frozen=True)
class Field:
    name: str
    kind: str  # "scalar" or "tensor"
    description: str
    needs: tuple[str, ...]
    compute: Callable[[dict], np.ndarray]
    methods: tuple[str, ...] = ("fem", "fd", "lsq")


def _c(H, i, j):
    return H[:, i, j]


# The three measures every default request needs are single fused passes
# (numpy would make a temporary per operator: ~5x slower at 1e6 particles).
@numba.njit(**PARALLEL_OPTS)
def _F_kernel(H):
    F = np.empty_like(H)
    for n in numba.prange(H.shape[0]):
        F[n, 0, 0] = H[n, 0, 0] + 1.0
        F[n, 0, 1] = H[n, 0, 1]
        F[n, 1, 0] = H[n, 1, 0]
        F[n, 1, 1] = H[n, 1, 1] + 1.0
    return F


@numba.njit(**PARALLEL_OPTS)
def _E_kernel(H):
    E = np.empty_like(H)
    for n in numba.prange(H.shape[0]):
        h11 = H[n, 0, 0]
        h12 = H[n, 0, 1]
        h21 = H[n, 1, 0]
        h22 = H[n, 1, 1]
        E[n, 0, 0] = h11 + 0.5 * (h11 * h11 + h21 * h21)
        E[n, 1, 1] = h22 + 0.5 * (h12 * h12 + h22 * h22)
        e12 = 0.5 * (h12 + h21 + h11 * h12 + h21 * h22)
        E[n, 0, 1] = e12
        E[n, 1, 0] = e12
    return E


@numba.njit(**PARALLEL_OPTS)
def _E_component_kernel(H, i, j):
    """E[:, i, j] straight from H (the same expressions as _E_kernel, so the same bits), without
    the (M, 2, 2) E a scalar request does not need."""
    out = np.empty(H.shape[0])
    for n in numba.prange(H.shape[0]):
        h11 = H[n, 0, 0]
        h12 = H[n, 0, 1]
        h21 = H[n, 1, 0]
        h22 = H[n, 1, 1]
        if i == 0 and j == 0:
            out[n] = h11 + 0.5 * (h11 * h11 + h21 * h21)
        elif i == 1 and j == 1:
            out[n] = h22 + 0.5 * (h12 * h12 + h22 * h22)
        else:
            out[n] = 0.5 * (h12 + h21 + h11 * h12 + h21 * h22)
    return out


@numba.njit(**PARALLEL_OPTS)
def _J_kernel(H):
    J = np.empty(H.shape[0])
    for n in numba.prange(H.shape[0]):
        h11 = H[n, 0, 0]
        h12 = H[n, 0, 1]
        h21 = H[n, 1, 0]
        h22 = H[n, 1, 1]
        # 1 + tr H + det H: keeps the digits of a tiny volume change
        J[n] = 1.0 + (h11 + h22) + (h11 * h22 - h12 * h21)
    return J


def _F(v):
    return _F_kernel(np.ascontiguousarray(v["H"]))


def _E(v):
    return _E_kernel(np.ascontiguousarray(v["H"]))


def _J(v):
    return _J_kernel(np.ascontiguousarray(v["H"]))


def _E_dev(v):
    E = v["E"]
    d = 0.5 * (E[:, 0, 0] - E[:, 1, 1])
    out = np.empty_like(E)
    out[:, 0, 0] = d
    out[:, 1, 1] = -d
    out[:, 0, 1] = E[:, 0, 1]
    out[:, 1, 0] = E[:, 0, 1]
    return out


def _radius(v):
    """Radius of Mohr's circle of E: sqrt(((E11-E22)/2)^2 + E12^2)."""
    E = v["E"]
    return np.hypot(0.5 * (E[:, 0, 0] - E[:, 1, 1]), E[:, 0, 1])


def _distortion(v):
    # II of the 2D deviator: -(E'_ij E'_ij)/2 = -(((E11-E22)/2)^2 + E12^2)
    E = v["E"]
    d = 0.5 * (E[:, 0, 0] - E[:, 1, 1])
    return -(d * d + E[:, 0, 1] ** 2)


def _eps(v):
    H = v["H"]
    out = np.empty_like(H)
    out[:, 0, 0] = H[:, 0, 0]
    out[:, 1, 1] = H[:, 1, 1]
    out[:, 0, 1] = 0.5 * (H[:, 0, 1] + H[:, 1, 0])
    out[:, 1, 0] = out[:, 0, 1]
    return out


def _almansi(v):
    # e = (I - b^-1) / 2 with b = F F^T; b^-1 = adj(b) / det(b), det(b) = J^2.
    F = v["F"]
    J = v["J"]
    f11, f12, f21, f22 = _c(F, 0, 0), _c(F, 0, 1), _c(F, 1, 0), _c(F, 1, 1)
    b11 = f11 * f11 + f12 * f12
    b22 = f21 * f21 + f22 * f22
    b12 = f11 * f21 + f12 * f22
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / (J * J)
        out = np.empty_like(F)
        out[:, 0, 0] = 0.5 * (1.0 - b22 * inv_det)
        out[:, 1, 1] = 0.5 * (1.0 - b11 * inv_det)
        out[:, 0, 1] = 0.5 * b12 * inv_det
        out[:, 1, 0] = out[:, 0, 1]
    return out


def _rotation(v):
    # Polar decomposition F = R U in 2D: R is the rotation by
    # atan2(F21 - F12, F11 + F22) (exact for J > 0; for J <= 0 the element is
    # inverted and flagged, the angle is that of the nearest rotation).
    F = v["F"]
    return np.arctan2(F[:, 1, 0] - F[:, 0, 1], F[:, 0, 0] + F[:, 1, 1])


def _von_mises(v):
    # OVITO 3.17's AtomicStrainModifier in a 2D cell: sqrt(E12^2 + (E11 - E22)^2 / 2).
    # With /4 it would be the Mohr radius (shear_max); OVITO's /2 is larger by up to sqrt(2),
    # so the two are kept as separate fields and never substituted for each other.
    E = v["E"]
    return np.sqrt(E[:, 0, 1] ** 2 + 0.5 * (E[:, 0, 0] - E[:, 1, 1]) ** 2)


def _E1(v):
    E = v["E"]
    return 0.5 * (E[:, 0, 0] + E[:, 1, 1]) + v["_mohr_radius"]


def _E2(v):
    E = v["E"]
    return 0.5 * (E[:, 0, 0] + E[:, 1, 1]) - v["_mohr_radius"]


def _stretch(name):
    def f(v):
        with np.errstate(invalid="ignore"):
            # 1 + 2 E_i = lambda_i^2 >= 0 up to round-off; clip the round-off
            return np.sqrt(np.maximum(1.0 + 2.0 * v[name], 0.0))

    return f


def _theta1(v):
    E = v["E"]
    return 0.5 * np.arctan2(2.0 * E[:, 0, 1], E[:, 0, 0] - E[:, 1, 1])


def _component(tensor, i, j):
    return lambda v: np.ascontiguousarray(v[tensor][:, i, j])


def _E_component(i, j):
    """A component of E: copied from E when it is being computed anyway, else straight from H."""
    def f(v):
        if "E" in v:
            return np.ascontiguousarray(v["E"][:, i, j])
        return _E_component_kernel(np.ascontiguousarray(v["H"]), i, j)

    return f


_defs = [
    Field("H", "tensor", "displacement gradient du_i/dX_j", (), lambda v: v["H"]),
    Field("F", "tensor", "deformation gradient F = I + H", ("H",), _F),
    Field("E", "tensor", "Green-Lagrange strain (F^T F - I)/2", ("H",), _E),
    Field("E11", "scalar", "Green-Lagrange E11 (horizontal normal)", ("H",), _E_component(0, 0)),
    Field("E22", "scalar", "Green-Lagrange E22 (vertical normal)", ("H",), _E_component(1, 1)),
    Field("E12", "scalar", "Green-Lagrange E12 = E21 (shear)", ("H",), _E_component(0, 1)),
    Field("J", "scalar", "area ratio det F = v/V (<= 0: inverted)", ("H",), _J),
    Field("E_dev", "tensor", "deviatoric Green-Lagrange strain E - tr(E)/2 I", ("E",), _E_dev),
    Field("distortion", "scalar", "second invariant of the deviator II_E' = -E'_ij E'_ij / 2 (<= 0)", ("E",), _distortion),
    Field("eps", "tensor", "infinitesimal strain (H + H^T)/2", ("H",), _eps),
    Field("almansi", "tensor", "Euler-Almansi strain (I - F^-T F^-1)/2", ("F", "J"), _almansi),
    Field("rotation", "scalar", "rotation angle of R in F = R U, radians, counter-clockwise positive", ("F",), _rotation),
    Field("_mohr_radius", "scalar", "internal", ("E",), _radius),
    Field("E1", "scalar", "major principal Green-Lagrange strain", ("E", "_mohr_radius"), _E1),
    Field("E2", "scalar", "minor principal Green-Lagrange strain", ("E", "_mohr_radius"), _E2),
    Field("stretch1", "scalar", "major principal stretch sqrt(1 + 2 E1)", ("E1",), _stretch("E1")),
    Field("stretch2", "scalar", "minor principal stretch sqrt(1 + 2 E2)", ("E2",), _stretch("E2")),
    Field("theta1", "scalar", "direction of E1 from the x axis, radians in (-pi/2, pi/2]", ("E",), _theta1),
    Field("shear_max", "scalar", "maximum shear (tensor) strain (E1 - E2)/2", ("_mohr_radius",), lambda v: v["_mohr_radius"]),
    Field("von_mises", "scalar", "OVITO's 2D 'Shear Strain' sqrt(E12^2 + (E11-E22)^2/2) (not shear_max)", ("E",), _von_mises),
]

FIELDS: dict[str, Field] = {f.name: f for f in _defs}
#: Extra per-method fields that are not functions of H (computed by the method itself).
METHOD_FIELDS = {
    "d2min": Field("d2min", "scalar", "Falk-Langer non-affine residual D2min (m^2)", (), lambda v: v["d2min"], ("lsq",)),
}

#: The documented default set when ``fields=None``.
DEFAULT_FIELDS = ("F", "E", "E11", "E22", "E12", "J", "distortion", "shear_max", "rotation")


def public_fields(method: str | None = None) -> list[str]:
    """Names a caller may request (for one method, or all)."""
    names = [n for n in FIELDS if not n.startswith("_")]
    names += [n for n, f in METHOD_FIELDS.items() if method is None or method in f.methods]
    return names


def is_h_field(name: str) -> bool:
    """True for a public field that is a function of H (evaluated here, on particles, elements or grid
    nodes); False for a method's own field (``d2min``) or an unknown name. The one place this is decided."""
    return name in FIELDS and not name.startswith("_")


def describe_fields(method: str | None = None) -> list[dict]:
    """Every field a caller may request (for one method, or all), as plain data:
    ``{"name", "kind" ("scalar" or "tensor"), "description", "methods"}``."""
    return [{"name": n, "kind": f.kind, "description": f.description, "methods": list(f.methods)}
            for n, f in ((n, field_info(n)) for n in public_fields(method))]


def field_info(name: str) -> Field:
    if name in FIELDS and not name.startswith("_"):
        return FIELDS[name]
    if name in METHOD_FIELDS:
        return METHOD_FIELDS[name]
    raise InputError(f"unknown field {name!r}{did_you_mean(name, public_fields())}; "
                     f"valid fields: {', '.join(public_fields())}")


def resolve_fields(fields: Iterable[str] | str | None, method: str = DEFAULT_METHOD) -> tuple[str, ...]:
    """Validate a field request; ``None`` means :data:`DEFAULT_FIELDS`.

    Accepts a comma-separated string too (CLI, HTTP). Order is kept, duplicates dropped.
    Every unknown or unavailable name is reported at once, each with a "did you mean".
    """
    if fields is None:
        return DEFAULT_FIELDS
    if isinstance(fields, str):
        fields = [f.strip() for f in fields.split(",") if f.strip()]
    out: list[str] = []
    unknown: list[str] = []
    wrong_method: list[str] = []
    valid = public_fields(method)
    for name in fields:
        if not isinstance(name, str):
            raise InputError(f"field names must be strings, got {name!r}")
        if name.startswith("_") or (name not in FIELDS and name not in METHOD_FIELDS):
            unknown.append(f"{name!r}{did_you_mean(name, valid)}")
            continue
        f = field_info(name)
        if method not in f.methods:
            wrong_method.append(f"field {name!r} is only available with method(s) {', '.join(f.methods)}, "
                                f"not {method!r}")
            continue
        if name not in out:
            out.append(name)
    if unknown or wrong_method:
        parts = []
        if unknown:
            parts.append(f"unknown field{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}")
        parts.extend(wrong_method)
        raise InputError("; ".join(parts) + f"; valid fields: {', '.join(valid)}")
    if not out:
        raise InputError(f"no fields requested; valid fields: {', '.join(public_fields(method))}")
    return tuple(out)


def evaluate(H: np.ndarray, fields: Iterable[str], extra: dict | None = None) -> dict[str, np.ndarray]:
    """Evaluate the requested measures from displacement gradients.

    H: (M, 2, 2) float64 displacement gradient ``du_i/dX_j``.
    fields: names from :data:`FIELDS` (and method fields present in ``extra``).
    Returns {name: (M,) or (M, 2, 2)} for exactly the requested names; the
    intermediates they need are computed once and not returned.
    """
    H = np.asarray(H, dtype=np.float64)
    if H.ndim != 3 or H.shape[1:] != (2, 2):
        raise InputError(f"H must have shape (M, 2, 2), got {H.shape}")
    values: dict[str, np.ndarray] = {"H": H}
    if extra:
        values.update(extra)

    def need(name):
        if name in values:
            return values[name]
        f = FIELDS.get(name)
        if f is None:
            raise InputError(f"field {name!r} is not available here")
        for dep in f.needs:
            need(dep)
        values[name] = f.compute(values)
        return values[name]

    try:
        return {name: need(name) for name in fields}
    finally:
        # the recursive closure refers to itself (function -> cell -> function), a cycle that
        # kept every intermediate array alive until the next full GC: about 80 MB per
        # 1e5-particle frame piled up over a series. Break it so they are freed now.
        need = None

