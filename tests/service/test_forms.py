"""The form edge: the in-memory multipart parser against python-multipart (Starlette's parser) on bodies
encoded by httpx, and the pydantic form models as the source of the OpenAPI schema."""
from __future__ import annotations

import asyncio

import httpx
import pytest
from hypothesis import given, settings, strategies as st
from starlette.datastructures import Headers, UploadFile
from starlette.formparsers import MultiPartParser

from service.multipart import FilePart, MultipartError, boundary_of, parse_multipart, receive_body
from service.schemas import PlotForm, StrainForm

# contents with the characters that matter to a multipart parser: CR, LF, dashes, the boundary's letters
_content = st.binary(max_size=300) | st.lists(st.sampled_from([b"\r\n", b"--", b"\r", b"\n", b"-", b"a", b"\x00"]),
                                              max_size=60).map(b"".join)
_name = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7e, exclude_characters='"\\%'), min_size=1,
                max_size=12)


def _encode(fields: dict, files: dict) -> tuple[bytes, str]:
    req = httpx.Request("POST", "http://x/", data=fields, files={k: (fn, data) for k, (fn, data) in files.items()})
    return req.read(), req.headers["content-type"]


def _starlette(body: bytes, ctype: str) -> list:
    async def stream():
        for k in range(0, len(body), 7):  # small pieces: boundaries split across chunks
            yield body[k:k + 7]
        yield b""

    async def run():
        parser = MultiPartParser(Headers({"content-type": ctype}), stream(), max_files=10, max_fields=100)
        form = await parser.parse()
        out = []
        for name, v in form.multi_items():
            out.append((name, (v.filename, await v.read()) if isinstance(v, UploadFile) else v))
        return out

    return asyncio.run(run())


@settings(max_examples=150, deadline=None)
@given(fields=st.dictionaries(_name, st.text(max_size=40), max_size=4),
       files=st.dictionaries(st.sampled_from(["reference", "current"]), st.tuples(_name, _content), min_size=1, max_size=2))
def test_the_parser_agrees_with_python_multipart(fields, files):
    body, ctype = _encode(fields, files)
    ours = [(n, (v.filename, v.data) if isinstance(v, FilePart) else v)
            for n, v in parse_multipart(body, boundary_of(ctype), max_files=10, max_fields=100, max_field_size=1 << 16)]
    assert ours == _starlette(body, ctype)


def test_limits_and_malformed_bodies_are_refused_with_a_message():
    body, ctype = _encode({"a": "1", "b": "2"}, {"reference": ("r.csv", b"x"), "current": ("c.csv", b"y")})
    b = boundary_of(ctype)
    with pytest.raises(MultipartError, match="at most 1"):
        parse_multipart(body, b, max_files=1, max_fields=10, max_field_size=100)
    with pytest.raises(MultipartError, match="too many fields"):
        parse_multipart(body, b, max_files=2, max_fields=1, max_field_size=100)
    long_body, long_type = _encode({"a": "x" * 200}, {"reference": ("r.csv", b"x")})
    with pytest.raises(MultipartError, match="longer than"):
        parse_multipart(long_body, boundary_of(long_type), max_files=2, max_fields=10, max_field_size=100)
    with pytest.raises(MultipartError, match="no multipart boundary"):
        parse_multipart(b"hello", b, max_files=2, max_fields=10, max_field_size=100)
    with pytest.raises(MultipartError, match="no boundary"):
        boundary_of("multipart/form-data")


def test_a_body_of_the_wrong_declared_length_is_refused():
    async def chunks(*parts):
        for p in parts:
            yield p

    assert asyncio.run(receive_body(chunks(b"ab", b"cd"), 4)) == b"abcd"
    assert asyncio.run(receive_body(chunks(b"ab", b"cd"), None)) == b"abcd"
    for declared in (3, 5):
        with pytest.raises(MultipartError, match="declared Content-Length"):
            asyncio.run(receive_body(chunks(b"ab", b"cd"), declared))


def test_the_openapi_form_schema_is_the_models(client):
    spec = client.get("/openapi.json").json()
    for path, model in (("/v1/strain", StrainForm), ("/v1/strain/plot", PlotForm)):
        schema = spec["paths"][path]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
        props = schema["properties"]
        assert schema["required"] == ["reference", "current"]
        assert props["reference"]["format"] == "binary" and props["current"]["format"] == "binary"
        assert set(model.model_fields) <= set(props)
        for name, f in model.model_fields.items():
            assert props[name].get("description") == f.description, name
        assert props["reference_frame"]["type"] == "integer" and props["common_only"]["type"] == "boolean"
        assert props["plane"]["enum"] == ["xy", "xz", "yz"]
        assert "recovery" in props and "cutoff" in props  # method options, from the library
    strain = spec["paths"]["/v1/strain"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert strain["properties"]["output"]["enum"] == ["json", "vtu", "npz", "csv"]
    assert "field" not in strain["properties"]


def test_form_model_values_and_messages():
    f = StrainForm.model_validate({"method": " ", "common_only": "on", "plane": "none", "reference_frame": " -1 ",
                                   "recovery": "ppr", "alpha": "", "columns": "x=pos_x,y=pos_y"})
    assert (f.method, f.common_only, f.plane, f.reference_frame) == ("fem", True, None, -1)
    assert f.options == {"recovery": "ppr", "alpha": None}
    assert f.column_roles == {"x": "pos_x", "y": "pos_y"}
    assert PlotForm.model_validate({}).field == "E12"


@pytest.mark.parametrize("data,words", [
    ({"reference_frame": "first"}, ["reference_frame", "integer frame index"]),
    ({"common_only": "maybe"}, ["common_only", "true or false"]),
    ({"plane": "ab"}, ["plane", "xy"]),
    ({"columns": "q=pos_x"}, ["columns", "q"]),
    ({"output": "xlsx"}, ["output", "npz"]),
])
def test_bad_form_fields_are_422_naming_the_field(client, data, words):
    sq = b"id,x,y\n0,0,0\n1,1,0\n2,0,1\n3,1,1\n"
    r = client.post("/v1/strain", files={"reference": ("r.csv", sq), "current": ("c.csv", sq)}, data=data)
    assert r.status_code == 422, r.text
    e = r.json()["error"]
    assert e["code"] == "invalid_input" and e["detail"][0]["loc"] == [next(iter(data))]
    for w in words:
        assert w in e["message"], (w, e["message"])
