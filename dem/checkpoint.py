"""Checkpoints of a ``dem run``: one ``.npz`` holding the engine state and the run's progress.

Layout of ``checkpoint.npz`` (never pickled, ``allow_pickle=False``):

* ``sim:<key>``: each entry of the engine's flat ``Simulation.state_dict()``
  (numpy arrays; Python scalars and strings become 0-d arrays, which
  ``Simulation.from_state_dict`` reads back with ``int()`` / ``float()`` /
  ``str()``);
* ``run_json``: a JSON text with the run's own progress (snapshot index,
  step counts, wall displacement, the metrics so far, ...);
* ``format``: the layout version, ``dem-checkpoint-1``.

The file is written to a temporary name in the same folder, flushed to disk
(``fsync``) and renamed, and the folder is synced after the rename
(:mod:`fem_strain._atomic`): a killed run or a power loss leaves the previous
complete checkpoint or the new one, never an empty file.

Loading validates every array before any kernel can see it
(:func:`validate_state`): required members present, shapes consistent with
the particle count, dtypes, finite values, index arrays (neighbour list,
bonds, materials) within range. A refusal is a ``ReadError`` naming the file
and the member (``dem: error: ...`` on the command line), never a segfault or
a raw ``KeyError``.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from fem_strain import atomic_path
from fem_strain.errors import ReadError

__all__ = ["save_checkpoint", "load_checkpoint", "validate_state", "FORMAT"]

FORMAT = "dem-checkpoint-1"


def save_checkpoint(path, sim_state: dict, run: dict) -> None:
    """Write a flat ``sim_state`` (str -> array/scalar) and ``run`` (JSON-able) atomically."""
    arrays = {}
    for k, v in sim_state.items():
        a = np.asarray(v)
        if a.dtype == object:
            raise ValueError(f"checkpoint entry {k!r} has dtype object (cannot be saved unpickled)")
        arrays[f"sim:{k}"] = a
    arrays["run_json"] = np.array(json.dumps(run, allow_nan=True))
    arrays["format"] = np.array(FORMAT)
    with atomic_path(Path(path), suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:  # a file object: numpy must not append its own suffix
            np.savez(fh, **arrays)


def load_checkpoint(path) -> tuple[dict, dict]:
    """Read a checkpoint: returns ``(sim_state, run)``.  ReadError if missing or unreadable."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            items = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ReadError(f"{path}: no checkpoint (the run never reached its first checkpoint)") from None
    except Exception as e:  # zipfile / format errors
        if not zipfile.is_zipfile(path) or "allow_pickle" in str(e):
            # numpy takes any non-zip file for a pickle and advises ``allow_pickle=``: never shown, never done
            raise ReadError(f"{path}: not an NPZ archive of arrays (a zip of .npy files), so not a checkpoint; "
                            "checkpoints are never pickled") from None
        raise ReadError(f"{path}: not a readable checkpoint ({e})") from e
    fmt = str(items.pop("format", np.array("")))
    if fmt != FORMAT:
        raise ReadError(f"{path}: checkpoint format {fmt!r}, expected {FORMAT!r}")
    try:
        run = json.loads(str(items.pop("run_json")))
    except (KeyError, ValueError) as e:
        raise ReadError(f"{path}: checkpoint without a valid run record ({e})") from e
    if not isinstance(run, dict):
        raise ReadError(f"{path}: member 'run_json' must hold a JSON object, got {type(run).__name__}")
    sim = {k[4:]: v for k, v in items.items() if k.startswith("sim:")}
    validate_state(sim, path)
    return sim, run


class _Bad(Exception):
    pass


