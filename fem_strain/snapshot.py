"""One particle configuration (a DEM snapshot) and pairing of two snapshots by id.

A :class:`Snapshot` holds, for N particles in 2D:

* ``positions`` ``(N, 2)`` float64, metres, C-contiguous;
* ``ids`` ``(N,)`` int64, unique (default ``arange(N)``);
* ``radius`` ``(N,)`` float64 metres, finite and > 0, or ``None``;
* ``attrs`` ``dict[str, (N,) ndarray]`` of numeric per-particle attributes
  (``type``, ``layer``, ``vx``...); names are Python identifiers so that they are
  valid column / point-data names in every file format;
* ``step`` (int or None), ``time`` (float seconds or None);
* ``box`` ``(2, 2)`` float64 ``[[xlo, xhi], [ylo, yhi]]`` or None;
* ``periodic`` ``(bool, bool)``: which of x, y are periodic axes of the box
  (default ``(False, False)``); ``tilt``: the xy tilt factor of a triclinic
  cell (LAMMPS convention: cell edges ``a = (xhi - xlo, 0)``, ``b = (tilt, yhi - ylo)``,
  default 0.0); ``plane``: ``"xy"``/``"xz"``/``"yz"`` when a reader projected 3D
  data on that plane on purpose, else None.

Periodic snapshots may carry LAMMPS image flags as the integer attributes ``ix``
and ``iy`` (unwrapped position ``x + ix a + iy b``); see :mod:`fem_strain.periodic`.

Every array is copied on construction (the caller's arrays are never shared) and
validated; bad input raises :class:`fem_strain.errors.InputError` naming what was
wrong and, where it makes sense, the first offending particle ids.
"""
from __future__ import annotations

import numbers
import operator

import numpy as np

from .errors import InputError

__all__ = ["Snapshot", "pair_snapshots"]

_SHOW = 5  # how many offending ids an error message lists


def _first(values, n=_SHOW) -> str:
    """Comma-separated first ``n`` items of ``values`` (with an ellipsis if more)."""
    values = np.asarray(values).ravel()
    text = ", ".join(str(v) for v in values[:n].tolist())
    return text + (", ..." if values.size > n else "")


def _as_float_array(value, name: str, copy: bool = True) -> np.ndarray:
    """Copy ``value`` into a new C-contiguous float64 array (``copy=False``: only if it is not
    one already); InputError if not numeric."""
    try:
        arr = np.array(value, dtype=np.float64, order="C", copy=True if copy else None)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: expected numbers, got {type(value).__name__} ({e})") from e
    return arr


