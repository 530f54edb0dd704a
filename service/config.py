"""Service settings, read from environment variables (plain dataclass, no extra dependency).

* ``FEM_STRAIN_MAX_UPLOAD_MB`` (256): largest request body in MiB (both files
  together); a larger body gets ``413`` before it is read. Compressed uploads
  (gzip, NPZ members, VTU zlib/lzma blocks) may expand to at most 4x this
  (and never beyond the job budget) before the reader refuses them.
* ``FEM_STRAIN_MAX_PARTICLES`` (1000000): most particles per file; more gets ``413``
  (text readers stop as soon as the count is passed).
* ``FEM_STRAIN_MAX_JOBS`` (2): strain jobs run at once (worker threads); beyond it ``503``.
* ``FEM_STRAIN_MAX_JOB_MB`` (half the machine's memory / MAX_JOBS): the memory one job
  may plan to use. Checked from the particle count and the options *before* anything
  is allocated (FD grid nodes, neighbour lists); more gets ``413 job_too_large`` naming
  the option and what the budget allows.
* ``FEM_STRAIN_MAX_JOB_S`` (120): wall-clock seconds of one job once its upload is in;
  a slower job gets ``413 job_timeout`` (checked between stages and between the steps of
  ``compute_strain``; its slot is freed when the step in progress ends). Also bounds neighbour pairs (LSQ cutoffs).
* ``FEM_STRAIN_MAX_UPLOADS`` (2 x MAX_JOBS + 2): requests receiving their upload at once;
  beyond it ``503``. A job slot is taken only when the upload is complete, so slow
  clients hold upload slots, never compute.
* ``FEM_STRAIN_UPLOAD_IDLE_S`` (30): longest wait for the next piece of an upload, and the
  grace period before the minimum rate applies; slower gets ``408``.
* ``FEM_STRAIN_UPLOAD_MIN_KBS`` (32): minimum mean upload rate in KiB/s after the grace
  period (a client trickling bytes is cut off with ``408``).
* ``FEM_STRAIN_RETRY_AFTER_S`` (5): the ``Retry-After`` header of a ``503``.
* ``FEM_STRAIN_UPLOAD_TIMEOUT_S`` (300): seconds to receive a whole upload; slower
  gets ``408``.
* ``FEM_STRAIN_MAX_READ_AHEAD`` (0: off): uploads whose first file is read (in a thread of
  its own) while the rest of the request still arrives, at once (e.g. ``2``). Only with a free
  job slot at that moment; the job slot itself is still taken only once the upload is complete.
  Each read is under the request's own read limits, like the job's reads, and its slot is held
  until the job takes the snapshot or it is dropped. Off by default: on this project's 2-core
  machine, with the client on the same machine, it did not pay (README, "Service overhead").
* ``FEM_STRAIN_STREAM_RESPONSES`` (1): send an NPZ response while it is encoded, with its
  ``Content-Length`` known before the first byte (:mod:`service.stream`); ``0`` encodes it
  whole first.

Memory bound: peak server memory stays under about ``MAX_JOBS x MAX_JOB_MB`` plus the
uploads being received (``MAX_UPLOADS x MAX_UPLOAD_MB``) plus ``MAX_READ_AHEAD`` reads of one
file (each under the read limits: decompressed bytes at most ``min(4 x MAX_UPLOAD_MB, MAX_JOB_MB)``,
``MAX_PARTICLES``) plus the process itself
(~240 MB after one small job: numba kernels, LLVM, matplotlib); ``benchmarks/hostile_load.py``
measures it. Lower ``MAX_JOBS`` or ``MAX_JOB_MB`` on a small server rather than letting it swap.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields

__all__ = ["Settings", "ENV"]

MIB = 1024 * 1024

#: environment variable -> (settings attribute, parser); an unset variable leaves the
#: dataclass default of :class:`Settings` (the one place the defaults are written)
ENV = {
    "FEM_STRAIN_MAX_UPLOAD_MB": ("max_upload_bytes", lambda s: int(float(s) * MIB)),
    "FEM_STRAIN_MAX_PARTICLES": ("max_particles", int),
    "FEM_STRAIN_MAX_JOBS": ("max_jobs", int),
    "FEM_STRAIN_RETRY_AFTER_S": ("retry_after_s", int),
    "FEM_STRAIN_UPLOAD_TIMEOUT_S": ("upload_timeout_s", float),
    "FEM_STRAIN_MAX_JOB_MB": ("max_job_bytes", lambda s: int(float(s) * MIB)),
    "FEM_STRAIN_MAX_JOB_S": ("max_job_s", float),
    "FEM_STRAIN_MAX_UPLOADS": ("max_uploads", int),
    "FEM_STRAIN_UPLOAD_IDLE_S": ("upload_idle_s", float),
    "FEM_STRAIN_UPLOAD_MIN_KBS": ("upload_min_bytes_per_s", lambda s: int(float(s) * 1024)),
    "FEM_STRAIN_STREAM_RESPONSES": ("stream_responses", lambda s: _parse_switch(s)),
    "FEM_STRAIN_MAX_READ_AHEAD": ("max_read_ahead", int),
}


def _parse_switch(text: str) -> bool:
    value = {"1": True, "true": True, "yes": True, "on": True, "0": False, "false": False, "no": False,
             "off": False}.get(text.lower())
    if value is None:
        raise ValueError(text)
    return value

#: compressed input may expand to this multiple of the upload limit (and never beyond the job budget)
DECOMPRESSION_FACTOR = 4
#: neighbour pairs one job may visit per second of FEM_STRAIN_MAX_JOB_S (LSQ fit: ~4e7 pairs/s measured
#: on one core under load; half of that, so that a job near the bound still ends within the limit)
PAIRS_PER_SECOND = 20_000_000
_FLOAT_SETTINGS = ("upload_timeout_s", "max_job_s", "upload_idle_s")
#: settings that may be 0 (the feature off)
_MAY_BE_ZERO = ("max_read_ahead",)
_SWITCHES = ("stream_responses",)


def machine_memory_bytes() -> int:
    """Physical memory, or the cgroup (container) limit when lower."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    try:
        with open("/sys/fs/cgroup/memory.max") as fh:
            text = fh.read().strip()
        if text.isdigit():
            total = min(total, int(text))
    except OSError:
        pass
    return int(total)


