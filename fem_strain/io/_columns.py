"""Column semantics shared by the readers: names -> roles, explicit mappings, 3D -> plane.

Readers parse numbers into named columns; this module decides what the columns
mean, the same way for every format:

* **aliases** (:data:`ALIASES`), matched case-insensitively on sanitised names
  (``Pos.X`` -> ``pos_x``): ``id/ID/Id``, ``x/X/pos_x/px/position_x``,
  ``radius/rad/r``, ``diameter/diam/d`` (-> radius / 2), ``vx/vel_x``... The
  first name of a role's list that is present wins; other candidates stay
  attributes.
* an explicit **mapping** ``columns={"x": "pos_x", "radius": "RAD"}`` (role ->
  column name in the file), applied first; unknown roles or absent columns are
  an InputError that lists what is valid / available.
* **planes**: positions are the in-plane pair of ``x y z`` for ``plane="xy"``
  (default), ``"xz"`` or ``"yz"``; the cell, periodic flags and tilt of a 3D box
  are projected on the plane; the out-of-plane coordinate is kept as the
  attribute ``z`` (plane xy, when it is not constant) or ``offplane`` (xz, yz)
  so that :func:`fem_strain.snapshot.check_planar` can refuse 3D data.

Kept separate from number parsing so that a faster parser can feed it.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError, ReadError
from ..snapshot import Snapshot
from ._text import AttrNames, column_values, sanitise

__all__ = ["ALIASES", "ROLES", "resolve_roles", "planar_snapshot", "check_columns_option"]

#: role -> accepted column names (sanitised, lower case), in priority order.
ALIASES = {
    "id": ("id", "ids", "particle_id", "particle_identifier", "pid"),
    "x": ("x", "pos_x", "px", "position_x"),
    "y": ("y", "pos_y", "py", "position_y"),
    "z": ("z", "pos_z", "pz", "position_z"),
    "radius": ("radius", "rad", "r"),
    "diameter": ("diameter", "diam", "d", "dia"),
    "vx": ("vx", "vel_x", "velocity_x", "v_x"),
    "vy": ("vy", "vel_y", "velocity_y", "v_y"),
    "vz": ("vz", "vel_z", "velocity_z", "v_z"),
    "type": ("type", "particle_type"),
    "layer": ("layer",),
}
#: roles a ``columns=`` mapping may name.
ROLES = tuple(ALIASES)

_PLANES = {"xy": (0, 1, 2), "xz": (0, 2, 1), "yz": (1, 2, 0)}


def check_columns_option(columns):
    """Validate a ``columns=`` mapping (dict role -> column name, or a ``"x=pos_x,y=pos_y"`` string)."""
    if columns is None:
        return None
    if isinstance(columns, str):
        out = {}
        for part in columns.split(","):
            part = part.strip()
            if not part:
                continue
            if "=" not in part:
                raise InputError(f"columns: expected 'role=column' pairs separated by commas "
                                 f"(e.g. x=pos_x,y=pos_y,radius=RAD), got {part!r}")
            k, v = (t.strip() for t in part.split("=", 1))
            out[k] = v
        columns = out
    if not hasattr(columns, "items"):
        raise InputError(f"columns: expected a dict of role -> column name, got {type(columns).__name__}")
    unknown = [k for k in columns if k not in ROLES]
    if unknown:
        raise InputError(f"columns: unknown role(s) {', '.join(map(repr, unknown))}; valid roles: {', '.join(ROLES)}")
    bad = [k for k, v in columns.items() if not isinstance(v, str) or not v.strip()]
    if bad:
        raise InputError(f"columns: the column name for {', '.join(map(repr, bad))} must be a non-empty string")
    if "radius" in columns and "diameter" in columns:
        raise InputError("columns: map either 'radius' or 'diameter', not both")
    return dict(columns)


def _key(name: str) -> str:
    return sanitise(name).lower()


def resolve_roles(names, columns=None, source="<stream>"):
    """Map roles to column names of the file.

    ``names``: the file's column names (raw). Returns ``{role: raw name}`` for the
    roles found; the explicit ``columns`` mapping wins over aliases. A mapping
    naming a column the file does not have is an InputError listing the columns.
    """
    columns = check_columns_option(columns) or {}
    by_key = {}
    for n in names:
        by_key.setdefault(_key(n), n)
    roles = {}
    taken = set()
    for role, col in columns.items():
        if col in names:
            raw = col
        elif _key(col) in by_key:
            raw = by_key[_key(col)]
        else:
            raise InputError(f"{source}: columns maps {role!r} to {col!r}, but the file has no such column; "
                             f"available columns: {', '.join(names)}")
        roles[role] = raw
        taken.add(raw)
    for role, aliases in ALIASES.items():
        if role in roles or (role == "diameter" and "radius" in roles) or (role == "radius" and "diameter" in roles):
            continue
        for alias in aliases:
            raw = by_key.get(alias)
            if raw is not None and raw not in taken:
                roles[role] = raw
                taken.add(raw)
                break
    if "radius" in roles and "diameter" in roles and "radius" not in columns and "diameter" not in columns:
        del roles["diameter"]  # both present: the radius column is the radius
    return roles


def _project_cell(cell3, periodic3, plane, source):
    """2D box, tilt and periodic flags of a 3D cell ``(o, a, b, c)`` on ``plane``."""
    i, j, _ = _PLANES[plane]
    o, a, b, c = (np.asarray(v, dtype=np.float64) for v in cell3)
    vecs = (a, b, c)
    # the two cell edges spanning the plane: edge i along axis i, edge j in the (i, j) plane
    e1, e2 = vecs[i], vecs[j]
    k = 3 - i - j
    # first edge along axis i, second edge in the (i, j) plane (its i component is the tilt)
    aligned = e1[j] == 0.0 and e1[k] == 0.0 and e2[k] == 0.0
    periodic = (bool(periodic3[i]), bool(periodic3[j]))
    if aligned:
        box = np.array([[o[i], o[i] + e1[i]], [o[j], o[j] + e2[j]]])
        tilt = float(e2[i])
    else:
        if any(periodic):
            raise ReadError(f"{source}: the periodic cell is not aligned with the {plane} axes (general triclinic "
                            "cell); periodic analysis needs a cell with its first edge along x (LAMMPS's restricted "
                            "triclinic form)")
        corners = np.array([o[[i, j]] + s * e1[[i, j]] + t * e2[[i, j]] for s in (0, 1) for t in (0, 1)])
        box = np.column_stack([corners.min(axis=0), corners.max(axis=0)])
        tilt = 0.0
    if (box[:, 0] > box[:, 1]).any():
        raise ReadError(f"{source}: box bounds have lo > hi: {box.tolist()}")
    return box, tilt, periodic


def planar_snapshot(coords, *, ids=None, radius=None, attrs=None, step=None, time=None, plane=None,
                    cell3=None, periodic3=(False, False, False), unwrapped=False, images=None,
                    source="<stream>", copy=True) -> Snapshot:
    """A Snapshot from 3D coordinate columns, projected on ``plane`` (None: ``"xy"``, unprojected).

    coords: ``(x, y, z)`` arrays, z may be None. cell3: 3D cell ``(origin, a, b, c)``
    or None; periodic3: periodic flags of x, y, z. unwrapped: the coordinates are
    unwrapped (``xu yu``), so periodic ones are wrapped into the cell and given
    image flags. images: ``{"ix", "iy", "iz"}`` image-flag columns of the file.
    copy: False hands the arrays to the Snapshot without copying (a reader's own columns).
    """
    if plane is not None and plane not in _PLANES:
        raise InputError(f"plane: expected one of {', '.join(_PLANES)} or None, got {plane!r}")
    i, j, k = _PLANES[plane or "xy"]
    if coords[i] is None or coords[j] is None:
        raise InputError(f"{source}: plane={plane!r} needs the {'xyz'[i]} and {'xyz'[j]} coordinates, "
                         "but the file has no such column")
    pos = np.column_stack([coords[i], coords[j]]) if len(coords[i]) else np.empty((0, 2))
    attrs = dict(attrs or {})
    box, tilt, periodic = None, 0.0, (False, False)
    if cell3 is not None:
        box, tilt, periodic = _project_cell(cell3, periodic3, plane or "xy", source)
    images = images or {}
    for name in ("ix", "iy", "iz"):
        attrs.pop(name, None)
    flags = [images.get("i" + "xyz"[i]), images.get("i" + "xyz"[j])]
    if unwrapped and any(periodic):
        from ..periodic import wrap_positions

        pos, fx, fy = wrap_positions(pos, box, tilt, periodic)
        flags = [fx if periodic[0] else None, fy if periodic[1] else None]
    for name, f in zip(("ix", "iy"), flags):
        if f is not None:
            attrs[name] = column_values("ix", np.asarray(f))
    if images.get("iz") is not None and plane in (None, "xy"):
        attrs["iz"] = column_values("iz", np.asarray(images["iz"]))
    out_of_plane = coords[k]
    if out_of_plane is not None:
        name = "z" if (plane or "xy") == "xy" else "offplane"
        if plane is not None or (len(out_of_plane) and np.ptp(out_of_plane) > 0):
            attrs[name] = np.asarray(out_of_plane, dtype=np.float64)
    return Snapshot(pos, ids=ids, radius=radius, attrs=attrs, step=step, time=time, box=box,
                    periodic=periodic, tilt=tilt, plane=plane, copy=copy)


def header_roles(names, columns, plane, lr, header_line):
    """:func:`resolve_roles` for a text table, with errors naming the header's line."""
    try:
        roles = resolve_roles(names, columns, lr.source)
    except InputError as e:
        raise lr.error(str(e).removeprefix(lr.source + ": "), header_line) from None
    need = ("x", "y") if plane in (None, "xy") else tuple(plane)
    missing = [a for a in need if a not in roles]
    if missing:
        accepted = "; ".join(f"{a}: {'/'.join(ALIASES[a])}" for a in missing)
        hint = "" if columns else " or name them with columns= (e.g. columns={'x': 'pos_x', 'y': 'pos_y'})"
        raise lr.error(f"header row must name columns {' and '.join(map(repr, need))} "
                       f"(accepted names, any case: {accepted}){hint}; columns are: {', '.join(names)}",
                       header_line)
    return roles


def table_snapshot(cols: dict, *, columns=None, plane=None, meta=None, source="<stream>", check_ids=None,
                   roles=None):
    """Snapshot from a parsed table ``{raw name: (N,) float64}`` (CSV, whitespace tables, XYZ).

    Roles from :func:`resolve_roles`; ``diameter`` becomes radius / 2; every other
    column becomes an attribute (``vx`` etc. under their role names). ``meta``:
    step, time, box, periodic, tilt (2D, e.g. from our CSV comment) or ``cell3``
    and ``periodic3`` (3D, e.g. from an XYZ ``Lattice``).
    """
    names = list(cols)
    if roles is None:
        roles = resolve_roles(names, columns, source)
    for need in ("x", "y") if plane in (None, "xy") else tuple(plane):
        if need not in roles:
            hint = ("; name them with columns= (e.g. columns={'x': 'pos_x', 'y': 'pos_y'})"
                    if columns is None else "")
            raise InputError(f"{source}: no {need!r} column (accepted names: {', '.join(ALIASES[need])}, any case); "
                             f"columns are: {', '.join(names)}{hint}")
    meta = dict(meta or {})
    ids = cols[roles["id"]] if "id" in roles else None
    if check_ids is not None:
        ids = check_ids(ids)
    if "radius" in roles:
        radius = cols[roles["radius"]]
    elif "diameter" in roles:
        radius = cols[roles["diameter"]] / 2.0
    else:
        radius = None
    attrs, name_of = {}, AttrNames()
    for role in ("vx", "vy", "vz", "type", "layer"):
        if role in roles:
            attrs[name_of(role)] = column_values(role, cols[roles[role]])
    used = {roles[r] for r in roles}
    images = {}
    for n in names:
        if n in used:
            continue
        key = _key(n)
        if key in ("ix", "iy", "iz"):
            images[key] = column_values(key, cols[n])
            continue
        attrs[name_of(n)] = column_values(key, cols[n])
    coords = tuple(cols[roles[a]] if a in roles else None for a in ("x", "y", "z"))
    if "cell3" in meta or plane is not None or coords[2] is not None:
        cell3 = meta.pop("cell3", None)
        periodic3 = meta.pop("periodic3", (False, False, False))
        box2 = meta.pop("box", None)
        periodic2 = meta.pop("periodic", (False, False))
        tilt2 = meta.pop("tilt", 0.0)
        if cell3 is None and box2 is not None and plane in (None, "xy"):
            b = np.asarray(box2, dtype=np.float64)
            cell3 = (np.array([b[0, 0], b[1, 0], 0.0]), np.array([b[0, 1] - b[0, 0], 0, 0]),
                     np.array([tilt2, b[1, 1] - b[1, 0], 0]), np.array([0.0, 0.0, 1.0]))
            periodic3 = (periodic2[0], periodic2[1], False)
        return planar_snapshot(coords, ids=ids, radius=radius, attrs=attrs, plane=plane, cell3=cell3,
                               periodic3=periodic3, images=images, source=source, **meta)
    for key in ("ix", "iy"):
        if key in images:
            attrs[key] = images[key]
    if "iz" in images:
        attrs["iz"] = images["iz"]
    meta.pop("cell3", None)
    meta.pop("periodic3", None)
    return Snapshot(np.column_stack([coords[0], coords[1]]) if len(coords[0]) else np.empty((0, 2)),
                    ids=ids, radius=radius, attrs=attrs, **meta)


def project_snapshot(snapshot: Snapshot, plane: str, source="<stream>") -> Snapshot:
    """Project a snapshot holding its z as the attribute ``z`` on ``plane`` (formats without a 3D box)."""
    z = snapshot.attrs.get("z")
    if plane == "xy":
        coords = (snapshot.positions[:, 0], snapshot.positions[:, 1], z)
        cell3 = None
        if snapshot.box is not None:
            b = snapshot.box
            cell3 = (np.array([b[0, 0], b[1, 0], 0.0]), np.array([b[0, 1] - b[0, 0], 0.0, 0.0]),
                     np.array([snapshot.tilt, b[1, 1] - b[1, 0], 0.0]), np.array([0.0, 0.0, 1.0]))
    else:
        if z is None:
            raise InputError(f"{source}: plane={plane!r} needs z coordinates, but the file has none")
        coords = (snapshot.positions[:, 0], snapshot.positions[:, 1], z)
        cell3 = None
    attrs = {k: v for k, v in snapshot.attrs.items() if k != "z"}
    images = {k: attrs.pop(k) for k in ("ix", "iy") if k in attrs}
    return planar_snapshot(coords, ids=snapshot.ids, radius=snapshot.radius, attrs=attrs, step=snapshot.step,
                           time=snapshot.time, plane=plane, cell3=cell3,
                           periodic3=(snapshot.periodic[0], snapshot.periodic[1], False), images=images,
                           source=source)
