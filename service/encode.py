"""Fast JSON encoding of a StrainResult for HTTP (the only JSON writer of results).

Arrays are encoded with the C ``json`` encoder on ``ndarray.tolist()`` (about
10x faster than a pydantic model over 1e5-particle lists), then NaN/Infinity
tokens are turned into ``null``: JSON has no NaN, so a particle without a
value (flagged) comes back as ``null``.

Layout: scalars ``(N,)`` -> ``[v0, v1, ...]``; tensors ``(N, 2, 2)`` -> one
``[T11, T12, T21, T22]`` list per particle (row-major); flags and ``valid`` ->
lists of booleans, all in the order of ``ids``.
"""
from __future__ import annotations

import json

import numpy as np

__all__ = ["json_array", "result_json", "finite_or_null"]


def finite_or_null(obj):
    """A copy of nested dicts/lists with non-finite floats replaced by None (strict JSON)."""
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def json_array(a: np.ndarray) -> str:
    """JSON text of a (N,) or (N, 2, 2) array; non-finite floats become ``null``."""
    a = np.asarray(a)
    if a.ndim == 3:
        a = a.reshape(a.shape[0], -1)
    if a.dtype.kind == "b":
        return json.dumps(a.tolist())
    if a.dtype.kind in "iu":
        return json.dumps(a.astype(np.int64).tolist())
    a = a.astype(np.float64, copy=False)
    text = json.dumps(a.tolist())
    if not np.isfinite(a).all():
        # the C encoder writes NaN / Infinity / -Infinity for non-finite floats; only numbers are in `text`
        text = text.replace("-Infinity", "null").replace("Infinity", "null").replace("NaN", "null")
    return text


def _obj(mapping: dict) -> str:
    return "{" + ",".join(f"{json.dumps(k)}:{v}" for k, v in mapping.items()) + "}"


def result_json(result, *, elapsed_s_fn, extra: dict | None = None) -> bytes:
    """The JSON document of ``result`` (see the module docstring); ``elapsed_s_fn()`` is read last."""
    parts = {
        "n_particles": json.dumps(result.n_particles),
        "method": json.dumps(result.method),
        "options": json.dumps(result.options, default=str),
        "fields": _obj({name: json_array(result[name]) for name in result.fields}),
        "ids": json_array(result.ids),
        "flags": _obj({name: json_array(f) for name, f in result.flags.items()}),
        "valid": json_array(result.valid),
        "summary": json.dumps(finite_or_null(result.summary()), allow_nan=False),
        "warnings": json.dumps(list(result.warnings)),
        "timings": json.dumps({k: round(float(v), 6) for k, v in result.timings.items()}),
    }
    for k, v in (extra or {}).items():
        parts[k] = json.dumps(v, default=str)
    parts["elapsed_s"] = json.dumps(round(float(elapsed_s_fn()), 6))
    return _obj(parts).encode()
