"""StrainResult: per-particle (and per-element / per-grid-node) strain fields and their writers.

Arrays are in the order of :attr:`StrainResult.ids` (ascending particle id).
Scalars are ``(N,)``, tensors ``(N, 2, 2)``. Particles flagged invalid
(see :attr:`StrainResult.flags`) carry NaN, never a made-up zero.

Writers (:meth:`to_vtu`, :meth:`to_npz`, :meth:`to_csv`) all go through
:meth:`StrainResult.point_arrays` / :meth:`cell_arrays`, so every output holds
the same content; every write is atomic.

``displacement`` is always ``x - X`` (current minus reference position) in
every output. The particle attributes of the snapshots (``type``, ``layer``,
``vx``...) travel with the result (:attr:`StrainResult.attrs`, see
:func:`paired_attributes`) and are written as point data / columns / arrays.
"""
from __future__ import annotations

import io
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ._atomic import atomic_open, atomic_path
from .errors import InputError
from .measures import evaluate, field_info, is_h_field, public_fields

#: the positions a VTU file or a map is drawn on: deformed (the default) or reference
CONFIGURATIONS = ("current", "reference")
#: the result writers (StrainResult.write / to_bytes, the CLI's --out, the service's output=): format -> media type
RESULT_FORMATS = {"vtu": "application/x-vtu+xml", "npz": "application/x-npz", "csv": "text/csv"}


def check_configuration(configuration) -> str:
    """``configuration`` if it is one of :data:`CONFIGURATIONS`, else InputError."""
    if configuration not in CONFIGURATIONS:
        raise InputError(f"configuration must be 'current' or 'reference', got {configuration!r}")
    return configuration

__all__ = ["StrainResult", "TriMesh", "LazyFields", "paired_attributes", "check_element_fields", "ATTRIBUTE_PREFIX"]

#: Prefix given to a snapshot attribute whose name is already an output name (``J``, ``valid``, ``X``...).
ATTRIBUTE_PREFIX = "attr_"
#: Prefix of the reference snapshot's value of an attribute that differs in the current snapshot.
REFERENCE_PREFIX = "reference_"

# names the writers produce themselves; an attribute may not shadow them (see _output_name)
_BASE_NAMES = frozenset({
    "id", "ids", "X", "Y", "x", "y", "radius", "displacement", "displacement_x", "displacement_y",
    "warp_to_reference", "valid", "method", "triangles", "reference_positions", "current_positions",
})
_BASE_PREFIXES = ("flag_", "element_", "grid_")


def _reserved_output_names() -> frozenset:
    """Every name a writer may use for its own arrays: base names, all fields and tensor components."""
    names = set(_BASE_NAMES)
    for name in public_fields():
        f = field_info(name)
        names.add(name)
        if f.kind == "tensor":
            names.update(f"{name}_{i}{j}" for i in (1, 2) for j in (1, 2))
    return frozenset(names)


def _output_name(name: str, taken) -> str:
    """``name``, or ``attr_<name>`` (repeated until free) when a writer already uses it."""
    out = name
    while out in taken or out.startswith(_BASE_PREFIXES):
        out = ATTRIBUTE_PREFIX + out
    return out


