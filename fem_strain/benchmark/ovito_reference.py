"""OVITO's AtomicStrainModifier as an independent reference (optional; ``pip install ovito``).

OVITO (Stukowski 2010) computes a per-particle deformation gradient by a
least-squares fit over the neighbours within a cutoff (Shimizu et al. 2007),
the anchor that ``fem_strain`` benchmarks are measured against. This module
only adapts arrays to OVITO's data model; it is used by benchmarks and tests,
never by the library.
"""
from __future__ import annotations

import time

import numpy as np

__all__ = ["available", "ovito_atomic_strain", "ovito_atomic_strain_files", "pipeline_factory",
           "deformation_gradient"]


def available() -> bool:
    try:
        import ovito  # noqa: F401
    except Exception:  # ImportError, or a broken Qt/OpenGL stack
        return False
    return True


def _collection(P, ids, lo, ext):
    from ovito.data import DataCollection, Particles, SimulationCell

    d = DataCollection()
    cell = SimulationCell(pbc=(False, False, False))
    cell[...] = [[ext[0], 0, 0, lo[0]], [0, ext[1], 0, lo[1]], [0, 0, 1, -0.5]]
    cell.is2D = True
    d.objects.append(cell)
    parts = Particles(count=P.shape[0])
    pos = np.zeros((P.shape[0], 3))
    pos[:, :2] = P
    parts.create_property("Position", data=pos)
    parts.create_property("Particle Identifier", data=ids)
    d.objects.append(parts)
    return d


CELLS = ("tight", "shared")


def _cell_box(P, cutoff, margin):
    """(origin, extent) of a 2D cell around the points P, ``margin`` cutoffs on each side.

    A cell must have a positive area for OVITO: a direction the points do not
    span gets an extent of one cutoff.
    """
    lo = P.min(axis=0) - margin * cutoff
    ext = np.maximum(P.max(axis=0) + margin * cutoff - lo, cutoff)
    return lo, ext


def pipeline_factory(X, x, cutoff, *, d2min=False, cells="tight", margin=0.0):
    """A function that builds a fresh OVITO pipeline (AtomicStrainModifier, 2D cell, no pbc) on X -> x.

    Building the input collections once and the pipeline per call lets a
    benchmark time ``pipeline.compute()`` alone, with no caching across repeats.

    cells: ``"tight"`` (default) gives each configuration its own cell, the
        bounding box of its positions (plus ``margin`` cutoffs); ``"shared"``
        puts both in one cell spanning both configurations plus ``margin``
        cutoffs (the harness before issue 14 used ``"shared"`` with
        ``margin=1``).
    margin: extra cell border on each side, in units of the cutoff.

    The results do not depend on the cells (tested): with ``affine_mapping``
    Off and no periodic axis, OVITO computes displacements in reduced cell
    coordinates, ``u = A_ref (A_cur^-1 x) - X``, and maps the current neighbour
    vectors back by ``A_cur A_ref^-1``, which cancels exactly, so ``F`` is the
    fit of ``x`` against ``X`` whatever the cells. The reference cell only sets
    the neighbour finder's bin grid (bins at least one cutoff wide, at most
    128^3 of them; particles outside a non-periodic cell go to the border
    bins). A cell much larger than the cloud leaves most bins empty and makes
    OVITO slower (DESIGN.md 6: 1.5 s tight against 1.8-7 s loose at 1e6), so
    benchmarks use ``"tight"``.
    """
    from ovito.modifiers import AtomicStrainModifier
    from ovito.pipeline import Pipeline, ReferenceConfigurationModifier, StaticSource

    if cells not in CELLS:
        raise ValueError(f"cells must be one of {CELLS}, got {cells!r}")
    if not margin >= 0.0:
        raise ValueError(f"margin must be >= 0 (in cutoffs), got {margin!r}")
    X = np.asarray(X, dtype=float)
    x = np.asarray(x, dtype=float)
    ids = np.arange(X.shape[0], dtype=np.int64)
    if cells == "tight":
        ref = _collection(X, ids, *_cell_box(X, cutoff, margin))
        cur = _collection(x, ids, *_cell_box(x, cutoff, margin))
    else:
        box = _cell_box(np.concatenate([X, x]), cutoff, margin)
        ref = _collection(X, ids, *box)
        cur = _collection(x, ids, *box)

    def make():
        mod = AtomicStrainModifier(cutoff=float(cutoff), output_deformation_gradients=True,
                                   output_nonaffine_squared_displacements=bool(d2min),
                                   select_invalid_particles=True,
                                   affine_mapping=ReferenceConfigurationModifier.AffineMapping.Off)
        mod.reference = StaticSource(data=ref)
        pipe = Pipeline(source=StaticSource(data=cur))
        pipe.modifiers.append(mod)
        return pipe

    return make


def deformation_gradient(data) -> np.ndarray:
    """(N, 2, 2) F from OVITO's output (stored column-major: XX, YX, ZX, XY, YY, ...)."""
    F9 = np.asarray(data.particles["Deformation Gradient"])
    F = np.empty((F9.shape[0], 2, 2))
    F[:, 0, 0], F[:, 1, 0], F[:, 0, 1], F[:, 1, 1] = F9[:, 0], F9[:, 1], F9[:, 3], F9[:, 4]
    return F


def ovito_atomic_strain(X, x, cutoff, *, d2min=False, cells="tight", margin=0.0):
    """F (N, 2, 2), d2min (N,) or None, invalid (N,) bool, seconds of OVITO's compute.

    X, x: (N, 2) reference and current positions (paired by row); 2D cells, no pbc
    (``cells``, ``margin``: see :func:`pipeline_factory`).
    OVITO returns zeros for particles with too few neighbours: they come back flagged in ``invalid``.
    """
    pipe = pipeline_factory(X, x, cutoff, d2min=d2min, cells=cells, margin=margin)()
    t0 = time.perf_counter()
    out = pipe.compute()
    seconds = time.perf_counter() - t0
    invalid = np.asarray(out.particles["Selection"]).astype(bool)
    d2 = np.asarray(out.particles["Nonaffine Squared Displacement"]) if d2min else None
    return deformation_gradient(out), d2, invalid, seconds


def _set_2d(frame, data):
    data.cell_.is2D = True


def ovito_atomic_strain_files(current_path, reference_path, cutoff):
    """OVITO's AtomicStrainModifier on two files as OVITO reads them (its own importer, the
    file's cell and periodic flags), with the cell switched to 2D.

    Returns F (N, 2, 2) and invalid (N,) in ascending id order, and the cell's pbc flags.
    """
    from ovito.io import import_file
    from ovito.modifiers import AtomicStrainModifier
    from ovito.pipeline import FileSource

    pipe = import_file(str(current_path))
    pipe.modifiers.append(_set_2d)
    mod = AtomicStrainModifier(cutoff=float(cutoff), output_deformation_gradients=True,
                               select_invalid_particles=True)
    mod.reference = FileSource()
    mod.reference.load(str(reference_path))
    pipe.modifiers.append(mod)
    out = pipe.compute()
    order = np.argsort(np.asarray(out.particles.identifiers))
    invalid = np.asarray(out.particles["Selection"]).astype(bool)[order]
    return deformation_gradient(out)[order], invalid, tuple(bool(p) for p in out.cell.pbc)
