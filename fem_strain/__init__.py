"""fem_strain: finite strain of 2D particle (DEM) simulations.

Deformation gradient, Green-Lagrange strain, area ratio, distortion and more,
from particle displacements between a reference and a current snapshot, by P1
finite elements on the reference Delaunay mesh (scikit-fem), a finite
difference grid, or local least squares.

Two snapshots of 400 particles, the second a simple shear of the first
(``x' = x + 0.1 y``, so ``E12 = 0.05`` and ``J = 1`` exactly), written as LAMMPS
dumps and read back:

>>> import tempfile
>>> from pathlib import Path
>>> import numpy as np
>>> import fem_strain
>>> folder = Path(tempfile.mkdtemp())
>>> X = np.random.default_rng(0).uniform(0.0, 20.0, size=(400, 2))
>>> radius = np.full(len(X), 0.5)
>>> shear = np.array([[1.0, 0.1], [0.0, 1.0]])
>>> fem_strain.write_snapshot(fem_strain.Snapshot(X, radius=radius), folder / "reference.dump")
>>> fem_strain.write_snapshot(fem_strain.Snapshot(X @ shear.T, radius=radius), folder / "snapshot_0005.dump")
>>> ref = fem_strain.read_snapshot(folder / "reference.dump")
>>> cur = fem_strain.read_snapshot(folder / "snapshot_0005.dump")
>>> res = fem_strain.compute_strain(ref, cur, fields=("E12", "J", "distortion"))
>>> res["J"].shape
(400,)
>>> print(f"E12 {np.nanmedian(res['E12']):.4f}, J {np.nanmedian(res['J']):.4f}")
E12 0.0500, J 1.0000
>>> import shutil; shutil.rmtree(folder)
"""
import logging as _logging

# a library logs, the application decides where it goes (no "last resort" stderr output)
_logging.getLogger(__name__).addHandler(_logging.NullHandler())

# first: the numba settings (OpenMP wait policy, cache) before any kernel module loads
from . import numba_config  # noqa: F401
from ._atomic import atomic_open, atomic_path
from .errors import InputError, ReadError
from .io import format_for, formats, read_snapshot, register_format, write_snapshot
from .measures import DEFAULT_FIELDS, describe_fields
from .mesh import clear_mesh_cache, mesh_cache_info, set_mesh_cache_bytes
from .methods import DEFAULT_METHOD, describe_methods
from .result import CONFIGURATIONS, RESULT_FORMATS, StrainResult
from .snapshot import Snapshot, pair_snapshots
from .strain import StrainWarning, compute_strain
from .rate import compute_strain_rate
from .series import StrainSeries, analyze_series

__version__ = "0.1.0"

__all__ = [
    "Snapshot",
    "pair_snapshots",
    "read_snapshot",
    "write_snapshot",
    "formats",
    "register_format",
    "compute_strain",
    "describe_fields",
    "format_for",
    "atomic_open",
    "atomic_path",
    "compute_strain_rate",
    "analyze_series",
    "StrainSeries",
    "StrainResult",
    "CONFIGURATIONS",
    "RESULT_FORMATS",
    "StrainWarning",
    "InputError",
    "ReadError",
    "DEFAULT_FIELDS",
    "DEFAULT_METHOD",
    "describe_methods",
    "set_mesh_cache_bytes",
    "mesh_cache_info",
    "clear_mesh_cache",
]
