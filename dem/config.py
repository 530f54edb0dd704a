"""Numba flags and numeric defaults of the DEM engine, in one place.

Every kernel module imports its decorator options from here so that the whole
engine can be switched (e.g. ``DEM_PARALLEL=0`` for a serial debug build)
without touching the kernels.

Numeric defaults (all dimensionless unless stated):

``DT_SAFETY``
    default time step ``dt = DT_SAFETY * sqrt(m_min / k_max)``; 0.2 is the
    upper end of common DEM practice (0.1-0.2, DESIGN.md section 8) and leaves
    room for the coordination of a dense packing and the rotational compliance
    of a disk (effective tangential stiffness up to 3 k_s for a disk, since
    ``1/m + r^2/I = 3/m``).
``DT_LIMIT_FACTOR``
    a user time step above ``DT_LIMIT_FACTOR * sqrt(m_min / k_max)`` is refused:
    2 is the exact stability limit of the explicit central-difference scheme for
    a single mass on a linear spring (``omega dt < 2``).  It is a necessary
    condition, not a sufficient one, for a dense packing.
``SKIN_FRACTION``
    Verlet skin as a fraction of the mean radius; the list is rebuilt when any
    particle (or wall) has moved more than half the skin since the last build.
``NEIGHBOR_CAPACITY``
    initial per-particle capacity of the half neighbour list; an overflow
    doubles it and rebuilds (done in Python, never silently truncated).
``LOCAL_DAMPING``
    Cundall local damping coefficient ``alpha`` (PFC's default 0.7).
``RUNAWAY_FRACTION``
    a particle whose speed (translational, or ``|omega| r``) exceeds
    ``RUNAWAY_FRACTION * r_min / dt`` -- i.e. it would cross that fraction of the
    smallest radius in one step, faster than any contact can resolve -- stops
    the run with ``SimulationError``.  For the sandbox (r_min = 0.3 mm,
    dt ~ 1e-6 s) that is ~30 m/s, far above any physical speed there.
``REDUCE_CHUNK``
    particles per chunk of the deterministic chunked reductions (the partition
    is fixed, independent of the thread count, so results are bit-identical on
    1 or 2 threads).

Caching and the OpenMP wait policy are the house's (:mod:`fem_strain.numba_config`):
``dem`` registers itself there, so an edit to the inline laws in ``contact.py`` or
``forces.py`` recompiles the kernels of ``integrate.py`` that inline them instead
of loading their old machine code.
"""
from __future__ import annotations

import os
from pathlib import Path

# before the first kernel module is decorated: OMP_WAIT_POLICY=PASSIVE (spinning OpenMP
# threads made 2 threads up to 7x slower than 1 on a shared 2-core machine) and the cache
from fem_strain.numba_config import register_package

register_package(Path(__file__).parent)

#: flags for serial kernels and inline contact laws
NUMBA_OPTS = dict(cache=True, fastmath=False, nogil=True, error_model="numpy", boundscheck=False)

#: parallel kernels (prange); DEM_PARALLEL=0 gives a serial build
PARALLEL = os.environ.get("DEM_PARALLEL", "1") != "0"
NUMBA_PAR_OPTS = dict(NUMBA_OPTS, parallel=PARALLEL)
# small per-contact / per-row helpers shared by serial and parallel twins
INLINE = dict(NUMBA_OPTS, inline="always")

DT_SAFETY = 0.2
DT_LIMIT_FACTOR = 2.0
SKIN_FRACTION = 0.25
NEIGHBOR_CAPACITY = 8
LOCAL_DAMPING = 0.7
RUNAWAY_FRACTION = 0.1
REDUCE_CHUNK = 512
#: default gap (fraction of the smaller radius) under which two particles count
#: as touching when bonds are made
BOND_GAP_TOLERANCE = 0.01
#: below this many particles the serial twins of the kernels are used: thread
#: launches (and oversubscription on a busy 2-core machine) cost more than
#: they save.  Serial and parallel kernels give bit-identical results.
PARALLEL_MIN_PARTICLES = 3000
