"""``ReadLimits``: how much one ``read_snapshot`` call may cost, decided before it is spent.

A small upload can expand enormously: a 1 MB gzip of one 1 GiB line, a 200 KB
gzip of 50 million rows, an NPZ with a 2 GiB deflated member, a zlib-compressed
VTU array, a LAMMPS header declaring 2e7 atoms. The readers check these limits
*as they read* (the LAMMPS header's atom count before the block is read, NPZ
members' declared sizes before anything is loaded, VTU block headers before
anything is decompressed), so a hostile file is refused at the cost of its
first bytes, not after the allocation.

The limits are an immutable value passed per call
(``read_snapshot(f, limits=ReadLimits(...))``): no process-wide setting that
another thread or request could change. The defaults suit a workstation
reading its own files; a service builds one from its own settings per request.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

from ..errors import ReadError

__all__ = ["ReadLimits", "ReadLimitError", "DEFAULT_LIMITS", "check_particles"]


@dataclass(frozen=True)
class ReadLimits:
    """Limits of one read (every field a positive integer, or None for "no limit").

    max_decompressed_bytes: most bytes a compressed input (gzip stream, NPZ
        members, VTU zlib/lzma blocks) may expand to, in total.
    max_particles: most particles in the snapshot read; text readers stop as
        soon as it is passed (a LAMMPS frame declaring more is refused from its
        header), binary readers from the declared array shapes.
    max_line_bytes: longest line of a text file (header or data); a longer one
        is refused without being split into tokens.
    max_npz_members: most arrays in an NPZ archive.
    """

    max_decompressed_bytes: int | None = 1 << 36
    max_particles: int | None = None
    max_line_bytes: int | None = 1 << 20
    max_npz_members: int | None = 64

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"ReadLimits.{f.name} must be a positive integer or None, got {v!r}")

    def replace(self, **changes) -> ReadLimits:
        """A copy with some limits changed."""
        return replace(self, **changes)


DEFAULT_LIMITS = ReadLimits()


class ReadLimitError(ReadError):
    """A file exceeds one of the :class:`ReadLimits` (``limit`` names which, ``maximum`` its value)."""

    def __init__(self, message: str, limit: str, maximum: int, value=None):
        super().__init__(message)
        self.limit = limit
        self.maximum = maximum
        self.value = value


def check_particles(n: int, limits: ReadLimits, source: str, where: str = "", at_least: bool = False) -> None:
    """ReadLimitError when ``n`` particles (``at_least``: counted so far) are more than ``limits.max_particles``."""
    if limits.max_particles is not None and n > limits.max_particles:
        if at_least:
            text = (f"more than the limit of {limits.max_particles} particles (ReadLimits.max_particles); "
                    "reading stopped there")
        else:
            text = f"{n} particles, more than the limit of {limits.max_particles} (ReadLimits.max_particles)"
        raise ReadLimitError(f"{source}{where}: {text}", "max_particles", limits.max_particles, n)
