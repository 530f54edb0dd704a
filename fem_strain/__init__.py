"""fem_strain: finite strain of 2D particle (DEM) simulations.

Deformation gradient, Green-Lagrange strain, area ratio, distortion and more,
from particle displacements between a reference and a current snapshot, by P1
finite elements on the reference Delaunay mesh (scikit-fem), a finite
difference grid, or local least squares.

>>> import fem_strain
>>> ref = fem_strain.read_snapshot("run/reference.dump")       # after: dem run sandbox --scale 0.25 --shortening 0.02 --out run/
>>> cur = fem_strain.read_snapshot("run/snapshot_0002.dump")
>>> res = fem_strain.compute_strain(ref, cur, fields=("E12", "J", "distortion"))
>>> res["J"].shape, res.flags["no_element"].sum()
"""
import logging as _logging
import os as _os

# a library logs, the application decides where it goes (no "last resort" stderr output)
_logging.getLogger(__name__).addHandler(_logging.NullHandler())

# numba's OpenMP workers spin while idle by default; on a shared 2-core machine
# that made a 1e3-particle FD call 100x slower (124 ms vs 1.4 ms). Set before
# any parallel kernel starts the thread pool; a user's own setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .errors import InputError, ReadError  # noqa: E402
from .io import formats, read_snapshot, register_format, write_snapshot
from .measures import DEFAULT_FIELDS
from .methods import describe_methods
from .result import StrainResult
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
    "compute_strain_rate",
    "analyze_series",
    "StrainSeries",
    "StrainResult",
    "StrainWarning",
    "InputError",
    "ReadError",
    "DEFAULT_FIELDS",
    "describe_methods",
]
