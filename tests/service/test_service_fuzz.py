"""Fuzz: random and mutated uploads in every format never produce a 500.

Whatever the bytes, the service must answer 200 (a valid file after all), 413,
415 or 422, always with the one error shape; a 500 would mean a parser or
compute error escaped as a bug instead of a message to the user.
"""
from __future__ import annotations

import gzip

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fem_strain
from service.config import Settings

SUFFIXES = [".dump", ".csv", ".npz", ".vtu", ".vtk", ".csv.gz"]
OK = {200, 413, 415, 422}


@pytest.fixture(scope="module")
def service_settings():  # the shared `client` (tests/service/conftest.py) with these limits
    return Settings(max_upload_bytes=1024 * 1024, max_particles=5000, max_jobs=2)


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    """{suffix: (reference bytes, current bytes)}: 40 particles written by the library's writers."""
    d = tmp_path_factory.mktemp("fuzz")
    rng = np.random.default_rng(0)
    X = np.column_stack([np.repeat(np.arange(8.0), 5), np.tile(np.arange(5.0), 8)]) + rng.uniform(-.2, .2, (40, 2))
    ref = fem_strain.Snapshot(X, ids=np.arange(1, 41), radius=np.full(40, 0.4))
    cur = fem_strain.Snapshot(X * [1.1, 0.95], ids=np.arange(1, 41), radius=np.full(40, 0.4))
    out = {}
    for suf in SUFFIXES:
        pair = []
        for name, snap in (("ref", ref), ("cur", cur)):
            p = d / f"{name}{suf}"
            fem_strain.write_snapshot(snap, p)
            pair.append(p.read_bytes())
        out[suf] = tuple(pair)
    return out


def _check(r):
    assert r.status_code in OK, (r.status_code, r.text[:500])
    if r.status_code != 200:
        e = r.json()["error"]
        assert set(e) == {"code", "message", "detail"} and e["message"]


def _post(client, suf, data, good, which):
    ref, cur = (data, good[1]) if which == "reference" else (good[0], data)
    return client.post("/v1/strain", files={"reference": ("r" + suf, ref), "current": ("c" + suf, cur)},
                       data={"fields": "E12,J"})


mutation = st.tuples(st.sampled_from(["flip", "delete", "insert", "truncate", "dup"]),
                     st.floats(0, 1, allow_nan=False), st.integers(0, 255), st.integers(1, 64))


def _mutate(data: bytes, ops) -> bytes:
    b = bytearray(data)
    for op, where, byte, length in ops:
        if not b:
            break
        i = min(int(where * len(b)), len(b) - 1)
        if op == "flip":
            b[i] ^= 1 << (byte % 8)
        elif op == "delete":
            del b[i:i + length]
        elif op == "insert":
            b[i:i] = bytes([byte]) * length
        elif op == "truncate":
            del b[i:]
        else:
            b[i:i] = b[i:i + length]
    return bytes(b)


FUZZ = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture],
                derandomize=True)


@pytest.mark.parametrize("suf", SUFFIXES)
@FUZZ
@given(data=st.binary(max_size=3000), which=st.sampled_from(["reference", "current"]))
def test_random_bytes_never_500(client, valid, suf, data, which):
    _check(_post(client, suf, data, valid[suf], which))


@pytest.mark.parametrize("suf", SUFFIXES)
@FUZZ
@given(ops=st.lists(mutation, min_size=1, max_size=6), which=st.sampled_from(["reference", "current"]))
def test_mutated_files_never_500(client, valid, suf, ops, which):
    src = valid[suf][0 if which == "reference" else 1]
    if suf.endswith(".gz"):  # mutate the text inside the gzip too, not only the compressed stream
        src = gzip.compress(_mutate(gzip.decompress(src), ops[:1]))
    _check(_post(client, suf, _mutate(src, ops), valid[suf], which))


@FUZZ
@given(text=st.text(alphabet="0123456789.-+eEnaifNI, \n#", max_size=600))
def test_numeric_garbage_csv_never_500(client, valid, text):
    data = b"id,x,y\n" + text.encode()
    _check(_post(client, ".csv", data, valid[".csv"], "current"))


OPTION_VALUES = st.one_of(
    st.sampled_from(["0", "-1", "1", "3", "2.5", "1e308", "-1e308", "1e-308", "nan", "inf", "-inf", "1e9",
                     "true", "no", "", "none", "x", "1,2", "0x0", "2x2", "3x3", "100000x100000", "ppr", "l2"]),
    st.text(max_size=12),
)
OPTIONS = [(m["name"], o["name"]) for m in fem_strain.describe_methods() for o in m["options"]]


@pytest.mark.parametrize("method,option", OPTIONS)
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture],
          derandomize=True)
@given(value=OPTION_VALUES)
def test_option_values_never_500(client, valid, method, option, value):
    ref, cur = valid[".csv"]
    r = client.post("/v1/strain", files={"reference": ("r.csv", ref), "current": ("c.csv", cur)},
                    data={"method": method, "fields": "J", option: value})
    _check(r)


def test_a_grid_too_large_for_memory_is_413_not_500(client, valid):
    ref, cur = valid[".csv"]
    r = client.post("/v1/strain", files={"reference": ("r.csv", ref), "current": ("c.csv", cur)},
                    data={"method": "fd", "fields": "J", "grid_shape": "100000x100000"})
    assert r.status_code in (413, 422), r.text
    assert r.json()["error"]["code"] in ("job_too_large", "invalid_input")
