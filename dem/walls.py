"""Line-segment walls with a material and a prescribed velocity.

A wall is the segment ``p0 -> p1`` (m).  It is two-sided: a disk touches it
when the distance from its centre to the closest point of the segment (end
points included) is below its radius.  Walls translate rigidly with their
prescribed velocity (m/s), ``p += v dt`` each step; they have infinite mass, so
their contact with a particle uses ``m_eff = m_particle``.  Contact parameters
come from the material table with the same pair rule as two particles (give the
wall material ``kn = inf`` for a rigid wall).  The tangential (and rolling)
history of each particle-wall contact is kept per (particle, wall) by the
simulation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fem_strain.errors import InputError


@dataclass
class Wall:
    p0: tuple
    p1: tuple
    material: int = 0
    velocity: tuple = (0.0, 0.0)
    name: str = ""


class WallSet:
    """W walls as arrays: p0, p1, velocity (W, 2) float64; material (W,) int32; names."""

    def __init__(self, walls=()):
        walls = list(walls)
        w = len(walls)
        self.p0 = np.array([x.p0 for x in walls], dtype=np.float64).reshape(w, 2)
        self.p1 = np.array([x.p1 for x in walls], dtype=np.float64).reshape(w, 2)
        self.velocity = np.array([x.velocity for x in walls], dtype=np.float64).reshape(w, 2)
        self.material = np.array([x.material for x in walls], dtype=np.int32).reshape(w)
        self.names = [x.name or f"wall{k}" for k, x in enumerate(walls)]
        if len(set(self.names)) != w:
            raise InputError(f"wall names must be unique, got {self.names}")
        if w and np.any(np.hypot(*(self.p1 - self.p0).T) <= 0):
            raise InputError("a wall segment has zero length")
        if not (np.all(np.isfinite(self.p0)) and np.all(np.isfinite(self.p1))
                and np.all(np.isfinite(self.velocity))):
            raise InputError("wall end points and velocities must be finite")

    def __len__(self):
        return int(self.p0.shape[0])

    def index(self, key) -> int:
        if isinstance(key, (int, np.integer)):
            if not 0 <= key < len(self):
                raise InputError(f"wall index {key} out of range 0..{len(self) - 1}")
            return int(key)
        try:
            return self.names.index(key)
        except ValueError:
            raise InputError(f"no wall named {key!r}; have {self.names}") from None

    def set_velocity(self, key, velocity) -> None:
        v = np.asarray(velocity, dtype=np.float64)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise InputError(f"wall velocity must be 2 finite numbers, got {velocity!r}")
        self.velocity[self.index(key)] = v

    @property
    def moving(self) -> bool:
        return bool(np.any(self.velocity != 0.0))

    def to_dict(self) -> dict:
        return {"p0": self.p0.copy(), "p1": self.p1.copy(), "velocity": self.velocity.copy(),
                "material": self.material.copy(), "names": np.array(self.names, dtype=str)}

    @classmethod
    def from_dict(cls, d) -> WallSet:
        ws = cls()
        ws.p0 = np.array(d["p0"], dtype=np.float64).reshape(-1, 2)
        ws.p1 = np.array(d["p1"], dtype=np.float64).reshape(-1, 2)
        ws.velocity = np.array(d["velocity"], dtype=np.float64).reshape(-1, 2)
        ws.material = np.array(d["material"], dtype=np.int32).reshape(-1)
        ws.names = [str(s) for s in np.asarray(d["names"]).reshape(-1)]
        return ws


def box_walls(x0, x1, y0, y1, material=0, top=False):
    """Convenience: base (y0), left (x0) and right (x1) walls of a box, optional top."""
    walls = [Wall((x0, y0), (x1, y0), material, name="base"),
             Wall((x0, y0), (x0, y1), material, name="left"),
             Wall((x1, y0), (x1, y1), material, name="right")]
    if top:
        walls.append(Wall((x0, y1), (x1, y1), material, name="top"))
    return WallSet(walls)
