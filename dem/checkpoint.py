"""Checkpoints of a ``dem run``: one ``.npz`` holding the engine state and the run's progress.

Layout of ``checkpoint.npz`` (never pickled, ``allow_pickle=False``):

* ``sim:<key>``: each entry of the engine's flat ``Simulation.state_dict()``
  (numpy arrays; Python scalars and strings become 0-d arrays, which
  ``Simulation.from_state_dict`` reads back with ``int()`` / ``float()`` /
  ``str()``);
* ``run_json``: a JSON text with the run's own progress (snapshot index,
  step counts, wall displacement, the metrics so far, ...);
* ``format``: the layout version, ``dem-checkpoint-1``.

The file is written to a temporary name in the same folder and renamed, so a
killed run always leaves the previous complete checkpoint.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fem_strain._atomic import atomic_path
from fem_strain.errors import ReadError

__all__ = ["save_checkpoint", "load_checkpoint", "FORMAT"]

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
        raise ReadError(f"{path}: not a readable checkpoint ({e})") from e
    fmt = str(items.pop("format", np.array("")))
    if fmt != FORMAT:
        raise ReadError(f"{path}: checkpoint format {fmt!r}, expected {FORMAT!r}")
    try:
        run = json.loads(str(items.pop("run_json")))
    except (KeyError, ValueError) as e:
        raise ReadError(f"{path}: checkpoint without a valid run record ({e})") from e
    sim = {k[4:]: v for k, v in items.items() if k.startswith("sim:")}
    return sim, run
