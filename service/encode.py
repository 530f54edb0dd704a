"""JSON encoding of the service's responses: the one JSON path of results and plots (orjson).

orjson (Apache-2.0 / MIT) encodes numpy arrays natively from their buffers
(``OPT_SERIALIZE_NUMPY``: no ``tolist()``, no Python float per value): at 1e5
particles a float64 array takes about 4 ms against 70 ms for the standard
library's encoder on ``tolist()``, and its floats are the shortest text that
reads back to the same float64 (``tests/service/test_json_encoding.py`` checks
the bits). JSON has no NaN: orjson writes every non-finite float as ``null``,
so a particle without a value (flagged) comes back as ``null``, as documented.

Layout: scalars ``(N,)`` -> ``[v0, v1, ...]``; tensors ``(N, 2, 2)`` -> one
``[T11, T12, T21, T22]`` list per particle (row-major); flags and ``valid`` ->
lists of booleans, all in the order of ``ids``. Per-triangle values only when
asked (``element=``): ``"elements": {"triangles": [[i, j, k], ...], "fields":
{name: [...]}, "flags": {name: [bool]}}``, the triangles' vertices as indices
into ``ids``, the values in the order of the triangles.
"""
from __future__ import annotations

import numpy as np
import orjson

from .stream import BodyPieces

__all__ = ["dumps", "array_for_json", "result_json"]

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def _default(obj):
    # what orjson does not take natively: arrays it refuses (non-contiguous, other dtypes) are
    # made plain; anything else (paths, option objects) is its text, as for the options before
    if isinstance(obj, np.ndarray):
        return array_for_json(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    return str(obj)


def dumps(obj) -> bytes:
    """JSON bytes of ``obj`` (dicts, lists, numbers, numpy arrays and scalars); non-finite floats as
    ``null``; objects JSON has no type for as their ``str``."""
    return orjson.dumps(obj, default=_default, option=_OPTIONS)


def array_for_json(a: np.ndarray) -> np.ndarray:
    """A (N,) or (N, 2, 2) array as orjson encodes it in this API's layout: C-contiguous, tensors as
    (N, 4) rows, integers as int64, other numbers as float64 (a float32's own shortest text would
    not read back as the float64 it stands for), booleans as they are."""
    a = np.asarray(a)
    if a.ndim == 3:
        a = a.reshape(a.shape[0], -1)
    if a.dtype.kind == "b":
        return np.ascontiguousarray(a)
    if a.dtype.kind in "iu":
        return np.ascontiguousarray(a, dtype=np.int64)
    return np.ascontiguousarray(a, dtype=np.float64)


def _elements(result, element) -> dict:
    names = result.element_names(element)
    return {"triangles": array_for_json(result.mesh.triangles),
            "fields": {name: array_for_json(result.element[name]) for name in names},
            "flags": {name: array_for_json(f) for name, f in result.element_flags.items()}}


def result_json(result, *, elapsed_s_fn, extra: dict | None = None, element=()) -> BodyPieces:
    """The JSON document of ``result`` (see the module docstring) as the pieces of one body (the
    document and its last member, ``elapsed_s``, read from ``elapsed_s_fn()`` once the rest is
    encoded, joined without copying the document). ``element``: the per-triangle values to include
    (the writers' ``element=``, :meth:`~fem_strain.StrainResult.element_names`; none by default)."""
    doc = {
        "n_particles": result.n_particles,
        "method": result.method,
        "options": result.options,
        "fields": {name: array_for_json(result[name]) for name in result.fields},
        "ids": array_for_json(result.ids),
        "flags": {name: array_for_json(f) for name, f in result.flags.items()},
        "valid": array_for_json(result.valid),
    }
    if result.element_names(element):
        doc["elements"] = _elements(result, element)
    doc.update({
        "summary": result.summary(),
        "warnings": list(result.warnings),
        "timings": {k: round(float(v), 6) for k, v in result.timings.items()},
    })
    doc.update(extra or {})
    head = dumps(doc)  # ends with the closing brace: the last member goes in before it
    body = BodyPieces()
    body.write(memoryview(head)[:-1])
    body.write(b',"elapsed_s":' + dumps(round(float(elapsed_s_fn()), 6)) + b"}")
    body.finish()
    return body
