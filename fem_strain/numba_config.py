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

Caching, decided once for the house: numba's on-disk cache checks only the
source file of the function it compiled, but a kernel's machine code also
contains every jitted function it calls (inlined or not) from other files, so
after an edit to such a helper an unchanged caller would load the old code.
:func:`register_package` puts a package's kernels under a cache locator whose
freshness stamp is the file's own stamp plus a hash of every source file of
the package that uses numba: any edit to any kernel file of the package
recompiles all its kernels once (about a minute), and stale machine code cannot
be loaded. Cache files stay where numba puts them (``__pycache__``,
``NUMBA_CACHE_DIR``, or the user-wide cache for read-only installs).
``fem_strain`` registers itself here, ``dem`` in ``dem.config``.
"""
from __future__ import annotations

import functools
import hashlib
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

# numba's OpenMP workers spin while idle by default; on a shared 2-core machine
# that made a 1e3-particle FD call 100x slower (124 ms vs 1.4 ms) and 2 DEM
# threads up to 7x slower than 1. Passive alone puts both workers to sleep after
# every parallel region (a DEM step has two or three), so they first spin a
# bounded 20,000 rounds (libgomp honours GOMP_SPINCOUNT under the passive
# policy): the two-thread sandbox step 1.12-1.14x faster, loaded and quiet, a
# 1e3-particle FD call not slower (2026-12-24, README "Run time"). Must be set
# before any parallel kernel starts the thread pool; a user's own wait policy
# (or spin count) wins, and with their policy we set neither.
if "OMP_WAIT_POLICY" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    os.environ.setdefault("GOMP_SPINCOUNT", "20000")

#: serial kernels
NUMBA_OPTS = dict(cache=True, nogil=True)
#: prange kernels
PARALLEL_OPTS = dict(NUMBA_OPTS, parallel=True)
#: helpers inlined into their callers
INLINE_OPTS = dict(NUMBA_OPTS, inline="always")

__all__ = ["NUMBA_OPTS", "PARALLEL_OPTS", "INLINE_OPTS", "register_package", "package_source_key",
           "parallel_launch_is_threadsafe"]

_PACKAGES: list[Path] = []


@functools.cache
def package_source_key(root: Path) -> str:
    """sha256 over the sources (path and content) of the ``.py`` files under ``root`` that use numba."""
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        data = path.read_bytes()
        if b"numba" in data:
            h.update(str(path.relative_to(root)).encode() + b"\0" + data + b"\0")
    return h.hexdigest()


def _package_of(py_file) -> Path | None:
    try:
        path = Path(py_file).resolve()
    except (OSError, TypeError, ValueError):
        return None
    for root in _PACKAGES:
        if path.is_relative_to(root):
            return root
    return None


class _PackageStampMixin:
    """A numba cache locator for the functions of registered packages: stale when any numba file of the
    package changed."""

    @classmethod
    def from_function(cls, py_func, py_file):
        if _package_of(py_file) is None:
            return None
        return super().from_function(py_func, py_file)

    def get_source_stamp(self):
        return (super().get_source_stamp(), package_source_key(_package_of(self._py_file)))


def _install_locators() -> bool:
    try:
        from numba.core import caching
    except ImportError:  # pragma: no cover - numba is a dependency
        return False
    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    bases = []
    for names in (("UserProvidedCacheLocator", "_UserProvidedCacheLocator"),
                  ("InTreeCacheLocator", "_InTreeCacheLocator"),
                  ("UserWideCacheLocator", "_UserWideCacheLocator")):
        base = next((getattr(caching, n) for n in names if hasattr(caching, n)), None)
        if base is not None:
            bases.append(base)
    if impl is None or not isinstance(getattr(impl, "_locator_classes", None), list) or len(bases) != 3:
        import numba

        log.warning("numba %s: cannot install the house cache locator; after editing a jitted helper, "
                    "delete the __pycache__/*.nbi files of the package by hand", numba.__version__)
        return False
    if any(getattr(c, "_fem_strain_house", False) for c in impl._locator_classes):
        return True
    ours = [type(f"Package{b.__name__.lstrip('_')}", (_PackageStampMixin, b), {"_fem_strain_house": True})
            for b in bases]
    impl._locator_classes[:0] = ours  # same precedence as numba's own: NUMBA_CACHE_DIR, __pycache__, user-wide
    return True


def register_package(root) -> None:
    """Cache the kernels of the package in folder ``root`` under the house locator (see the module
    docstring). Call before the package's first ``@njit(cache=True)`` decorator runs."""
    root = Path(root).resolve()
    if root not in _PACKAGES:
        _PACKAGES.append(root)
    _install_locators()


register_package(Path(__file__).parent)


def parallel_launch_is_threadsafe() -> bool:
    """True when numba's parallel kernels may be launched from two Python threads at once.

    That needs a thread-safe threading layer (``omp`` or ``tbb``); the ``workqueue``
    layer aborts the process on concurrent launches. Before the first parallel kernel
    has run, no layer is chosen yet and the answer is False (be careful once).
    """
    import numba

    try:
        return numba.threading_layer() in ("omp", "tbb")
    except ValueError:  # no parallel kernel has run yet: the layer is not chosen
        return False