def paired_attributes(reference, ref_index, current, cur_index):
    """Per-particle attributes of a paired snapshot couple, in the result's (ascending id) order.

    ``ref_index``, ``cur_index``: the pairing (:func:`~fem_strain.snapshot.pair_indices`; None
    is the identity, which saves a gather of every attribute).

    Rules (the same for every output):

    * an attribute of the **current** snapshot is written under its own name with the
      current values (velocities, types at the current instant);
    * an attribute only the **reference** snapshot has (e.g. ``layer`` assigned at the
      start of a run) is written under its own name with the reference values;
    * an attribute both have but whose values differ is written twice: the current
      values under its name and the reference values as ``reference_<name>``;
    * the reference ``radius`` (the one the mesh filter uses) is written as ``radius``;
    * a name that is already an output name (a field such as ``J`` or ``E11``, a
      tensor component such as ``F_12``, ``X``, ``valid``, ``flag_*``...) is written
      as ``attr_<name>``, so an attribute never shadows or replaces a computed value.

    Returns ``(attrs, sources)``: ``{output name: (M,) array}`` and
    ``{output name: "current" | "reference"}``.
    """
    attrs: dict[str, np.ndarray] = {}
    sources: dict[str, str] = {}
    taken = set(_reserved_output_names())

    def put(name, values, source, own):
        out = _output_name(name, taken)
        taken.add(out)
        arr = np.ascontiguousarray(values)
        if arr.dtype == bool:
            arr = arr.astype(np.int8)
        elif not own and arr is values:
            arr = arr.copy()  # the identity pairing: never hand out the snapshot's own array
        attrs[out] = arr
        sources[out] = source

    def paired(values, index):
        return values if index is None else values[index]

    ref_attrs = getattr(reference, "attrs", None) or {}
    cur_attrs = getattr(current, "attrs", None) or {}
    cur_paired = {}
    for name, values in cur_attrs.items():
        cur_paired[name] = paired(values, cur_index)  # gathered once: written, and compared below
        put(name, cur_paired[name], "current", own=cur_index is not None)
    for name, values in ref_attrs.items():
        ref_values = paired(values, ref_index)
        if name not in cur_attrs:
            put(name, ref_values, "reference", own=ref_index is not None)
        elif not np.array_equal(ref_values, cur_paired[name], equal_nan=ref_values.dtype.kind == "f"):
            put(REFERENCE_PREFIX + name, ref_values, "reference", own=ref_index is not None)
    return attrs, sources


@dataclass(frozen=True)
class TriMesh:
    """The filtered reference triangulation: ``points`` (N, 2) reference positions,
    ``triangles`` (M, 3) indices into the result's particle order (CCW): int32 from the FEM
    path while the indices fit (below 2**31; int64 beyond), as issue 14 asks ("int32
    indices where N allows"); other producers may give int64."""

    points: np.ndarray
    triangles: np.ndarray

    def to_skfem(self):
        """The same mesh as a ``skfem.MeshTri`` (only the particles that are vertices are unaffected)."""
        from skfem import MeshTri

        return MeshTri(np.ascontiguousarray(self.points.T), np.ascontiguousarray(self.triangles.T, dtype=np.int64))


class LazyFields(Mapping):
    """Fields evaluated from a displacement gradient on first access, then cached.

    Used for per-element FEM values: nobody pays for element measures unless
    they read them (or write a VTU with cell data).
    """

    def __init__(self, H, names: tuple[str, ...], extra: dict | None = None, invalid=None):
        self._H = H  # (M, 2, 2), or a callable returning it (evaluated on first use: fem's element gradients)
        self._names = tuple(names)
        self._extra = dict(extra or {})
        self._cache: dict[str, np.ndarray] = {}
        self._invalid = invalid

    def __getitem__(self, name):
        if name not in self._cache:
            if name in self._extra:
                self._cache[name] = self._extra[name]
            elif is_h_field(name):
                if callable(self._H):
                    self._H = self._H()
                val = evaluate(self._H, (name,))[name]
                if self._invalid is not None and self._invalid.any():
                    val = val.copy()
                    val[self._invalid] = np.nan
                self._cache[name] = val
            else:
                raise KeyError(name)
        return self._cache[name]

    def __contains__(self, name):
        # without evaluating (Mapping's default would compute the field to find out)
        return name in self._cache or name in self._extra or is_h_field(name)

    def __iter__(self):
        return iter(self._names + tuple(k for k in self._extra if k not in self._names))

    def __len__(self):
        return len(tuple(iter(self)))


#: methods whose results carry triangles, hence per-element values (``StrainResult.element``)
ELEMENT_METHODS = ("fem",)


