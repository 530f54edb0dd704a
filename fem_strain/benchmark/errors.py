"""Error of a computed field against the exact one: RMS and max, over all, interior and boundary band."""
from __future__ import annotations

import numpy as np

__all__ = ["field_errors"]


def field_errors(computed, exact, valid, boundary_distance, band):
    """computed, exact: (N,) arrays; valid: (N,) bool; boundary_distance: (N,); band: width of the boundary band.

    Returns dict(rms, rms_interior, rms_boundary, max_error, n_valid, n_boundary).
    Invalid (flagged) particles are excluded and counted separately by the caller.
    """
    err = np.asarray(computed, dtype=float) - np.asarray(exact, dtype=float)
    ok = valid & np.isfinite(err)
    bnd = ok & (boundary_distance < band)
    inner = ok & ~bnd

    def rms(mask):
        return float(np.sqrt(np.mean(err[mask] ** 2))) if mask.any() else float("nan")

    return {
        "rms": rms(ok),
        "rms_interior": rms(inner),
        "rms_boundary": rms(bnd),
        "max_error": float(np.max(np.abs(err[ok]))) if ok.any() else float("nan"),
        "n_valid": int(ok.sum()),
        "n_boundary": int(bnd.sum()),
    }
