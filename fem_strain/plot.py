"""Strain maps on the deformed (or reference) configuration, with matplotlib.

Signed fields (shear strain, rotation, normal strains) use a diverging map
centred on zero (``J`` on 1), so shortening and extension or the sense of
shear read at a glance; colour limits are robust percentiles (1-99 %) so a
few extreme particles do not wash the map out. Flagged particles are left
blank, never painted as zero.
"""
from __future__ import annotations

import io

import numpy as np

from ._atomic import atomic_path
from .errors import InputError

__all__ = ["plot_field", "plot_fields"]

# fields whose natural centre is not 0
_CENTRE = {"J": 1.0, "stretch1": 1.0, "stretch2": 1.0}
_SEQUENTIAL = {"distortion": "viridis", "shear_max": "magma", "von_mises": "magma", "d2min": "magma"}


def _draw(ax, result, name, configuration, fig, cmap=None, title=None):
    if name not in result.fields:
        raise InputError(f"field {name!r} was not computed; present: {', '.join(result.fields)}")
    v = np.asarray(result[name], dtype=float)
    if v.ndim != 1:
        raise InputError(f"field {name!r} is a tensor; plot one of its components (e.g. E11, E12)")
    pos = result.current_positions if configuration == "current" else result.reference_positions
    ok = result.valid & np.isfinite(v)
    if ok.any():
        lo, hi = np.percentile(v[ok], [1.0, 99.0])
    else:
        lo, hi = 0.0, 1.0
    if name in _SEQUENTIAL:
        cm = cmap or _SEQUENTIAL[name]
        vmin, vmax = lo, hi
    else:
        c = _CENTRE.get(name, 0.0)
        r = max(abs(hi - c), abs(c - lo)) or 1e-12
        cm = cmap or "RdBu_r"
        vmin, vmax = c - r, c + r
    if vmax <= vmin:
        vmax = vmin + 1e-12
    if result.mesh is not None and len(result.mesh.triangles):
        import matplotlib.tri as mtri

        tri = result.mesh.triangles
        bad = ~ok[tri].all(axis=1)
        T = mtri.Triangulation(pos[:, 0], pos[:, 1], tri, mask=bad)
        vv = np.where(ok, v, 0.0)  # masked triangles are not drawn; the filler never shows
        art = ax.tripcolor(T, vv, shading="gouraud", cmap=cm, vmin=vmin, vmax=vmax, rasterized=True)
    else:
        n = max(1, ok.sum())
        size = max(0.2, min(20.0, 2.0e4 / n))
        art = ax.scatter(pos[ok, 0], pos[ok, 1], c=v[ok], s=size, cmap=cm, vmin=vmin, vmax=vmax,
                         linewidths=0, rasterized=True)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    bad_count = int((~ok).sum())
    ax.set_title(title or f"{name} ({result.method}, {configuration} configuration"
                 + (f", {bad_count} flagged" if bad_count else "") + ")", fontsize=9)
    fig.colorbar(art, ax=ax, shrink=0.8, label=name)


def plot_field(result, name: str, path_or_file, *, configuration: str = "current", title=None,
               cmap=None, figsize=None, dpi: int = 130):
    """Write a PNG map of scalar field ``name`` of a StrainResult to a path or binary file.

    figsize: inches; by default sized to the aspect ratio of the particle cloud.
    """
    return plot_fields(result, (name,), path_or_file, configuration=configuration, title=title,
                       cmap=cmap, figsize=figsize, dpi=dpi)


def plot_fields(result, names, path_or_file, *, configuration: str = "current", title=None, cmap=None,
                figsize=None, dpi: int = 130):
    """Write a PNG with one panel per scalar field in ``names``."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    if configuration not in ("current", "reference"):
        raise InputError(f"configuration must be 'current' or 'reference', got {configuration!r}")
    names = list(names)
    if not names:
        raise InputError("no field to plot")
    ncols = min(len(names), 2)
    nrows = (len(names) + ncols - 1) // ncols
    pos = result.current_positions if configuration == "current" else result.reference_positions
    span = np.ptp(pos, axis=0) + 1e-300
    aspect = float(np.clip(span[1] / span[0], 0.15, 2.0))
    if figsize is None:
        width = 9.0 if ncols == 1 else 5.5 * ncols
        figsize = (width, (0.85 * width / ncols * aspect + 0.9) * nrows)
    fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
    for k, name in enumerate(names):
        ax = fig.add_subplot(nrows, ncols, k + 1)
        _draw(ax, result, name, configuration, fig, cmap=cmap, title=title if len(names) == 1 else None)
    if hasattr(path_or_file, "write"):
        fig.savefig(path_or_file, format="png")
    else:
        with atomic_path(path_or_file, suffix=".png") as tmp:
            fig.savefig(tmp, format="png")
    return path_or_file


def png_bytes(result, name: str, **kwargs) -> bytes:
    buf = io.BytesIO()
    plot_field(result, name, buf, **kwargs)
    return buf.getvalue()