def check_element_fields(element, output: str | None = None, method: str | None = None):
    """The writers' ``element=`` normalised: ``True`` (the per-particle fields), ``()`` (none:
    ``False``/``None``/empty) or a tuple of names of fields of ``H`` (``"E12,J"`` or a
    sequence; also ``area``). InputError for anything else, for any element fields asked of
    ``output="csv"`` (one row per particle: it has no per-element data), and of a ``method``
    without triangles (not in :data:`ELEMENT_METHODS`): checkable before anything is read (an
    unknown ``method`` is left to the method registry's own error)."""
    element = _element_fields(element)
    if element != () and output == "csv":
        raise InputError("element_fields: a csv output holds one row per particle and no per-element data; "
                         "use npz or vtu")
    if element != () and method not in (None, *ELEMENT_METHODS) and method in _method_names():
        raise InputError(f"element_fields: method {method!r} gives no per-triangle values (the "
                         f"{' and '.join(ELEMENT_METHODS)} method's triangles have them); leave element_fields out")
    return element


def _method_names():
    from .methods import method_names

    return method_names()


def _element_fields(element):
    if element is True:
        return True
    if element is None or element is False:
        return ()
    if isinstance(element, str):
        names = tuple(n.strip() for n in element.split(",") if n.strip())
    else:
        try:
            names = tuple(element)
        except TypeError:
            raise InputError(f"element fields must be True, False or field names, got {element!r}") from None
    bad = [n for n in names if not (isinstance(n, str) and (is_h_field(n) or n == "area"))]
    if bad:
        raise InputError(f"element fields must be fields of the displacement gradient (e.g. E12, J, F) or "
                         f"'area', got {', '.join(map(repr, bad))}")
    return tuple(dict.fromkeys(names))


def _tensor_components(name, arr):
    """(N, 2, 2) -> {name_11, name_12, name_21, name_22}."""
    return {f"{name}_{i + 1}{j + 1}": arr[:, i, j] for i in range(2) for j in range(2)}