def validate_state(sim: dict, path) -> None:
    """Check a checkpoint's engine state (the ``sim:`` members) for everything the kernels index or divide by.

    Raises ReadError ``"<path>: member 'sim:<key>' ..."``. The layout is the one of
    ``Simulation.state_dict()``; members this function does not know are left to it."""
    def bad(key, message):
        return ReadError(f"{path}: member 'sim:{key}' {message}")

    def get(key):
        if key not in sim:
            raise ReadError(f"{path}: member 'sim:{key}' is missing (truncated or hand-edited checkpoint?)")
        return sim[key]

    def array(key, shape, kinds, finite=True, allow_inf=False):
        a = np.asarray(get(key))
        if a.dtype.kind not in kinds:
            raise bad(key, f"has dtype {a.dtype}, expected {'an integer' if kinds == 'iu' else 'a numeric'} array")
        if shape is not None and a.shape != shape:
            raise bad(key, f"has shape {a.shape}, expected {shape}")
        if finite and a.dtype.kind == "f":
            ok = ~np.isnan(a) if allow_inf else np.isfinite(a)
            if not ok.all():
                raise bad(key, f"holds {'NaN' if allow_inf else 'non-finite'} values")
        return a

    def index(key, shape, upper, lower=0):
        a = array(key, shape, "iu")
        if a.size and (int(a.min()) < lower or int(a.max()) >= upper):
            raise bad(key, f"holds indices outside {lower}..{upper - 1} (values {int(a.min())}..{int(a.max())})")
        return a

    def scalar(key, kinds, positive=False):
        a = array(key, (), kinds + "b" if "i" in kinds else kinds)
        if positive and not a > 0:
            raise bad(key, f"must be > 0, got {a.item()!r}")
        return a.item()

    f, i = "fiu", "iu"
    scalar("step", i)
    scalar("time", f)
    scalar("dt", f, positive=True)
    array("gravity", (2,), f)
    scalar("local_damping", f)
    scalar("rolling", "biu")
    scalar("skin", f, positive=True)
    scalar("max_speed", f, positive=True)
    if "softening_slip" in sim:
        scalar("softening_slip", f)
    cap = scalar("cap", i, positive=True)
    if cap > 1 << 20:
        raise bad("cap", f"is an absurd neighbour capacity ({cap})")
    scalar("need_rebuild", "biu")
    scalar("wall_travel", f)
    try:
        from .materials import MaterialTable

        n_mat = len(MaterialTable.from_list(json.loads(str(np.asarray(get("materials"))))))
    except ReadError:
        raise
    except Exception as e:  # JSON or material parameter errors
        raise bad("materials", f"is not a valid material table ({type(e).__name__}: {e})") from None
    ids = array("state/ids", None, i)
    if ids.ndim != 1:
        raise bad("state/ids", f"has shape {ids.shape}, expected (N,)")
    n = ids.shape[0]
    if np.unique(ids).size != n:
        raise bad("state/ids", "holds duplicate particle ids")
    for key in ("pos", "vel"):
        array(f"state/{key}", (n, 2), f)
    array("state/omega", (n,), f)
    radius = array("state/radius", (n,), f)
    if n and not (radius > 0).all():
        raise bad("state/radius", "holds radii <= 0")
    for key in ("mass", "inertia"):  # +inf marks a fixed particle
        a = array(f"state/{key}", (n,), f, allow_inf=True)
        if n and not (a > 0).all():
            raise bad(f"state/{key}", "holds values <= 0")
    index("state/material", (n,), n_mat)
    for key in sim:
        if key.startswith("state/attr:"):
            array(key, (n,), i)
    w = array("walls/p0", None, f).reshape(-1, 2).shape[0] if np.asarray(get("walls/p0")).size % 2 == 0 else None
    if w is None:
        raise bad("walls/p0", f"has shape {np.asarray(sim['walls/p0']).shape}, expected (W, 2)")
    for key in ("p1", "velocity"):
        a = array(f"walls/{key}", None, f)
        if a.size != 2 * w:
            raise bad(f"walls/{key}", f"has {a.size} values, expected {2 * w} (2 per wall)")
    m = index("walls/material", None, n_mat)
    if m.size != w:
        raise bad("walls/material", f"has {m.size} values, expected {w} (one per wall)")
    if np.asarray(get("walls/names")).size != w:
        raise bad("walls/names", f"has {np.asarray(sim['walls/names']).size} names, expected {w}")
    rolling = bool(np.asarray(sim["rolling"]))
    array("xi_w", (n, w), f)
    array("theta_w", (n if rolling else 0, w), f)
    if "nl/start" in sim:
        _validate_neighbours(sim, n, rolling, array, index, bad)
    elif "list_row_of" in sim:
        raise bad("list_row_of", "is present without a neighbour list ('sim:nl/start')")
    if "bonds/bi" in sim:
        bi = index("bonds/bi", None, n)
        b = bi.shape[0]
        bj = index("bonds/bj", (b,), n)
        if b and not (bi < bj).all():
            raise bad("bonds/bj", "must hold the larger particle row of each bond (bi < bj)")
        for key in ("d0", "xi"):
            array(f"bonds/{key}", (b,), f)
        array("bonds/break_x", (b,), f, finite=False)
        array("bonds/break_y", (b,), f, finite=False)
        array("bonds/intact", (b,), "biu")
        array("bonds/break_step", (b,), i)
        array("bonds/break_mode", (b,), i)
    nb = array("broken/step", None, i).shape
    for key, kinds in (("x", "f"), ("y", "f"), ("i_id", i), ("j_id", i)):
        array(f"broken/{key}", nb, kinds, finite=False)
    index("broken/mode", nb, 3, lower=1)


def _validate_neighbours(sim, n, rolling, array, index, bad):
    """The CSR neighbour list (in list rows: ``n_list`` rows, mapped to current rows by ``list_row_of``)."""
    start = array("nl/start", None, "iu")
    if start.ndim != 1 or start.shape[0] < 1:
        raise bad("nl/start", f"has shape {start.shape}, expected (N + 1,)")
    n_list = start.shape[0] - 1
    if "list_row_of" in sim:
        index("list_row_of", (n,), n_list)
    elif n_list != n:
        raise bad("nl/start", f"has {n_list + 1} entries, expected {n + 1} (one more than the particles)")
    pj = array("nl/pj", None, "iu")
    p = pj.shape[0]
    if pj.ndim != 1 or int(start[0]) != 0 or int(start[-1]) != p or (np.diff(start) < 0).any():
        raise bad("nl/start", f"is not a valid CSR index over the {p} pairs of 'sim:nl/pj' "
                              "(must start at 0, never decrease and end at the pair count)")
    index("nl/pj", (p,), n_list)
    rev_start = array("nl/rev_start", (n_list + 1,), "iu")
    if int(rev_start[0]) != 0 or int(rev_start[-1]) != p or (np.diff(rev_start) < 0).any():
        raise bad("nl/rev_start", f"is not a valid CSR index over the {p} pairs")
    index("nl/rev_k", (p,), p)
    array("nl/xi", (p,), "f")
    array("nl/theta", (p if rolling else 0,), "f")
    if "nl/slip" in sim:   # slip softening (absent in older checkpoints)
        slip = array("nl/slip", None, "f")
        if slip.shape not in ((0,), (p,)):
            raise bad("nl/slip", f"has shape {slip.shape}, expected ({p},) or (0,)")
    array("nl/pos_ref", (n_list, 2), "f")
    near = array("nl/near", None, "biu")
    if near.shape not in ((n_list,), (n,)):
        raise bad("nl/near", f"has shape {near.shape}, expected ({n_list},)")
