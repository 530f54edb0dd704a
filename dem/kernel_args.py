"""The argument groups of the compiled step loop (``integrate.step_loop``).

``advance`` used to take ~70 positional arguments assembled by position; one
mis-ordered array compiled and ran silently wrong.  It now takes six named
groups (``typing.NamedTuple``, which numba compiles as a struct whose fields are
read by name, free at run time):

``ParticleArrays``  per-particle state and inverse mass/inertia (N rows)
``ContactArrays``   the half Verlet list, its per-contact history and forces,
                    the displacement reference, near-wall flags and the
                    per-chunk reduction scratch
``PairTables``      the flattened (M*M,) pair parameter tables of the contact law
``BondArrays``      contact bonds (CSR by their first particle over the first
                    ``start[N]`` bonds, the only ones the kernels see), their
                    tables and break records; without bonds: empty arrays of the same
                    types and consistent shapes (the bond rows are skipped)
``WallArrays``      wall segments, their (W*M,) tables and the (N, W) history
``StepParams``      scalars of the step: flags, gravity, damping, dt, limits

``check_groups`` refuses a group of the wrong kind, a field of the wrong dtype,
dimension or memory layout, and any shape inconsistent with the others (N, P,
B, W, M), with an ``InputError`` naming the group and field, *before* numba
sees the call (a wrong type would otherwise compile a new specialisation, or a
wrong shape index out of bounds).  ``Simulation`` builds every group in one
place (``Simulation._kernel_groups``) at every entry into the compiled loop, so
no cached argument tuple can go stale; the check is repeated whenever any array
is not the very object already checked (``unchanged``).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fem_strain.errors import InputError


class ParticleArrays(NamedTuple):
    pos: np.ndarray          # (N, 2) float64, m
    vel: np.ndarray          # (N, 2) float64, m/s (half step)
    omega: np.ndarray        # (N,) float64, rad/s
    radius: np.ndarray       # (N,) float64, m
    mass: np.ndarray         # (N,) float64, kg
    inv_mass: np.ndarray     # (N,) float64, 1/kg
    inv_inertia: np.ndarray  # (N,) float64, 0 for suppressed rotation
    material: np.ndarray     # (N,) int32


class ContactArrays(NamedTuple):
    start: np.ndarray        # (N+1,) int64 CSR offsets of the half list
    pj: np.ndarray           # (P,) int64 second particle of pair k
    rev_start: np.ndarray    # (N+1,) int64 pairs where a particle is the j side
    rev_k: np.ndarray        # (P,) int64
    xi: np.ndarray           # (P,) float64 tangential history
    theta: np.ndarray        # (P,) float64 rolling history, (0,) without rolling
    slip: np.ndarray         # (P,) float64 accumulated plastic slip, (0,) without softening
    cn: np.ndarray           # (P,) float64 normal / tangential dashpots of each pair (kg/s)
    cs: np.ndarray
    reff: np.ndarray         # (P,) float64 effective radius of each pair (m), (0,) without rolling
    f: np.ndarray            # (P, 4) float64 per-contact force on i (x, y), torques on i, j
    fs: np.ndarray           # (N, 6) float64 per row: its i-side sums of f[:, :3] (pairs), then of the bonds'
    pos_ref: np.ndarray      # (N, 2) float64 positions at the last rebuild
    near: np.ndarray         # (N,) bool near a wall
    maxd2: np.ndarray        # (C,) float64 reduction scratch, C = ceil(N / chunk)
    bad: np.ndarray          # (C,) int64


class PairTables(NamedTuple):
    nmat: int                # M materials
    kn: np.ndarray           # (M*M,) float64 entry a * M + b
    ks: np.ndarray
    mu: np.ndarray
    beta: np.ndarray
    mur: np.ndarray
    mu_res: np.ndarray       # residual friction of slip softening (= mu without it)


class BondArrays(NamedTuple):
    start: np.ndarray        # (N+1,) int64 CSR offsets by the first particle
    bj: np.ndarray           # (B,) int64
    rev_start: np.ndarray    # (N+1,) int64
    rev_k: np.ndarray        # (B,) int64
    d0: np.ndarray           # (B,) float64 rest distance
    xi: np.ndarray           # (B,) float64 bond shear displacement
    intact: np.ndarray       # (B,) bool
    kn: np.ndarray           # (M*M,) float64 bond tables
    ks: np.ndarray
    sn: np.ndarray
    ss: np.ndarray
    cn: np.ndarray           # (B_active,) float64 normal / shear dashpots of each bond the kernels see (kg/s)
    cs: np.ndarray
    f: np.ndarray            # (B, 4) float64 per-bond force on i (x, y), torques on i, j
    break_step: np.ndarray   # (B,) int64
    break_mode: np.ndarray   # (B,) int8
    break_x: np.ndarray      # (B,) float64
    break_y: np.ndarray


class WallArrays(NamedTuple):
    p0: np.ndarray           # (W, 2) float64 segment ends
    p1: np.ndarray
    vel: np.ndarray          # (W, 2) float64 prescribed velocities
    kn: np.ndarray           # (W*M,) float64 entry w * M + material
    ks: np.ndarray
    mu: np.ndarray
    beta: np.ndarray
    mur: np.ndarray
    xi: np.ndarray           # (N, W) float64 tangential history
    theta: np.ndarray        # (N, W) float64 rolling history, (0, W) without rolling


class StepParams(NamedTuple):
    parallel: bool
    rolling: bool
    has_bonds: bool
    has_walls: bool
    softening: bool          # slip-softening contact friction
    slip_c: float            # m, its slip scale (1.0 when off)
    gx: float                # m/s^2
    gy: float
    alpha: float             # Cundall local damping
    dt: float                # s
    vlim2: float             # (runaway speed)^2, m^2/s^2
    chunk: int               # particles per reduction chunk
    wall_speed: float        # m/s, fastest wall
    half_skin: float         # m


def step_params(*, parallel, rolling, has_bonds, has_walls, gravity, alpha, dt, max_speed, chunk,
                wall_speed, skin, softening=False, slip_c=1.0) -> StepParams:
    """``StepParams`` with every value coerced to the type the kernel was compiled for."""
    return StepParams(bool(parallel), bool(rolling), bool(has_bonds), bool(has_walls),
                      bool(softening), float(slip_c), float(gravity[0]), float(gravity[1]), float(alpha), float(dt),
                      float(max_speed) ** 2, int(chunk), float(wall_speed), 0.5 * float(skin))


# expected (dtype, shape) of every array field; shape entries are ints or the
# names of the sizes computed in check_groups
_F, _I, _I32, _I8, _B = (np.dtype(t) for t in (np.float64, np.int64, np.int32, np.int8, np.bool_))
_SPEC = {
    ParticleArrays: {"pos": (_F, ("N", 2)), "vel": (_F, ("N", 2)), "omega": (_F, ("N",)),
                     "radius": (_F, ("N",)), "mass": (_F, ("N",)), "inv_mass": (_F, ("N",)),
                     "inv_inertia": (_F, ("N",)), "material": (_I32, ("N",))},
    ContactArrays: {"start": (_I, ("N+1",)), "pj": (_I, ("P",)), "rev_start": (_I, ("N+1",)),
                    "rev_k": (_I, ("P",)), "xi": (_F, ("P",)), "theta": (_F, ("P_rolling",)),
                    "slip": (_F, ("P_soft",)), "cn": (_F, ("P",)), "cs": (_F, ("P",)),
                    "reff": (_F, ("P_rolling",)), "f": (_F, ("P", 4)), "fs": (_F, ("N", 6)),
                    "pos_ref": (_F, ("N", 2)), "near": (_B, ("N",)), "maxd2": (_F, ("C",)),
                    "bad": (_I, ("C",))},
    PairTables: {"kn": (_F, ("M*M",)), "ks": (_F, ("M*M",)), "mu": (_F, ("M*M",)),
                 "beta": (_F, ("M*M",)), "mur": (_F, ("M*M",)), "mu_res": (_F, ("M*M",))},
    BondArrays: {"start": (_I, ("N+1",)), "bj": (_I, ("B",)), "rev_start": (_I, ("N+1",)),
                 "rev_k": (_I, ("B_active",)), "d0": (_F, ("B",)), "xi": (_F, ("B",)), "intact": (_B, ("B",)),
                 "kn": (_F, ("M*M",)), "ks": (_F, ("M*M",)), "sn": (_F, ("M*M",)), "ss": (_F, ("M*M",)),
                 "cn": (_F, ("B_active",)), "cs": (_F, ("B_active",)), "f": (_F, ("B", 4)),
                 "break_step": (_I, ("B",)), "break_mode": (_I8, ("B",)), "break_x": (_F, ("B",)),
                 "break_y": (_F, ("B",))},
    WallArrays: {"p0": (_F, ("W", 2)), "p1": (_F, ("W", 2)), "vel": (_F, ("W", 2)),
                 "kn": (_F, ("W*M",)), "ks": (_F, ("W*M",)), "mu": (_F, ("W*M",)),
                 "beta": (_F, ("W*M",)), "mur": (_F, ("W*M",)), "xi": (_F, ("N", "W")),
                 "theta": (_F, ("N_rolling", "W"))},
}
_SCALARS = {"parallel": bool, "rolling": bool, "has_bonds": bool, "has_walls": bool, "softening": bool,
            "slip_c": float, "gx": float,
            "gy": float, "alpha": float, "dt": float, "vlim2": float, "chunk": int,
            "wall_speed": float, "half_skin": float}
GROUPS = (ParticleArrays, ContactArrays, PairTables, BondArrays, WallArrays, StepParams)


def _check_kind(name, group, cls):
    if type(group) is not cls:
        raise InputError(f"advance: argument {name} must be a {cls.__name__}, got {type(group).__name__}")


def _array_of(group, field):
    a = getattr(group, field)
    if not isinstance(a, np.ndarray):
        raise InputError(f"{type(group).__name__}.{field} must be a numpy array, got {type(a).__name__}")
    return a


def _check_array(group, field, dtype, shape, sizes):
    a = _array_of(group, field)
    want = tuple(s if isinstance(s, int) else sizes[s] for s in shape)
    if a.dtype != dtype or a.shape != want or not a.flags.c_contiguous:
        label = ", ".join(str(s) if isinstance(s, int) else f"{s}={sizes[s]}" for s in shape)
        label += "," if len(shape) == 1 else ""
        got = f"{a.dtype} {a.shape}{'' if a.flags.c_contiguous else ' (not C-contiguous)'}"
        raise InputError(f"{type(group).__name__}.{field} must be a C-contiguous {dtype.name} "
                         f"array of shape ({label}), got {got}")


def check_groups(particles, contacts, tables, bonds, walls, params) -> None:
    """Refuse (InputError) groups that are not what ``advance`` was compiled for
    or whose shapes disagree; see the module docstring."""
    for name, group, cls in zip(("particles", "contacts", "tables", "bonds", "walls", "params"),
                                (particles, contacts, tables, bonds, walls, params), GROUPS):
        _check_kind(name, group, cls)
    for f, typ in _SCALARS.items():
        v = getattr(params, f)
        if type(v) is not typ:
            raise InputError(f"StepParams.{f} must be a Python {typ.__name__} (build it with "
                             f"step_params()), got {type(v).__name__} {v!r}")
    if type(tables.nmat) is not int or tables.nmat < 1:
        raise InputError(f"PairTables.nmat must be a positive int, got {tables.nmat!r}")
    if type(params.chunk) is int and params.chunk < 1:
        raise InputError(f"StepParams.chunk must be >= 1, got {params.chunk}")
    for group, field in ((particles, "pos"), (contacts, "pj"), (bonds, "bj"), (walls, "p0")):
        if _array_of(group, field).ndim < 1:
            raise InputError(f"{type(group).__name__}.{field} must have at least one dimension")
    n = particles.pos.shape[0]
    p = contacts.pj.shape[0]
    m = tables.nmat
    w = walls.p0.shape[0]
    sizes = {"N": n, "N+1": n + 1, "P": p, "P_rolling": p if params.rolling else 0,
             "P_soft": p if params.softening else 0,
             "N_rolling": n if params.rolling else 0, "B": bonds.bj.shape[0], "W": w,
             "B_active": int(_array_of(bonds, "start")[-1]) if _array_of(bonds, "start").size else 0,
             "M*M": m * m, "W*M": w * m, "C": max(1, -(-n // params.chunk))}
    for cls, group in ((ParticleArrays, particles), (ContactArrays, contacts), (PairTables, tables),
                       (BondArrays, bonds), (WallArrays, walls)):
        for field, (dtype, shape) in _SPEC[cls].items():
            _check_array(group, field, dtype, shape, sizes)
    if params.softening and not params.slip_c > 0:
        raise InputError(f"StepParams.slip_c must be > 0 with softening, got {params.slip_c}")
    if params.has_walls != (w > 0):
        raise InputError(f"StepParams.has_walls is {params.has_walls} but there are {w} walls")
    if contacts.start[-1] != p:
        raise InputError(f"ContactArrays.start must end at the number of pairs {p}, got {contacts.start[-1]}")
    if not 0 <= bonds.start[-1] <= bonds.bj.shape[0]:
        raise InputError(f"BondArrays.start must end at most at the number of bonds {bonds.bj.shape[0]} "
                         f"(the bonds the kernels see), got {bonds.start[-1]}")


def unchanged(groups, previous) -> bool:
    """True when ``groups`` hold the very same arrays (by identity) and equal
    scalars as ``previous`` (a tuple already passed by ``check_groups``), so the
    check can be skipped: a few microseconds instead of a few hundred."""
    if previous is None or groups[-1] != previous[-1]:
        return False
    for g, h in zip(groups[:-1], previous[:-1]):
        if type(g) is not type(h):
            return False
        for x, y in zip(g, h):
            if x is not y and not (type(x) is int and type(y) is int and x == y):
                return False
    return True
