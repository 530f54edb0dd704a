"""Files of a ``dem run`` output folder, every one written atomically.

* ``reference.dump`` / ``snapshot_NNNN.dump``: LAMMPS text dumps written by
  ``fem_strain.io.write_snapshot`` (columns ``id type x y z radius`` then the
  attributes ``vx vy omega layer``), readable by ``fem_strain.read_snapshot``,
  OVITO and ParaView;
* ``metrics.json``: a list with one record per snapshot (rewritten whole at
  each snapshot);
* ``broken_bonds.csv``: ``step,x,y,id_i,id_j,mode`` (rewritten whole);
* ``config.toml``: the exact configuration, written by :func:`dumps_toml`.

A killed run leaves either the previous complete file or the new complete
file, never a truncated one (temporary file in the folder, then rename).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from fem_strain import atomic_open

__all__ = ["dumps_toml", "write_toml", "write_json", "write_snapshot_file",
           "write_broken_bonds", "snapshot_name", "DUMP_ATTRS"]

#: per-particle columns after ``id type x y z radius`` in every dump
DUMP_ATTRS = ("vx", "vy", "omega", "layer")


# --------------------------------------------------------------------------- TOML
def _toml_key(k: str) -> str:
    k = str(k)
    if k and all(c.isalnum() or c in "_-" for c in k):
        return k
    return json.dumps(k)


def _toml_value(v, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest repr round-trips exactly through tomllib
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON string escapes are valid TOML basic strings
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x, where) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML at {where}")


def dumps_toml(data: dict, header: str = "") -> str:
    """TOML text for nested dicts of numbers, strings, booleans and lists of them.

    Scalars of a table come before its sub-tables (TOML requires it); floats
    are written with ``repr`` so ``tomllib.loads(dumps_toml(d)) == d``.
    """
    lines = [f"# {h}" if h else "#" for h in header.splitlines()] if header else []

    def table(d: dict, path: list[str]):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        if path and (scalars or not subs):
            lines.append("")
            lines.append("[" + ".".join(_toml_key(p) for p in path) + "]")
        for k, v in scalars.items():
            lines.append(f"{_toml_key(k)} = {_toml_value(v, '.'.join(path + [str(k)]))}")
        for k, v in subs.items():
            table(v, path + [str(k)])

    table(data, [])
    return "\n".join(lines).lstrip("\n") + "\n"


def write_toml(path, data: dict, header: str = "") -> None:
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(dumps_toml(data, header))


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o):
    """NaN/inf are not JSON: write them as null."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (float, np.floating)) and not math.isfinite(float(o)):
        return None
    return o


def write_json(path, data) -> None:
    with atomic_open(path, "w", encoding="utf-8") as fh:
        json.dump(_clean(data), fh, indent=1, default=_json_default, allow_nan=False)
        fh.write("\n")


# --------------------------------------------------------------------------- dumps
def snapshot_name(index: int) -> str:
    return f"snapshot_{index:04d}.dump"


def state_snapshot(ids, pos, radius, vel, omega, material, layer, step: int, time: float, box=None):
    """The particle state as a ``fem_strain.Snapshot``, rows sorted by id: the one conversion, used for the
    dumps and for the in-memory strain of a run.

    ids (N,) int; pos, vel (N, 2) m, m/s; radius (N,) m; omega (N,) rad/s;
    material (N,) -> ``type`` = material + 1 (LAMMPS types start at 1);
    layer (N,) int; box ((2, 2)) ``[[xlo, xhi], [ylo, yhi]]`` m or None.
    """
    from fem_strain import Snapshot

    order = np.argsort(ids, kind="stable")
    vel = np.asarray(vel)[order]
    attrs = {"type": np.asarray(material)[order].astype(np.int64) + 1,
             "vx": vel[:, 0].copy(), "vy": vel[:, 1].copy(),
             "omega": np.asarray(omega)[order], "layer": np.asarray(layer)[order].astype(np.int64)}
    return Snapshot(np.asarray(pos)[order], ids=np.asarray(ids)[order],
                    radius=np.asarray(radius)[order], attrs=attrs, step=int(step), time=float(time),
                    box=None if box is None else np.asarray(box, dtype=np.float64))


def write_snapshot_file(path, ids, pos, radius, vel, omega, material, layer,
                        step: int, time: float, box) -> None:
    """One LAMMPS text dump of :func:`state_snapshot` (atomic; ``write_snapshot`` of fem_strain writes it).
    Rows are written sorted by id so dumps of one run line up row by row."""
    from fem_strain import write_snapshot

    snap = state_snapshot(ids, pos, radius, vel, omega, material, layer, step, time, box)
    # write_snapshot writes atomically (temporary file in the folder, then rename)
    write_snapshot(snap, Path(path), format="lammps-dump")


def write_broken_bonds(path, records) -> None:
    """``broken_bonds.csv`` with header ``step,x,y,id_i,id_j,mode``.

    records: dict of equal-length arrays with those keys (mode: str or int).
    """
    with atomic_open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write("step,x,y,id_i,id_j,mode\n")
        n = len(records["step"]) if records else 0
        if n:
            st = np.asarray(records["step"], dtype=np.int64)
            x = np.asarray(records["x"], dtype=np.float64)
            y = np.asarray(records["y"], dtype=np.float64)
            i = np.asarray(records["id_i"], dtype=np.int64)
            j = np.asarray(records["id_j"], dtype=np.int64)
            mode = np.asarray(records["mode"]).astype(str)
            fh.writelines(f"{a},{b!r},{c!r},{d},{e},{m}\n" for a, b, c, d, e, m in
                          zip(st.tolist(), x.tolist(), y.tolist(), i.tolist(), j.tolist(), mode.tolist()))
