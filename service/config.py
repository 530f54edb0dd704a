"""Service settings, read from environment variables (plain dataclass, no extra dependency).

* ``FEM_STRAIN_MAX_UPLOAD_MB`` (256): largest request body in MiB (both files
  together); a larger body gets ``413`` before it is read.
* ``FEM_STRAIN_MAX_PARTICLES`` (1000000): most particles per file; more gets ``413``.
* ``FEM_STRAIN_MAX_JOBS`` (2): strain jobs run at once (worker threads); beyond it ``503``.
* ``FEM_STRAIN_RETRY_AFTER_S`` (5): the ``Retry-After`` header of a ``503``.
* ``FEM_STRAIN_UPLOAD_TIMEOUT_S`` (300): seconds to receive a whole upload; slower
  gets ``408`` (a trickling client must not hold a job slot forever).

Memory bound: a job holds its two uploads, the parsed snapshots, the mesh and its
result, so peak memory grows with ``MAX_JOBS * MAX_PARTICLES``. Measured: about
1 GB peak RSS for the server running two 1e5-particle FEM jobs at once (of which
~240 MB is the process after one small job: numba kernels, LLVM, matplotlib). Lower ``MAX_JOBS`` or
``MAX_PARTICLES`` on a small server rather than letting it swap.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields

__all__ = ["Settings", "ENV"]

MIB = 1024 * 1024

#: environment variable -> (settings attribute, parser, default as text)
ENV = {
    "FEM_STRAIN_MAX_UPLOAD_MB": ("max_upload_bytes", lambda s: int(float(s) * MIB), "256"),
    "FEM_STRAIN_MAX_PARTICLES": ("max_particles", int, "1000000"),
    "FEM_STRAIN_MAX_JOBS": ("max_jobs", int, "2"),
    "FEM_STRAIN_RETRY_AFTER_S": ("retry_after_s", int, "5"),
    "FEM_STRAIN_UPLOAD_TIMEOUT_S": ("upload_timeout_s", float, "300"),
}


@dataclass(frozen=True)
class Settings:
    """Limits of one service instance (see the module docstring for the environment variables)."""

    max_upload_bytes: int = 256 * MIB
    max_particles: int = 1_000_000
    max_jobs: int = 2
    retry_after_s: int = 5
    upload_timeout_s: float = 300.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            kinds = (int, float) if f.name == "upload_timeout_s" else (int,)
            if isinstance(v, bool) or not isinstance(v, kinds) or not v > 0:
                raise ValueError(f"setting {f.name} must be a positive number, got {v!r}")

    @classmethod
    def from_env(cls, environ=None) -> "Settings":
        """Settings from ``environ`` (default ``os.environ``); ValueError names a bad variable."""
        environ = os.environ if environ is None else environ
        kwargs = {}
        for var, (attr, parse, default) in ENV.items():
            raw = environ.get(var, default)
            try:
                kwargs[attr] = parse(str(raw).strip())
            except ValueError:
                raise ValueError(f"environment variable {var}={raw!r} is not a number") from None
            if not kwargs[attr] > 0:
                raise ValueError(f"environment variable {var}={raw!r} must be positive")
        return cls(**kwargs)

    @property
    def max_upload_mb(self) -> float:
        return self.max_upload_bytes / MIB
