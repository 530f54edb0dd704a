"""Numba settings of the whole house (``fem_strain`` and ``dem``), in one place.

Imported first by ``fem_strain/__init__.py`` (and by ``dem.config``), before any
kernel module is compiled or decorated.

``NUMBA_OPTS``
    flags of the serial kernels: ``cache=True`` (machine code reused across
    processes), ``nogil=True`` (kernels release the GIL, so threads of a
    caller overlap).
``PARALLEL_OPTS``
    the same with ``parallel=True`` (``prange`` kernels).
``INLINE_OPTS``
    small helpers inlined into their callers at the numba IR level.
"""
from __future__ import annotations

import os

# numba's OpenMP workers spin while idle by default; on a shared 2-core machine
# that made a 1e3-particle FD call 100x slower (124 ms vs 1.4 ms) and 2 DEM
# threads up to 7x slower than 1. Must be set before any parallel kernel starts
# the thread pool; a user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

#: serial kernels
NUMBA_OPTS = dict(cache=True, nogil=True)
#: prange kernels
PARALLEL_OPTS = dict(NUMBA_OPTS, parallel=True)
#: helpers inlined into their callers
INLINE_OPTS = dict(cache=True, inline="always")

__all__ = ["NUMBA_OPTS", "PARALLEL_OPTS", "INLINE_OPTS"]
