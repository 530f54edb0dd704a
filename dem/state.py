"""Particle state as a structure of arrays (SI units, float64, 2D disks).

Disks have unit thickness (1 m), as in PFC2D: ``mass = rho * pi * r^2 * 1 m``
and ``inertia = mass * r^2 / 2``.  Setting ``inertia[i] = inf`` suppresses the
rotation of particle ``i`` (its angular acceleration is torque / inf = 0).

The engine reorders particles (spatial sort at neighbour-list rebuilds), so the
row order is internal: identify particles by ``ids``, never by row.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fem_strain.errors import InputError

#: per-particle arrays, in the order they are stored / permuted
ARRAY_FIELDS = ("ids", "pos", "vel", "omega", "radius", "mass", "inertia", "material")


def take_rows(a: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``a[order]`` along the first axis, as a new C-contiguous array (the same values).

    ``np.take``, not fancy indexing: numpy's ``a[order]`` of an (N, 2) array copies row by row through
    its general index machinery, ~20x slower (0.57 against 0.024 ms at 16,797 rows; 1-D arrays are
    the same either way), and the neighbour-list rebuild reorders every (N, k) array each time."""
    return np.ascontiguousarray(np.take(a, order, axis=0))


@dataclass
class ParticleState:
    """Arrays of N disks.

    ids (N,) int64 unique; pos, vel (N, 2) m, m/s; omega (N,) rad/s
    (counter-clockwise); radius (N,) m; mass (N,) kg; inertia (N,) kg m^2;
    material (N,) int32 index into the material table; attrs: free per-particle
    int64 arrays (N,) (e.g. ``layer``) carried along through reorderings and
    removals.
    """

    ids: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    omega: np.ndarray
    radius: np.ndarray
    mass: np.ndarray
    inertia: np.ndarray
    material: np.ndarray
    attrs: dict = field(default_factory=dict)

    @classmethod
    def create(cls, pos, radius, densities, material=0, ids=None, vel=None, omega=None, attrs=None):
        """Build a state from positions and radii; masses from ``densities[material]``.

        pos (N, 2) m; radius (N,) or scalar m; densities: sequence of kg/m^3 per
        material index (e.g. ``MaterialTable.densities``); material scalar or (N,).
        """
        pos = np.array(pos, dtype=np.float64, order="C")
        if pos.ndim != 2 or pos.shape[1] != 2:
            raise InputError(f"pos must have shape (N, 2), got {pos.shape}")
        n = pos.shape[0]
        radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,)).copy()
        material = np.broadcast_to(np.asarray(material, dtype=np.int32), (n,)).copy()
        dens = np.asarray(densities, dtype=np.float64)
        if n and (material.min() < 0 or material.max() >= dens.size):
            raise InputError(f"material index out of range 0..{dens.size - 1}")
        mass = dens[material] * np.pi * radius**2
        inertia = 0.5 * mass * radius**2
        ids = np.arange(n, dtype=np.int64) if ids is None else np.array(ids, dtype=np.int64)
        vel = np.zeros((n, 2)) if vel is None else np.array(vel, dtype=np.float64, order="C")
        omega = np.zeros(n) if omega is None else np.array(omega, dtype=np.float64)
        st = cls(ids, pos, vel, omega, radius, mass, inertia, material,
                 {k: np.array(v, dtype=np.int64) for k, v in (attrs or {}).items()})
        st.validate()
        return st

    @property
    def n(self) -> int:
        return int(self.ids.shape[0])

    def validate(self) -> None:
        """Check shapes, dtypes and values; raise InputError naming the field."""
        n = self.ids.shape[0]
        shapes = {"pos": (n, 2), "vel": (n, 2), "omega": (n,), "radius": (n,), "mass": (n,),
                  "inertia": (n,), "material": (n,)}
        for name, shp in shapes.items():
            a = getattr(self, name)
            if a.shape != shp:
                raise InputError(f"state.{name} has shape {a.shape}, expected {shp}")
        for name, a in self.attrs.items():
            if a.shape != (n,):
                raise InputError(f"state.attrs[{name!r}] has shape {a.shape}, expected {(n,)}")
        if np.unique(self.ids).size != n:
            raise InputError("state.ids are not unique")
        if n and not (np.all(self.radius > 0) and np.all(np.isfinite(self.radius))):
            raise InputError("state.radius must be finite and > 0")
        if n and not np.all(self.mass > 0):
            raise InputError("state.mass must be > 0 (check the material densities)")
        for name in ("pos", "vel", "omega"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise InputError(f"state.{name} contains NaN or Inf")

    def arrays(self) -> dict:
        """All per-particle arrays by name (attrs prefixed ``attr:``)."""
        d = {k: getattr(self, k) for k in ARRAY_FIELDS}
        d.update({f"attr:{k}": v for k, v in self.attrs.items()})
        return d

    def permute(self, order: np.ndarray) -> None:
        """Reorder all rows in place: new row ``k`` is old row ``order[k]``."""
        for k in ARRAY_FIELDS:
            setattr(self, k, take_rows(getattr(self, k), order))
        self.attrs = {k: take_rows(v, order) for k, v in self.attrs.items()}

    def copy(self) -> ParticleState:
        return ParticleState(**{k: getattr(self, k).copy() for k in ARRAY_FIELDS},
                             attrs={k: v.copy() for k, v in self.attrs.items()})

    def to_dict(self) -> dict:
        return {k: v.copy() for k, v in self.arrays().items()}

    @classmethod
    def from_dict(cls, d: dict) -> ParticleState:
        attrs = {k[5:]: np.array(v, dtype=np.int64) for k, v in d.items() if k.startswith("attr:")}
        arrs = {k: np.array(d[k]) for k in ARRAY_FIELDS}
        st = cls(**arrs, attrs=attrs)
        st.validate()
        return st
