"""Material table and the pair rule that turns two materials into contact parameters.

Pair rule (documented contract; PFC2D linear contact model conventions):

* stiffness in series: ``k = k1 k2 / (k1 + k2)`` for the normal stiffness kn, the
  shear stiffness ks = ks_ratio * kn and the bond stiffnesses (a rigid wall
  material with ``kn = inf`` gives the particle's own stiffness);
* friction coefficient: ``mu = min(mu1, mu2)``; rolling coefficient likewise;
  the residual friction of slip softening (``residual_friction``, default the
  friction itself: no softening) likewise, ``mu_res = min(res1, res2)``; except
  that a rigid material (``kn = inf``: a wall) gives every pair with a particle
  its own friction, rolling and residual coefficients: a wall's friction is that
  of the interface, as an experiment specifies its base and wall friction (19 deg
  for sand and microbeads alike), whatever the grains' own friction;
* restitution: ``e = min(e1, e2)`` -> damping ratio
  ``beta = -ln e / sqrt(pi^2 + ln^2 e)`` and dashpots ``c_n = 2 beta sqrt(m_eff kn)``,
  ``c_s = 2 beta sqrt(m_eff ks)`` with ``m_eff = m_i m_j / (m_i + m_j)``
  (``m_i`` for a wall); e = 1 gives no dashpot;
* bond strengths (N per metre of thickness): ``min`` of the two; a pair is
  cohesive only when both materials are (both strengths > 0).

Units: density kg/m^3; stiffness N/m (per metre of thickness: 2D disks of unit
thickness); strengths N/m.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from fem_strain.errors import InputError


@dataclass(frozen=True)
class Material:
    """One material.  ``kn = inf`` is allowed for rigid wall materials.

    bond_kn / bond_ks_ratio: stiffness of the contact bond spring acting in
    parallel with the contact (default: the contact's own kn and ks_ratio).
    """

    name: str = "default"
    density: float = 2650.0
    kn: float = 1e7
    ks_ratio: float = 1.0
    friction: float = 0.5
    restitution: float = 0.5
    rolling_friction: float = 0.0
    bond_normal_strength: float = 0.0
    bond_shear_strength: float = 0.0
    bond_kn: float | None = None
    bond_ks_ratio: float | None = None
    residual_friction: float | None = None   # slip softening: friction after the slip scale

    def __post_init__(self):
        if not (self.kn > 0):
            raise InputError(f"material {self.name!r}: kn must be > 0, got {self.kn}")
        if not (self.density >= 0 and math.isfinite(self.density)):
            raise InputError(f"material {self.name!r}: density must be >= 0, got {self.density}")
        if not (0 <= self.ks_ratio < math.inf):
            raise InputError(f"material {self.name!r}: ks_ratio must be >= 0, got {self.ks_ratio}")
        if not (self.friction >= 0):
            raise InputError(f"material {self.name!r}: friction must be >= 0, got {self.friction}")
        if not (0 < self.restitution <= 1):
            raise InputError(f"material {self.name!r}: restitution must be in (0, 1], got {self.restitution}")
        if not (self.rolling_friction >= 0):
            raise InputError(f"material {self.name!r}: rolling_friction must be >= 0")
        if self.residual_friction is not None and not (0 <= self.residual_friction <= self.friction):
            raise InputError(f"material {self.name!r}: residual_friction must be in [0, friction = "
                             f"{self.friction}], got {self.residual_friction}")
        if not (self.bond_normal_strength >= 0 and self.bond_shear_strength >= 0):
            raise InputError(f"material {self.name!r}: bond strengths must be >= 0")

    @property
    def cohesive(self) -> bool:
        return self.bond_normal_strength > 0 and self.bond_shear_strength > 0


def damping_ratio(e) -> np.ndarray:
    """Critical damping ratio of a linear spring-dashpot giving restitution ``e``."""
    e = np.asarray(e, dtype=np.float64)
    le = np.log(e)
    return -le / np.sqrt(np.pi**2 + le**2)


def series(k1, k2) -> np.ndarray:
    """Springs in series, with ``inf`` meaning rigid: k1 k2 / (k1 + k2)."""
    k1 = np.asarray(k1, dtype=np.float64)
    k2 = np.asarray(k2, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = k1 * k2 / (k1 + k2)
    k = np.where(np.isinf(k1), k2, k)
    k = np.where(np.isinf(k2), k1, k)
    return k


class MaterialTable:
    """Materials by index, with (M, M) pair parameter arrays (row-major, flattened
    views ``*_flat`` for the kernels: entry ``a * M + b``)."""

    FIELDS = ("kn", "ks", "mu", "mu_res", "beta", "mur", "bond_kn", "bond_ks", "bond_sn", "bond_ss")

    def __init__(self, materials):
        mats = list(materials)
        if not mats:
            raise InputError("a material table needs at least one material")
        for m in mats:
            if not isinstance(m, Material):
                raise InputError(f"expected Material, got {type(m).__name__}")
        self.materials = mats
        get = lambda f: np.array([getattr(m, f) for m in mats], dtype=np.float64)
        kn = get("kn")
        ks = kn * get("ks_ratio")
        bkn = np.array([m.kn if m.bond_kn is None else m.bond_kn for m in mats], dtype=np.float64)
        bks = bkn * np.array([m.ks_ratio if m.bond_ks_ratio is None else m.bond_ks_ratio for m in mats])
        a, b = np.meshgrid(np.arange(len(mats)), np.arange(len(mats)), indexing="ij")
        self.kn = series(kn[a], kn[b])
        self.ks = series(ks[a], ks[b])
        rigid = ~np.isfinite(kn)

        def pair(v):
            # min of the two; a wall's own value against a particle (module docstring)
            return np.where(rigid[a] & ~rigid[b], v[a], np.where(rigid[b] & ~rigid[a], v[b], np.minimum(v[a], v[b])))
        self.mu = pair(get("friction"))
        res = np.array([m.friction if m.residual_friction is None else m.residual_friction for m in mats])
        self.mu_res = pair(res)
        self.beta = damping_ratio(np.minimum(get("restitution")[a], get("restitution")[b]))
        self.mur = pair(get("rolling_friction"))
        sn, ss = get("bond_normal_strength"), get("bond_shear_strength")
        self.bond_sn = np.minimum(sn[a], sn[b])
        self.bond_ss = np.minimum(ss[a], ss[b])
        coh = (sn > 0) & (ss > 0)
        self.cohesive = coh[a] & coh[b]
        self.bond_kn = np.where(self.cohesive, series(bkn[a], bkn[b]), 0.0)
        self.bond_ks = np.where(self.cohesive, series(bks[a], bks[b]), 0.0)
        for f in self.FIELDS:
            setattr(self, f + "_flat", np.ascontiguousarray(getattr(self, f).ravel()))

    def __len__(self):
        return len(self.materials)

    @property
    def densities(self) -> np.ndarray:
        return np.array([m.density for m in self.materials], dtype=np.float64)

    @property
    def softens(self) -> bool:
        """Some pair has a residual friction below its friction."""
        return bool(np.any(self.mu_res < self.mu))

    def index(self, name: str) -> int:
        for i, m in enumerate(self.materials):
            if m.name == name:
                return i
        raise InputError(f"no material named {name!r}; have {[m.name for m in self.materials]}")

    def pair(self, a: int, b: int) -> dict:
        """Pair parameters of materials a and b (for inspection and tests)."""
        return {f: float(getattr(self, f)[a, b]) for f in self.FIELDS}

    def with_restitution(self, restitution: float) -> MaterialTable:
        """The same table with every material's restitution set to ``restitution`` (1: no contact
        dashpots at all, particle pairs, walls and bonds)."""
        return MaterialTable([replace(m, restitution=float(restitution)) for m in self.materials])

    def to_list(self) -> list:
        return [asdict(m) for m in self.materials]

    @classmethod
    def from_list(cls, items) -> MaterialTable:
        return cls([Material(**dict(d)) for d in items])