def _finite_number(value, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: expected a number, got {value!r}") from e
    if not np.isfinite(v):
        raise InputError(f"{name}: expected a finite number, got {value!r}")
    return v


def _as_ids(ids, n: int, copy: bool = True) -> np.ndarray:
    """Validate and copy particle ids into ``(n,)`` int64."""
    if ids is None:
        return np.arange(n, dtype=np.int64)
    raw = np.asarray(ids)
    if raw.dtype == object:
        try:
            raw = np.asarray(raw.tolist())
        except (TypeError, ValueError) as e:
            raise InputError(f"ids: expected integers ({e})") from e
    if raw.shape != (n,):
        raise InputError(f"ids: expected shape ({n},) (one per particle), got {raw.shape}")
    kind = raw.dtype.kind
    if kind in "iu":
        if kind == "u" and raw.size and raw.max() > np.iinfo(np.int64).max:
            raise InputError("ids: values exceed the int64 range")
        return np.array(raw, dtype=np.int64, order="C", copy=True if copy else None)
    if kind == "f":
        with np.errstate(invalid="ignore"):
            ints = raw.astype(np.int64)
        if np.array_equal(ints, raw) and not (raw == 2.0**63).any():
            return ints  # fast path: one cast, one comparison (NaN/Inf never compare equal)
        finite = np.isfinite(raw)
        ok = finite.copy()
        ok[finite] = (raw[finite] == np.round(raw[finite])) & (np.abs(raw[finite]) < 2.0**63)
        if not ok.all():
            bad = np.flatnonzero(~ok)
            raise InputError(
                f"ids: {bad.size} non-integral or non-finite value(s), "
                f"at positions {_first(bad)} (values {_first(raw[bad])})"
            )
        return raw.astype(np.int64)
    raise InputError(f"ids: expected integers, got dtype {raw.dtype}")


def _check_unique(ids: np.ndarray) -> None:
    """InputError if ``ids`` holds duplicates (vectorised: sort and compare neighbours)."""
    if ids.size < 2:
        return
    if np.all(ids[1:] > ids[:-1]):  # already strictly increasing: the common case
        return
    lo, hi = int(ids.min()), int(ids.max())
    if hi - lo < 4 * ids.size:
        # dense ids in any order (a shuffled 1..N): mark them, O(N) instead of a sort
        seen = np.zeros(hi - lo + 1, dtype=bool)
        seen[ids - lo] = True
        if np.count_nonzero(seen) == ids.size:
            return
    s = np.sort(ids)
    dup = s[1:] == s[:-1]
    if dup.any():
        values = np.unique(s[1:][dup])
        raise InputError(f"ids: {values.size} duplicated id(s): {_first(values)}")


class Snapshot:
    """Particle positions (and optional ids, radii, attributes) at one instant.

    Parameters
    ----------
    positions : array_like, shape (N, 2)
        Particle centres in metres; converted to a C-contiguous float64 copy.
    ids : array_like of int, shape (N,), optional
        Unique particle identifiers (default ``arange(N)``). Integral floats are
        accepted; other floats are rejected.
    radius : array_like, shape (N,), optional
        Radii in metres, finite and > 0.
    attrs : dict[str, array_like (N,)], optional
        Numeric per-particle attributes. Names must be identifiers; they must not
        clash with ``id``/``ids``/``x``/``y``/``radius``/``positions``/``step``/``time``/``box``.
    step : int, optional
        Simulation step number.
    time : float, optional
        Simulation time in seconds.
    box : array_like, shape (2, 2), optional
        ``[[xlo, xhi], [ylo, yhi]]`` in metres, finite, with lo <= hi.
    periodic : (bool, bool), keyword-only
        Periodic x, y axes (default both False). A periodic axis needs a ``box``
        with hi > lo on it.
    tilt : float, keyword-only
        xy tilt factor of a triclinic cell (metres; default 0.0; needs a ``box``).
    plane : {"xy", "xz", "yz"} or None, keyword-only
        The plane 3D data were projected on (recorded by readers given ``plane=``).
    copy : bool, keyword-only
        True (default): the Snapshot holds copies of the arrays given. False: arrays
        that already are C-contiguous with the right dtype are kept as given (no
        copy; the caller hands them over and must not modify them), as the file
        readers do with the columns they have just parsed.

    N = 0 is allowed (strain methods refuse too few particles themselves).
    """

    __slots__ = ("positions", "ids", "radius", "attrs", "step", "time", "box", "periodic", "tilt", "plane")

    _RESERVED = frozenset({"id", "ids", "x", "y", "radius", "positions", "step", "time", "box"})
    PLANES = ("xy", "xz", "yz")

    def __init__(self, positions, ids=None, radius=None, attrs=None, step=None, time=None, box=None, *,
                 periodic=(False, False), tilt=0.0, plane=None, copy=True):
        pos = _as_float_array(positions, "positions", copy)
        if pos.ndim == 1 and pos.size == 0:
            pos = pos.reshape(0, 2)
        if pos.ndim != 2 or pos.shape[1] != 2:
            raise InputError(f"positions: expected shape (N, 2), got {pos.shape}")
        n = pos.shape[0]
        self.ids = _as_ids(ids, n, copy)
        _check_unique(self.ids)
        # whole-array test first: the per-row reduction (axis=1) is 20x slower and only names the culprits
        bad = None if np.isfinite(pos).all() else ~np.isfinite(pos).all(axis=1)
        if bad is not None:
            raise InputError(
                f"positions: {int(bad.sum())} particle(s) with NaN/Inf coordinates, ids {_first(self.ids[bad])}"
            )
        self.positions = pos

        if radius is not None:
            r = _as_float_array(radius, "radius", copy)
            if r.shape != (n,):
                raise InputError(f"radius: expected shape ({n},) (one per particle), got {r.shape}")
            bad = ~(np.isfinite(r) & (r > 0))
            if bad.any():
                raise InputError(
                    f"radius: {int(bad.sum())} value(s) not finite and > 0, ids {_first(self.ids[bad])} "
                    f"(values {_first(r[bad])})"
                )
            radius = r
        self.radius = radius

        self.attrs = {}
        if attrs is not None:
            if not hasattr(attrs, "items"):
                raise InputError(f"attrs: expected a dict of name -> (N,) array, got {type(attrs).__name__}")
            for name, value in attrs.items():
                self.attrs[name] = self._check_attr(name, value, n, copy)

        if step is not None:
            step = self._check_step(step)
        self.step = step
        if time is not None:
            time = _finite_number(time, "time")
        self.time = time

        if box is not None:
            b = _as_float_array(box, "box")
            if b.shape != (2, 2):
                raise InputError(f"box: expected shape (2, 2) [[xlo, xhi], [ylo, yhi]], got {b.shape}")
            if not np.isfinite(b).all() or (b[:, 0] > b[:, 1]).any():
                raise InputError(f"box: expected finite bounds with lo <= hi, got {b.tolist()}")
            box = b
        self.box = box
        self.periodic = self._check_periodic(periodic, box)
        self.tilt = self._check_tilt(tilt, box)
        if plane is not None and plane not in self.PLANES:
            raise InputError(f"plane: expected one of {', '.join(self.PLANES)} or None, got {plane!r}")
        self.plane = plane

    @staticmethod
    def _check_periodic(periodic, box) -> tuple:
        try:
            flags = tuple(periodic)
        except TypeError:
            flags = None
        if flags is None or len(flags) != 2 or not all(isinstance(f, (bool, np.bool_)) for f in flags):
            raise InputError(f"periodic: expected two booleans (x, y), got {periodic!r}")
        flags = (bool(flags[0]), bool(flags[1]))
        for axis, (name, flag) in enumerate(zip("xy", flags)):
            if not flag:
                continue
            if box is None:
                raise InputError(f"periodic: a periodic {name} axis needs the box (box=[[xlo, xhi], [ylo, yhi]])")
            if not box[axis, 1] > box[axis, 0]:
                raise InputError(f"periodic: a periodic {name} axis needs {name}hi > {name}lo, "
                                 f"got {box[axis].tolist()}")
        return flags

    @staticmethod
    def _check_tilt(tilt, box) -> float:
        if isinstance(tilt, (bool, np.bool_)):
            raise InputError(f"tilt: expected a number, got {tilt!r}")
        t = _finite_number(tilt, "tilt")
        if t != 0.0 and box is None:
            raise InputError("tilt: a tilted (triclinic) cell needs the box")
        return t

    def cell(self):
        """Origin ``(2,)`` and edge vectors ``a``, ``b`` ``(2,)`` of the (possibly tilted) box, or None."""
        if self.box is None:
            return None
        b = self.box
        return (b[:, 0].copy(), np.array([b[0, 1] - b[0, 0], 0.0]), np.array([self.tilt, b[1, 1] - b[1, 0]]))

    @classmethod
    def _check_attr(cls, name, value, n: int, copy: bool = True) -> np.ndarray:
        if not isinstance(name, str) or not name.isidentifier():
            raise InputError(f"attrs: attribute name {name!r} is not a valid identifier")
        if name in cls._RESERVED:
            raise InputError(f"attrs: attribute name {name!r} is reserved (use the Snapshot argument instead)")
        try:
            arr = np.array(value, order="C", copy=True if copy else None)
        except (TypeError, ValueError) as e:
            raise InputError(f"attrs[{name!r}]: expected a numeric array ({e})") from e
        if arr.dtype.kind not in "biuf":
            raise InputError(f"attrs[{name!r}]: expected a numeric array, got dtype {arr.dtype}")
        if arr.shape != (n,):
            raise InputError(f"attrs[{name!r}]: expected shape ({n},) (one per particle), got {arr.shape}")
        if not arr.dtype.isnative:  # e.g. big-endian arrays from legacy VTK files
            arr = arr.astype(arr.dtype.newbyteorder("="))
        if arr.dtype.kind == "f" and arr.dtype not in (np.float32, np.float64):
            arr = arr.astype(np.float64)  # float16 / longdouble: no file format stores them
        return arr

    @staticmethod
    def _check_step(step) -> int:
        if isinstance(step, (bool, np.bool_)):
            raise InputError(f"step: expected an integer, got {step!r}")
        try:
            return operator.index(step)
        except TypeError:
            pass
        if isinstance(step, numbers.Real) and float(step).is_integer():
            return int(step)
        raise InputError(f"step: expected an integer, got {step!r}")

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return self.positions.shape[0]

    @property
    def n_particles(self) -> int:
        """Number of particles N."""
        return self.positions.shape[0]

    def __repr__(self) -> str:
        extra = []
        if self.radius is not None:
            extra.append("radius")
        if self.attrs:
            extra.append("attrs=[" + ", ".join(self.attrs) + "]")
        if self.step is not None:
            extra.append(f"step={self.step}")
        if self.time is not None:
            extra.append(f"time={self.time:g}")
        if self.box is not None:
            extra.append("box")
        if any(self.periodic):
            extra.append("periodic=" + "".join(a for a, p in zip("xy", self.periodic) if p))
        if self.tilt:
            extra.append(f"tilt={self.tilt:g}")
        if self.plane is not None:
            extra.append(f"plane={self.plane}")
        return f"Snapshot(n={self.n_particles}" + "".join(", " + e for e in extra) + ")"

    def take(self, index) -> Snapshot:
        """New snapshot with the particles ``index`` selects (int array, boolean mask or slice).

        All per-particle arrays (positions, ids, radius, attrs) are subset/reordered
        together; ``step``, ``time``, ``box``, ``periodic``, ``tilt`` and ``plane`` are kept. Repeated indices would
        duplicate ids and raise InputError.
        """
        fresh = not isinstance(index, slice)  # fancy indexing copies: no second copy below
        if fresh:
            index = np.asarray(index)
            if index.dtype == bool:
                if index.shape != (self.n_particles,):
                    raise InputError(f"take: boolean mask of shape {index.shape}, expected ({self.n_particles},)")
            elif index.dtype.kind not in "iu" and index.size:
                raise InputError(f"take: expected integer indices or a boolean mask, got dtype {index.dtype}")
            else:
                index = index.astype(np.intp, copy=False)
                n = self.n_particles
                if index.size and (index.min() < -n or index.max() >= n):
                    raise InputError(f"take: index out of range for {n} particles")
        return Snapshot(
            self.positions[index],
            ids=self.ids[index],
            radius=None if self.radius is None else self.radius[index],
            attrs={k: v[index] for k, v in self.attrs.items()},
            step=self.step,
            time=self.time,
            box=self.box,
            periodic=self.periodic,
            tilt=self.tilt,
            plane=self.plane,
            copy=not fresh,
        )


def sorted_order(ids: np.ndarray):
    """Indices that sort the unique ``ids``, or None when they already increase (the identity).

    O(N) unless the ids are sparse: strictly increasing ids (``arange``, ids written in
    order) need one comparison pass, dense ids in any order (a shuffled 1..N) one
    scatter into their range; only sparse unordered ids are argsorted.
    """
    n = ids.size
    if n < 2 or np.all(ids[1:] > ids[:-1]):
        return None
    lo, hi = int(ids.min()), int(ids.max())
    if hi - lo < 4 * n:
        slot = np.full(hi - lo + 1, -1, dtype=np.intp)
        slot[ids - lo] = np.arange(n, dtype=np.intp)
        return slot[slot >= 0]  # unique ids: exactly n slots are filled, in ascending id order
    return np.argsort(ids)  # ids are unique, so stability is irrelevant


def pair_indices(reference: Snapshot, current: Snapshot, *, common_only: bool = False):
    """:func:`pair_snapshots` without materialising identity index arrays: ``(ids, ref_index,
    cur_index)`` where an index is None when it is the identity (``arange``), which saves
    the caller a gather of every per-particle array. Same checks and messages."""
    rid, cid = reference.ids, current.ids
    if rid is cid or (rid.shape == cid.shape and np.array_equal(rid, cid)):
        # Same particles in the same order: the usual case for consecutive dumps.
        order = sorted_order(rid)
        if order is None:
            return rid.copy(), None, None
        return rid[order], order, order.copy()
    ro = sorted_order(rid)
    co = sorted_order(cid)
    rs = rid if ro is None else rid[ro]
    cs = cid if co is None else cid[co]
    if rs.shape == cs.shape and np.array_equal(rs, cs):
        return rs, ro, co  # same particles, different order: no set intersection needed
    common, ri, ci = np.intersect1d(rs, cs, assume_unique=True, return_indices=True)
    if common.size != rs.size or common.size != cs.size:
        if not common_only:
            only_ref = np.setdiff1d(rs, common, assume_unique=True)
            only_cur = np.setdiff1d(cs, common, assume_unique=True)
            parts = []
            if only_ref.size:
                parts.append(f"{only_ref.size} id(s) only in the reference (e.g. {_first(only_ref)})")
            if only_cur.size:
                parts.append(f"{only_cur.size} id(s) only in the current snapshot (e.g. {_first(only_cur)})")
            raise InputError(
                "snapshots do not hold the same particles: " + "; ".join(parts)
                + f"; {common.size} id(s) are common. Pass common_only=True to analyse the common subset."
            )
        if common.size < 1:
            raise InputError(
                f"snapshots have no particle id in common (reference {rid.size}, current {cid.size} particles)"
            )
    return common, (ri if ro is None else ro[ri]), (ci if co is None else co[ci])


def pair_snapshots(reference: Snapshot, current: Snapshot, *, common_only: bool = False):
    """Match particles of two snapshots by id (any order in either).

    Returns
    -------
    ids : (M,) int64
        The paired ids, sorted ascending.
    ref_index, cur_index : (M,) intp
        ``reference.positions[ref_index]`` pairs with ``current.positions[cur_index]``
        (and both with ``ids``).

    Ids present in only one snapshot raise InputError (with both counts and the
    first few missing ids of each side) unless ``common_only=True``, which pairs
    the intersection (InputError if it is empty).
    """
    ids, ri, ci = pair_indices(reference, current, common_only=common_only)
    identity = None
    if ri is None or ci is None:
        identity = np.arange(ids.size, dtype=np.intp)
    return ids, (identity if ri is None else ri), (identity.copy() if ci is None else ci)


#: 3D data are refused when their out-of-plane coordinate ``z`` varies (in one
#: snapshot, or in its displacement between two) by more than this fraction of the
#: mean radius (or of the mean particle spacing without radii).
PLANAR_TOLERANCE = 0.1


def _planar_scale(snapshot: Snapshot) -> tuple[float, str]:
    if snapshot.radius is not None and snapshot.radius.size:
        return float(snapshot.radius.mean()), "mean radius"
    from .methods.lsq import mean_spacing

    if snapshot.n_particles < 2:
        return np.inf, "mean spacing"
    try:
        return float(mean_spacing(snapshot.positions)), "mean spacing"
    except InputError:
        return np.inf, "mean spacing"


_PLANE_HINT = ("pass plane='xy' (or 'xz', 'yz') to read_snapshot to project the positions on that plane on "
               "purpose (CLI: --plane; HTTP: the form field plane)")


def check_planar(snapshot: Snapshot, where: str = "snapshot") -> None:
    """InputError if ``snapshot`` is 3D: its ``z`` attribute spreads over more than
    :data:`PLANAR_TOLERANCE` of the mean radius (or spacing), unless ``plane`` was chosen."""
    if snapshot.plane is not None:
        return
    z = snapshot.attrs.get("z")
    if z is None or z.size < 2:
        return
    spread = float(np.ptp(z))
    scale, what = _planar_scale(snapshot)
    if spread > PLANAR_TOLERANCE * scale:
        raise InputError(
            f"{where}: the z coordinates spread over {spread:.6g} m, more than {PLANAR_TOLERANCE:g} of the {what} "
            f"({scale:.6g} m): this is 3D data, and flattening it silently gives wrong strain; {_PLANE_HINT}")


def check_planar_pair(reference: Snapshot, current: Snapshot, ref_index, cur_index) -> str | None:
    """Refuse a 3D pair: each snapshot as :func:`check_planar`, and the spread of the z
    displacements (max - min, so a rigid z shift passes) against the same tolerance.

    Returns the plane both snapshots were projected on (None if not projected);
    InputError if they were projected on different planes.
    """
    if reference.plane != current.plane:
        raise InputError(f"the reference was projected on plane {reference.plane!r} and the current snapshot on "
                         f"{current.plane!r}: read both with the same plane=")
    if reference.plane is not None:
        return reference.plane
    check_planar(reference, "reference")
    check_planar(current, "current")
    zr, zc = reference.attrs.get("z"), current.attrs.get("z")
    if zr is None or zc is None:
        return None
    # an index of None is the identity (see pair_indices)
    zr = zr if ref_index is None else zr[ref_index]
    zc = zc if cur_index is None else zc[cur_index]
    if zr.size < 2:
        return None
    dz = zc - zr
    dev = float(np.ptp(dz))
    scale, what = _planar_scale(reference)
    if dev > PLANAR_TOLERANCE * scale:
        raise InputError(
            f"the particles move out of the plane: their z displacements spread over {dev:.6g} m, "
            f"more than {PLANAR_TOLERANCE:g} of the reference {what} ({scale:.6g} m); {_PLANE_HINT}")
    return None
