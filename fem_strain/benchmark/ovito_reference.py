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


def pipeline_factory(X, x, cutoff, *, d2min=False):
    """A function that builds a fresh OVITO pipeline (AtomicStrainModifier, 2D cell, no pbc) on X -> x.

    Building the input collections once and the pipeline per call lets a
    benchmark time ``pipeline.compute()`` alone, with no caching across repeats.
    """
    from ovito.modifiers import AtomicStrainModifier
    from ovito.pipeline import Pipeline, StaticSource

    X = np.asarray(X, dtype=float)
    x = np.asarray(x, dtype=float)
    ids = np.arange(X.shape[0], dtype=np.int64)
    lo = np.minimum(X.min(axis=0), x.min(axis=0)) - 1.0 * cutoff
    ext = np.maximum(X.max(axis=0), x.max(axis=0)) - lo + 1.0 * cutoff
    ref = _collection(X, ids, lo, ext)
    cur = _collection(x, ids, lo, ext)

    def make():
        mod = AtomicStrainModifier(cutoff=float(cutoff), output_deformation_gradients=True,
                                   output_nonaffine_squared_displacements=bool(d2min),
                                   select_invalid_particles=True)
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


def ovito_atomic_strain(X, x, cutoff, *, d2min=False):
    """F (N, 2, 2), d2min (N,) or None, invalid (N,) bool, seconds of OVITO's compute.

    X, x: (N, 2) reference and current positions (paired by row); 2D cell, no pbc.
    OVITO returns zeros for particles with too few neighbours: they come back flagged in ``invalid``.
    """
    pipe = pipeline_factory(X, x, cutoff, d2min=d2min)()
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