class StrainResult(Mapping):
    """Strain fields of one reference/current pair.

    Attributes
    ----------
    ids : (N,) int64, ascending.
    method : str; options : dict (complete, with defaults).
    fields : tuple of the per-particle field names present.
    flags : {name: (N,) bool}: ``no_element``, ``inverted``, ``too_few_neighbours``,
        ``collinear``, ``outside_grid``, ... depending on the method.
    valid : (N,) bool, no invalidating flag set.
    reference_positions, current_positions : (N, 2) float64.
    displacement : (N, 2) float64, ``current_positions - reference_positions`` (x - X).
    attrs : {name: (N,)} particle attributes carried from the snapshots (see
        :func:`paired_attributes` for the naming rules); attr_sources : {name: "current"|"reference"}.
    radius : (N,) reference radii or None.
    invalid_flags : names of the flags whose particles carry NaN (the others, e.g.
        ``inverted``, keep their values); see :meth:`flag_counts`.
    element : per-triangle fields (FEM), lazily evaluated; ``mesh`` : :class:`TriMesh`.
    grid : dict of FD grid arrays (FD only).
    timings : {stage: seconds}; warnings : list of str.
    """

    def __init__(
        self,
        *,
        ids,
        method,
        options,
        values: dict[str, np.ndarray],
        flags: dict[str, np.ndarray],
        valid: np.ndarray,
        reference_positions,
        current_positions,
        element: LazyFields | None = None,
        element_flags: dict | None = None,
        mesh: TriMesh | None = None,
        grid: dict | None = None,
        timings: dict | None = None,
        warnings: list | None = None,
        info: dict | None = None,
        attrs: dict | None = None,
        attr_sources: dict | None = None,
        radius=None,
        invalid_flags=None,
    ):
        self.ids = ids
        self.method = method
        self.options = dict(options)
        self._values = dict(values)
        self.fields = tuple(values)
        self.flags = dict(flags)
        self.valid = valid
        self.reference_positions = reference_positions
        self.current_positions = current_positions
        self.element = element
        self.element_flags = dict(element_flags or {})
        self.mesh = mesh
        self.grid = grid
        self.timings = dict(timings or {})
        self.warnings = list(warnings or [])
        self.info = dict(info or {})
        self.attrs = dict(attrs or {})
        self.attr_sources = dict(attr_sources or {name: "current" for name in self.attrs})
        self.radius = radius
        if invalid_flags is None:
            # not told: a flag invalidates when none of its particles kept a value
            invalid_flags = tuple(k for k, f in self.flags.items() if f.any() and not (f & valid).any())
        self.invalid_flags = tuple(invalid_flags)

    # Mapping protocol over the per-particle fields
    def __getitem__(self, name):
        try:
            return self._values[name]
        except KeyError:
            raise KeyError(f"field {name!r} was not computed; present: {', '.join(self.fields)}") from None

    def __iter__(self):
        return iter(self.fields)

    def __len__(self):
        return len(self.fields)

    @property
    def n_particles(self) -> int:
        return int(self.ids.shape[0])

    @property
    def displacement(self) -> np.ndarray:
        """(N, 2) displacement ``x - X`` (current minus reference position), metres."""
        return self.current_positions - self.reference_positions

    def flag_counts(self) -> dict:
        """Consistent particle counts: ``{"n", "valid", "flagged", "without_value", "by_flag", "kept_flags"}``.

        valid: particles with values (no invalidating flag); flagged: particles with any
        flag; without_value: flagged particles whose fields are NaN; by_flag: {flag: count};
        kept_flags: the flags whose particles keep their values (e.g. ``inverted``).
        """
        any_flag = np.zeros(self.n_particles, dtype=bool)
        for f in self.flags.values():
            any_flag |= f
        return {
            "n": self.n_particles,
            "valid": int(self.valid.sum()),
            "flagged": int(any_flag.sum()),
            "without_value": int((~self.valid).sum()),
            "by_flag": {k: int(f.sum()) for k, f in self.flags.items()},
            "kept_flags": tuple(k for k in self.flags if k not in self.invalid_flags),
        }

    def __repr__(self):
        bad = int((~self.valid).sum())
        return (
            f"StrainResult(method={self.method!r}, n_particles={self.n_particles}, "
            f"fields={list(self.fields)}, invalid={bad})"
        )

    # ---- flat views shared by all writers -------------------------------------------
    def point_arrays(self, tensors: str = "components") -> dict[str, np.ndarray]:
        """Flat per-particle arrays: ``id``, positions, displacement, radius, attributes, fields, flags.

        ``displacement_x``, ``displacement_y`` are ``x - X`` and ``y - Y``; attributes
        follow under the names of :func:`paired_attributes`.
        tensors: ``"components"`` splits (N,2,2) into ``name_11``... columns;
        ``"full"`` keeps them as (N, 2, 2).
        """
        out: dict[str, np.ndarray] = {"id": self.ids}
        out["X"] = self.reference_positions[:, 0]
        out["Y"] = self.reference_positions[:, 1]
        out["x"] = self.current_positions[:, 0]
        out["y"] = self.current_positions[:, 1]
        disp = self.displacement
        out["displacement_x"] = disp[:, 0]
        out["displacement_y"] = disp[:, 1]
        if self.radius is not None:
            out["radius"] = self.radius
        out.update(self.attrs)
        for name in self.fields:
            arr = self._values[name]
            if arr.ndim == 3 and tensors == "components":
                out.update(_tensor_components(name, arr))
            else:
                out[name] = arr
        for name, f in self.flags.items():
            out[f"flag_{name}"] = f.astype(np.int8)
        out["valid"] = self.valid.astype(np.int8)
        return out

    def element_names(self, element=True) -> tuple:
        """The per-triangle fields a writer includes (see :meth:`cell_arrays`).

        element: ``True`` the per-particle fields that have element values (the
        default of :meth:`to_vtu` / :meth:`to_npz`), ``False``/``None`` none at all,
        or field names (a string ``"E12,J"`` or a sequence) of any field of ``H``
        (see :func:`check_element_fields`).
        """
        element = check_element_fields(element)
        if self.element is None or element == ():
            return ()
        if element is True:
            return tuple(name for name in self.fields if name in self.element)
        return element

    def cell_arrays(self, element=True) -> dict[str, np.ndarray]:
        """Per-triangle arrays (FEM): the same field names as the particles, and the
        element flags. ``element`` selects the fields (:meth:`element_names`); with
        ``element=False`` nothing is evaluated and the result is empty."""
        names = self.element_names(element)
        if self.element is None or check_element_fields(element) == ():
            return {}
        out = {name: self.element[name] for name in names}
        for name, f in self.element_flags.items():
            out[f"flag_{name}"] = f.astype(np.int8)
        return out

    def summary(self) -> dict[str, dict[str, float]]:
        """min / max / mean / median / std of each scalar field over valid particles."""
        out = {}
        for name in self.fields:
            arr = self._values[name]
            if arr.ndim != 1:
                continue
            v = arr[self.valid & np.isfinite(arr)]
            if v.size == 0:
                out[name] = {"count": 0}
                continue
            out[name] = {
                "count": int(v.size),
                "min": float(v.min()),
                "max": float(v.max()),
                "mean": float(v.mean()),
                "median": float(np.median(v)),
                "std": float(v.std()),
            }
        return out

    # ---- writers --------------------------------------------------------------------
    def to_vtu(self, path, *, configuration: str = "current", element=True):
        """Write a VTU (ParaView, VTK, meshio): particles as points, triangles as cells.

        configuration: ``"current"`` (deformed, the default, as in the paper's
        maps) or ``"reference"`` positions for the points; both are also written as
        point data (``X``, ``Y``, ``x``, ``y``). The vector ``displacement`` is always
        ``x - X`` (glyphs point the way the material moved). For ParaView's *Warp By
        Vector*: on a reference-configuration file, warp by ``displacement`` to reach
        the deformed state; a current-configuration file also holds
        ``warp_to_reference`` (``X - x``) to warp back. Particle attributes (``type``,
        ``layer``...) are point data. Tensors are written as 9-component (3x3) arrays,
        which ParaView recognises as tensors, plus their components.
        ``element``: the per-triangle cell data (:meth:`element_names`; ``False``
        writes the triangles without cell data and evaluates no element field).
        ``path``: a file name (written atomically) or an open text or binary stream. Binary,
        zlib-compressed arrays (:mod:`fem_strain.io._vtu_writer`).
        """
        from .io._vtu_writer import write_unstructured_grid

        check_configuration(configuration)
        base = self.current_positions if configuration == "current" else self.reference_positions
        n = self.n_particles
        points = np.zeros((n, 3))
        points[:, :2] = base
        point_data = {}
        for name, arr in self.point_arrays().items():
            point_data[name] = arr
        for name in self.fields:
            arr = self._values[name]
            if arr.ndim == 3:
                point_data[name] = _as_3x3(arr)
        disp = np.zeros((n, 3))
        disp[:, :2] = self.displacement
        point_data["displacement"] = disp
        if configuration == "current":
            point_data["warp_to_reference"] = -disp
        cell_data = {}
        if self.mesh is not None and len(self.mesh.triangles):
            cell_type, cells = "triangle", self.mesh.triangles
            for name, arr in self.cell_arrays(element).items():
                cell_data[name] = _as_3x3(arr) if arr.ndim == 3 else arr
        else:
            cell_type, cells = "vertex", np.arange(n, dtype=np.int64).reshape(-1, 1)
        if hasattr(path, "write"):
            write_unstructured_grid(path, points, cell_type, cells, point_data, cell_data)
            return path
        with atomic_open(path, "wb") as fh:
            write_unstructured_grid(fh, points, cell_type, cells, point_data, cell_data)
        return path

    def _npz_arrays(self, element=True) -> dict[str, np.ndarray]:
        arrays = {"ids": self.ids, "reference_positions": self.reference_positions,
                  "current_positions": self.current_positions, "displacement": self.displacement,
                  "valid": self.valid}
        if self.radius is not None:
            arrays["radius"] = self.radius
        arrays.update(self.attrs)
        for name in self.fields:
            arrays[name] = self._values[name]
        for name, f in self.flags.items():
            arrays[f"flag_{name}"] = f
        if self.mesh is not None:
            arrays["triangles"] = self.mesh.triangles
            for name, arr in self.cell_arrays(element).items():
                arrays[f"element_{name}"] = arr
        if self.grid is not None:
            for name, arr in self.grid.items():
                if isinstance(arr, np.ndarray):
                    arrays[f"grid_{name}"] = arr
        arrays["method"] = np.array(self.method)
        return arrays

    def npz_arrays(self, element=True) -> dict[str, np.ndarray]:
        """The arrays :meth:`to_npz` writes, by member name (``numpy.savez(file, **arrays)``)."""
        return self._npz_arrays(element)

    def to_npz(self, path, *, element=True):
        """Write an NPZ with full tensors, flags, mesh/grid; loadable with ``allow_pickle=False``.
        ``element``: which per-triangle fields go in as ``element_<name>`` (:meth:`element_names`;
        ``False``: none, only the ``triangles``)."""
        arrays = self._npz_arrays(element)
        if hasattr(path, "write"):
            np.savez(path, **arrays)
            return path
        with atomic_path(path, suffix=".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
        return path

    def to_csv(self, path):
        """Write one row per particle: id, X, Y, x, y, displacement_x, displacement_y, radius,
        attributes, fields (tensor components), flags, valid. ``path``: a file name (written
        atomically) or an open text or binary stream (written in pieces of a few thousand
        rows). Floats are the shortest text that reads back to the same float64, integers exact."""
        arrays = self.point_arrays()
        pieces = _csv_pieces(list(arrays), arrays)
        if hasattr(path, "write"):
            text = isinstance(path, io.TextIOBase)
            for piece in pieces:
                path.write(piece.decode("ascii") if text else piece)
            return path
        with atomic_open(path, "wb") as fh:
            for piece in pieces:
                fh.write(piece)
        return path

    def write(self, path, *, configuration: str = "current", element=True):
        """Write to ``path`` in the format its extension names (one of :data:`RESULT_FORMATS`);
        ``configuration`` places the points of a VTU file (see :meth:`to_vtu`); ``element``
        selects the per-triangle fields of VTU and NPZ (:meth:`element_names`; CSV has none)."""
        from pathlib import Path

        fmt = Path(path).suffix.lower().lstrip(".")
        if fmt not in RESULT_FORMATS:
            raise InputError(f"cannot write a result as {Path(path).name!r}: the name must end in one of "
                             f"{', '.join('.' + f for f in RESULT_FORMATS)}")
        if fmt == "vtu":
            return self.to_vtu(path, configuration=configuration, element=element)
        if fmt == "npz":
            return self.to_npz(path, element=element)
        return self.to_csv(path)

    def to_bytes(self, fmt: str, *, element=True) -> bytes:
        """The bytes of :meth:`to_npz` / :meth:`to_vtu` / :meth:`to_csv` (for HTTP responses);
        ``element`` as theirs (:meth:`element_names`; field names asked of ``"csv"`` are an
        InputError, the default ``True`` means nothing there)."""
        element = check_element_fields(element, fmt) if element is not True else True
        if fmt == "npz":
            buf = io.BytesIO()
            self.to_npz(buf, element=element)
            return buf.getvalue()
        if fmt == "csv":
            return b"".join(self.to_csv(_PieceList()).pieces)
        if fmt == "vtu":
            return b"".join(self.to_vtu(_PieceList(), element=element).pieces)
        raise InputError(f"unknown output format {fmt!r}; valid: {', '.join(RESULT_FORMATS)}")


def _as_3x3(t: np.ndarray) -> np.ndarray:
    """(K, 2, 2) tensors as (K, 9) rows of 3x3 matrices, the tensor layout ParaView recognises."""
    out = np.zeros((t.shape[0], 3, 3))
    out[:, :2, :2] = t
    return out.reshape(-1, 9)


def _csv_pieces(names, arrays) -> list[bytes]:
    """The CSV text as pieces: a header, then one row per particle, integers as integers (int64
    exactly) and floats as the shortest text that reads back to the same float64 (the snapshot
    writers' :func:`fem_strain.io._text.format_row_pieces`)."""
    from .io._text import format_row_pieces

    return [(",".join(names) + "\n").encode("ascii")] + format_row_pieces([np.asarray(arrays[n]) for n in names],
                                                                         ",")


class _PieceList:
    """A binary stream that keeps what is written as a list of pieces (joined once by ``to_bytes``)."""

    def __init__(self):
        self.pieces = []

    def write(self, data) -> int:
        self.pieces.append(data)
        return len(data)