@dataclass(frozen=True)
class Settings:
    """Limits of one service instance (see the module docstring for the environment variables)."""

    max_upload_bytes: int = 256 * MIB
    max_particles: int = 1_000_000
    max_jobs: int = 2
    retry_after_s: int = 5
    upload_timeout_s: float = 300.0
    #: None: half the machine's memory divided by max_jobs
    max_job_bytes: int | None = None
    max_job_s: float = 120.0
    #: None: 2 x max_jobs + 2
    max_uploads: int | None = None
    upload_idle_s: float = 30.0
    upload_min_bytes_per_s: int = 32 * 1024
    #: NPZ responses sent while they are encoded (chunked); False: encoded whole, with a Content-Length
    stream_responses: bool = True
    #: uploads whose first file is read while the rest of the request arrives, at once (0: none)
    max_read_ahead: int = 0

    def __post_init__(self):
        if self.max_job_bytes is None and isinstance(self.max_jobs, int) and self.max_jobs > 0:
            object.__setattr__(self, "max_job_bytes", machine_memory_bytes() // 2 // self.max_jobs)
        if self.max_uploads is None and isinstance(self.max_jobs, int):
            object.__setattr__(self, "max_uploads", 2 * self.max_jobs + 2)
        if not isinstance(self.stream_responses, bool):
            raise ValueError(f"setting stream_responses must be True or False, got {self.stream_responses!r}")
        for f in fields(self):
            if f.name in _SWITCHES:
                continue
            v = getattr(self, f.name)
            kinds = (int, float) if f.name in _FLOAT_SETTINGS else (int,)
            if f.name in _MAY_BE_ZERO and isinstance(v, int) and not isinstance(v, bool) and v == 0:
                continue
            if isinstance(v, bool) or not isinstance(v, kinds) or not v > 0:
                raise ValueError(f"setting {f.name} must be a positive number, got {v!r}")

    def read_limits(self):
        """The reader limits of one upload under these settings (a new immutable value, per request)."""
        from fem_strain.io import ReadLimits

        return ReadLimits(max_decompressed_bytes=min(DECOMPRESSION_FACTOR * self.max_upload_bytes, self.max_job_bytes),
                          max_particles=self.max_particles)

    @property
    def max_pairs(self) -> int:
        """Neighbour pairs one job may visit (from max_job_s)."""
        return int(PAIRS_PER_SECOND * self.max_job_s)

    @classmethod
    def from_env(cls, environ=None) -> Settings:
        """Settings from ``environ`` (default ``os.environ``); ValueError names a bad variable."""
        environ = os.environ if environ is None else environ
        kwargs = {}
        for var, (attr, parse) in ENV.items():
            raw = environ.get(var)
            if raw is None:  # the dataclass default (max_job_bytes, max_uploads: derived from the others)
                continue
            try:
                kwargs[attr] = parse(str(raw).strip())
            except ValueError:
                what = "0 or 1" if attr in _SWITCHES else "a number"
                raise ValueError(f"environment variable {var}={raw!r} is not {what}") from None
            if attr in _MAY_BE_ZERO and kwargs[attr] == 0:
                continue
            if attr not in _SWITCHES and not kwargs[attr] > 0:
                raise ValueError(f"environment variable {var}={raw!r} must be positive")
        return cls(**kwargs)

    @property
    def max_upload_mb(self) -> float:
        return self.max_upload_bytes / MIB

    @property
    def max_job_mb(self) -> float:
        return self.max_job_bytes / MIB
