"""Manufactured deformations with closed-form deformation gradients.

Each :class:`Deformation` maps reference positions ``X`` (N, 2) to current
positions ``x`` (N, 2) and gives the exact ``F`` (N, 2, 2), so every strain
measure has an exact value to compare with (through :mod:`fem_strain.measures`,
the same code the methods use, applied to the exact ``H = F - I``).
The reference domain is the unit square unless a layout says otherwise;
maps are written for coordinates of order 1 and scale with ``length``.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from collections.abc import Callable

import numpy as np

from ..errors import InputError
from ..measures import evaluate

__all__ = ["Deformation", "DEFORMATIONS", "SPACING_DEFORMATIONS", "get_deformation", "affine", "rigid", "nonlinear", "shear_band", "band", "noisy", "BANDS", "exact_fields"]


@dataclass(frozen=True)
class Deformation:
    name: str
    description: str
    map: Callable[[np.ndarray], np.ndarray]
    F: Callable[[np.ndarray], np.ndarray]

    def __call__(self, X):
        return self.map(np.asarray(X, dtype=np.float64))

    def H(self, X):
        F = self.F(np.asarray(X, dtype=np.float64))
        F[:, 0, 0] -= 1.0
        F[:, 1, 1] -= 1.0
        return F


def affine(A=((1.3, 0.4), (-0.2, 0.8)), b=(0.1, -0.3)) -> Deformation:
    """x = A X + b (constant F = A)."""
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    return Deformation(
        "affine",
        f"x = A X + b, A = {A.tolist()}",
        lambda X: X @ A.T + b,
        lambda X: np.broadcast_to(A, (X.shape[0], 2, 2)).copy(),
    )


def rigid(angle_deg: float, translation=(5.0, -2.0), centre=(0.5, 0.5)) -> Deformation:
    """Rotation by ``angle_deg`` about ``centre`` plus a translation: E = 0, J = 1 exactly."""
    t = np.deg2rad(angle_deg)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    c = np.asarray(centre, dtype=float)
    d = np.asarray(translation, dtype=float)
    return Deformation(
        f"rotation{angle_deg:g}",
        f"rigid rotation by {angle_deg:g} deg plus translation {tuple(d)}",
        lambda X: (X - c) @ R.T + c + d,
        lambda X: np.broadcast_to(R, (X.shape[0], 2, 2)).copy(),
    )


def nonlinear(length: float = 1.0) -> Deformation:
    """A smooth, strongly nonlinear map with |E| of order 1 and J in about [0.35, 1.5] on the unit square.

    x = X + L [0.2 s^2 + 0.25 sin(pi t),  0.2 sin(pi s) cos(pi t / 2)],  s = X/L, t = Y/L.
    """
    L = float(length)

    def m(X):
        s, t = X[:, 0] / L, X[:, 1] / L
        out = X.copy()
        out[:, 0] += L * (0.2 * s * s + 0.25 * np.sin(np.pi * t))
        out[:, 1] += L * (0.2 * np.sin(np.pi * s) * np.cos(0.5 * np.pi * t))
        return out

    def F(X):
        s, t = X[:, 0] / L, X[:, 1] / L
        out = np.zeros((X.shape[0], 2, 2))
        out[:, 0, 0] = 1.0 + 0.4 * s
        out[:, 0, 1] = 0.25 * np.pi * np.cos(np.pi * t)
        out[:, 1, 0] = 0.2 * np.pi * np.cos(np.pi * s) * np.cos(0.5 * np.pi * t)
        out[:, 1, 1] = 1.0 - 0.1 * np.pi * np.sin(np.pi * s) * np.sin(0.5 * np.pi * t)
        return out

    return Deformation("nonlinear", "smooth nonlinear map, |E| ~ 1", m, F)


def shear_band(offset: float = 0.15, width: float = 0.03, dip_deg: float = 30.0,
               point=(0.5, 0.5), length: float = 1.0) -> Deformation:
    """A localised simple-shear band (tanh profile), like a thrust dipping at ``dip_deg``.

    The hanging wall moves by ``offset`` along the band, up-dip toward -x (a
    thrust verging to the left), across a band of half-width ``width``:
    u = (offset/2) (1 + tanh(n . (X - X0) / width)) t, with t the band
    direction and n its normal; F = I + c t n^T (isochoric: J = 1).
    """
    b = np.deg2rad(dip_deg)
    tvec = np.array([-np.cos(b), np.sin(b)])  # up-dip, toward the foreland (-x)
    nvec = np.array([np.sin(b), np.cos(b)])  # upward normal: the hanging wall is above
    X0 = np.asarray(point, dtype=float) * length
    d = offset * length
    w = width * length

    def m(X):
        z = (X - X0) @ nvec / w
        return X + 0.5 * d * (1.0 + np.tanh(z))[:, None] * tvec

    def F(X):
        z = (X - X0) @ nvec / w
        c = 0.5 * d / w / np.cosh(z) ** 2
        out = np.zeros((X.shape[0], 2, 2))
        out[:, 0, 0] = 1.0
        out[:, 1, 1] = 1.0
        out += c[:, None, None] * np.outer(tvec, nvec)[None]
        return out

    return Deformation("shear_band", f"tanh shear band, offset {offset}, half-width {width}, dip {dip_deg} deg", m, F)


def noisy(base: Deformation, amplitude: float, spacing: float, seed: int = 12345) -> Deformation:
    """``base`` plus grain-scale non-affine motion: each particle moves by ``amplitude x spacing`` in a random direction.

    The exact strain is the base map's: the noise stands for the non-affine
    rearrangements of real granular flow, which a strain measure at the
    continuum scale should filter out. The direction of particle p is drawn
    from a generator seeded by ``seed`` and the positions' count, so the same
    X gives the same x on every call.
    """
    a = float(amplitude) * float(spacing)

    def m(X):
        rng = np.random.default_rng([seed, X.shape[0]])
        t = rng.uniform(0.0, 2.0 * np.pi, X.shape[0])
        return base(X) + a * np.column_stack([np.cos(t), np.sin(t)])

    return Deformation(f"noisy_{base.name}", f"{base.description}, plus random non-affine displacements of "
                       f"{amplitude:g} spacing", m, base.F)


#: tanh shear bands of half-width (in mean particle spacings) -> (slip, dip in degrees): from under-resolved to resolved
BANDS = {2: (0.1, 20.0), 4: (0.2, 30.0), 10: (0.3, 40.0), 20: (0.3, 25.0)}
#: noise amplitude (in mean spacings) of the noisy benchmark maps
NOISE_AMPLITUDE = 0.1


def band(half_width_spacings: float, spacing: float) -> Deformation:
    """The shear band of :data:`BANDS` with half-width ``half_width_spacings x spacing`` (slip and dip from the table)."""
    slip, dip = BANDS.get(half_width_spacings, (0.2, 30.0))
    d = shear_band(offset=slip, width=half_width_spacings * spacing, dip_deg=dip)
    return Deformation(f"band{half_width_spacings:g}", f"tanh shear band, half-width {half_width_spacings:g} spacings, "
                       f"slip {slip:g}, dip {dip:g} deg", d.map, d.F)


DEFORMATIONS = {
    "affine": affine,
    "rotation30": lambda: rigid(30.0),
    "rotation90": lambda: rigid(90.0),
    "rotation180": lambda: rigid(180.0),
    "nonlinear": nonlinear,
    "shear_band": shear_band,
    **{f"band{w}": functools.partial(band, w) for w in BANDS},
    "noisy_nonlinear": lambda spacing: noisy(nonlinear(), NOISE_AMPLITUDE, spacing),
    "noisy_band10": lambda spacing: noisy(band(10, spacing), NOISE_AMPLITUDE, spacing),
}
#: deformations defined relative to the layout's mean particle spacing (they take ``spacing=``)
SPACING_DEFORMATIONS = tuple(n for n in DEFORMATIONS if n.startswith(("band", "noisy_")))


def get_deformation(name: str, *, spacing: float | None = None, **kwargs) -> Deformation:
    """The named deformation; those in :data:`SPACING_DEFORMATIONS` need the layout's mean ``spacing`` (m)."""
    if name not in DEFORMATIONS:
        raise InputError(f"unknown deformation {name!r}; valid: {', '.join(DEFORMATIONS)}")
    if name in SPACING_DEFORMATIONS:
        if spacing is None:
            raise InputError(f"deformation {name!r} is defined in particle spacings: give spacing=")
        return DEFORMATIONS[name](spacing, **kwargs)
    return DEFORMATIONS[name](**kwargs)


def exact_fields(deformation: Deformation, X, fields) -> dict:
    """Exact values of ``fields`` at reference positions X, through the shared measures code."""
    return evaluate(deformation.H(X), fields)
