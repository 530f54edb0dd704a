"""The service's JSON encoder (orjson, service.encode) against the standard library's.

Truth: the standard library's ``json`` on ``tolist()`` with non-finite floats as ``None``
(the encoder the service used before, kept here as the twin); both documents are decoded
and compared value for value, floats by their bits. A float's text must read back to the
same float64 (random bit patterns, subnormals, extremes, -0.0), NaN/inf must be ``null``
and the output strict JSON (no NaN / Infinity tokens).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

import fem_strain
from fem_strain.benchmark import make_layout
from service.encode import array_for_json, dumps, result_json


def _strict(text):
    def no_constants(c):
        raise AssertionError(f"non-JSON constant {c} in the document")

    return json.loads(text, parse_constant=no_constants)


def _finite_or_none(obj):
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _stdlib_document(result, elapsed_s, element=()) -> dict:
    """The response document built the old way: json.dumps over tolist(), NaN -> null."""
    def arr(a):
        a = np.asarray(a)
        if a.ndim == 3:
            a = a.reshape(a.shape[0], -1)
        return a.tolist() if a.dtype.kind in "biu" else a.astype(np.float64).tolist()

    doc = {"n_particles": result.n_particles, "method": result.method,
           "options": json.loads(json.dumps(result.options, default=str)),
           "fields": {n: arr(result[n]) for n in result.fields}, "ids": arr(result.ids),
           "flags": {n: arr(f) for n, f in result.flags.items()}, "valid": arr(result.valid)}
    names = result.element_names(element)
    if names:
        doc["elements"] = {"triangles": result.mesh.triangles.tolist(),
                           "fields": {n: arr(result.element[n]) for n in names},
                           "flags": {n: arr(f) for n, f in result.element_flags.items()}}
    doc.update(summary=result.summary(), warnings=list(result.warnings),
               timings={k: round(float(v), 6) for k, v in result.timings.items()}, elapsed_s=elapsed_s)
    return _finite_or_none(json.loads(json.dumps(_finite_or_none(doc))))


def _same(got, want, where="doc"):
    """Equal structure and values; floats equal to the bit (so -0.0 is not 0.0)."""
    assert type(got) is type(want), (where, got, want)
    if isinstance(want, dict):
        assert list(got) == list(want), where
        for k in want:
            _same(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert len(got) == len(want), where
        if want and all(isinstance(v, float) for v in want) and all(isinstance(v, float) for v in got):
            assert np.array_equal(np.array(got).view(np.int64), np.array(want).view(np.int64)), where
        else:
            for k, (g, w) in enumerate(zip(got, want)):
                _same(g, w, f"{where}[{k}]")
    elif isinstance(want, float):
        assert np.float64(got).view(np.int64) == np.float64(want).view(np.int64), (where, got, want)
    else:
        assert got == want, (where, got, want)


def _body(pieces) -> bytes:
    return b"".join(bytes(p) for p in pieces.pieces)


@pytest.fixture(scope="module")
def flagged_result():
    # lsq, one particle far from every other: too few neighbours -> NaN values, flagged
    X = make_layout("jittered", 300, seed=4).positions
    X = np.vstack([X, [[50.0, 50.0]]])
    a = fem_strain.Snapshot(X)
    b = fem_strain.Snapshot(X + 0.01 * np.sin(3 * X))
    return fem_strain.compute_strain(a, b, "lsq", fields="E,J,E12,rotation", warn=False)


@pytest.fixture(scope="module")
def fem_result():
    X = make_layout("jittered", 400, seed=2).positions
    a = fem_strain.Snapshot(X, attrs={"layer": (X[:, 1] * 4).astype(np.int64)})
    b = fem_strain.Snapshot(X @ np.array([[1.2, 0.3], [-0.1, 0.9]]).T + 0.002 * np.sin(9 * X))
    return fem_strain.compute_strain(a, b, fields="F,E,J,E12,distortion", warn=False)


def test_the_result_document_parses_equal_to_the_standard_library_encoding(flagged_result, fem_result):
    for result in (flagged_result, fem_result):
        got = _strict(_body(result_json(result, elapsed_s_fn=lambda: 0.123456789)))
        want = _stdlib_document(result, 0.123457)
        _same(got, want)
        assert "elements" not in got  # per-triangle values only when asked
    got = _strict(_body(result_json(flagged_result, elapsed_s_fn=lambda: 0.0)))
    assert not flagged_result.valid[-1] and got["fields"]["J"][-1] is None and got["fields"]["E"][-1] == [None] * 4
    assert got["flags"]["too_few_neighbours"][-1] is True and got["valid"][-1] is False


@pytest.mark.parametrize("element", [True, "J", ("E12", "F", "area")])
def test_element_values_in_the_json_document(fem_result, element):
    got = _strict(_body(result_json(fem_result, elapsed_s_fn=lambda: 0.0, element=element)))
    _same(got, _stdlib_document(fem_result, 0.0, element))
    el = got["elements"]
    names = fem_result.element_names(element)
    assert list(el["fields"]) == list(names) and names
    assert np.array_equal(np.array(el["triangles"]), fem_result.mesh.triangles)
    # the values belong to the triangles: J of each triangle is the area ratio of its two configurations
    if "J" in names:
        t = fem_result.mesh.triangles

        def area(p):
            a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
            return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))

        np.testing.assert_allclose(el["fields"]["J"], area(fem_result.current_positions)
                                   / area(fem_result.reference_positions), rtol=1e-10)


def test_floats_round_trip_to_the_bit():
    rng = np.random.default_rng(11)
    bits = rng.integers(0, 2**63, 20_000, dtype=np.uint64) | (rng.integers(0, 2, 20_000, dtype=np.uint64) << 63)
    values = bits.view(np.float64)
    values = values[np.isfinite(values)]
    special = np.array([0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1.7976931348623157e308,
                        -1.7976931348623157e308, 0.1, 1 / 3, 1e16, 1e-7, 123456789012345680.0, 2.0**53 + 2])
    values = np.concatenate([values, special, rng.random(1000), rng.normal(size=1000) * 1e-12])
    for a in (values, values.reshape(-1, 1)[: len(values) // 4 * 4].reshape(-1, 2, 2)):
        text = dumps(array_for_json(a))
        back = np.array(_strict(text), dtype=np.float64).reshape(a.shape)
        assert np.array_equal(back.view(np.int64), a.view(np.int64))
    f32 = np.float32([0.1, 1 / 3, 3e38])  # encoded as the float64 they are, as the writers do
    assert np.array_equal(np.array(_strict(dumps(array_for_json(f32)))), f32.astype(np.float64))


def test_non_finite_values_are_null_and_other_types_are_plain():
    a = np.array([1.5, np.nan, np.inf, -np.inf, -0.0])
    assert _strict(dumps(array_for_json(a))) == [1.5, None, None, None, -0.0]
    strided = np.arange(12.0).reshape(3, 4)[:, ::2]  # not contiguous
    assert _strict(dumps({"s": strided, "i": np.int32([1, 2])[::-1], "b": np.array([True, False]),
                          "n": np.float64("nan"), "k": np.int64(7), "t": ("a", 2), 3: "x", "o": object}))[
        "s"] == [[0.0, 2.0], [4.0, 6.0], [8.0, 10.0]]
    doc = _strict(dumps({"i": np.int32([1, 2])[::-1], "n": float("nan"), "k": np.int64(7), 3: "x"}))
    assert doc == {"i": [2, 1], "n": None, "k": 7, "3": "x"}
    assert isinstance(_strict(dumps({"o": object()}))["o"], str)


def test_error_bodies_use_the_one_json_encoder():
    # numpy values, a NaN and non-ASCII text in an error's detail: the stdlib encoder behind starlette's
    # JSONResponse raised on the first two (a 500 instead of the error); both error paths give one body
    import asyncio

    from service.encode import dumps
    from service.errors import error_response, send_error

    detail = {"n": np.int64(3), "limit": np.float64("nan"), "file": "référence.csv", "shape": np.array([2, 3])}
    expected = {"error": {"code": "invalid_input", "message": "bad é", "detail":
                          {"n": 3, "limit": None, "file": "référence.csv", "shape": [2, 3]}}}
    body = error_response(422, "invalid_input", "bad é", detail).body
    assert json.loads(body) == expected and body == dumps(expected)
    sent = []

    async def send(message):
        sent.append(message)

    asyncio.run(send_error(send, 422, "invalid_input", "bad é", detail))
    assert sent[1]["body"] == body
    assert dict(sent[0]["headers"])[b"content-length"] == str(len(body)).encode()
