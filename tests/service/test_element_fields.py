"""``element_fields`` of POST /v1/strain: per-triangle values only when asked.

Truth: the library's own writers with the same choice (``to_npz`` / ``to_vtu`` /
``npz_arrays`` with ``element=``), the library's checker for the names
(``check_element_fields``), and the closed form of an affine map (every triangle's
J is det A). Default: none (the NPZ keeps ``triangles``, the VTU its triangle cells).
"""
from __future__ import annotations

import io
import json

import numpy as np
import pytest

import fem_strain
from fem_strain.benchmark import make_layout
from service.app import create_app
from service.config import Settings
from service.schemas import StrainForm, element_choice

A = np.array([[1.2, 0.3], [-0.1, 0.9]])


def _csv(points) -> bytes:
    return ("id,x,y\n" + "".join(f"{k},{float(x)!r},{float(y)!r}\n" for k, (x, y) in enumerate(points))).encode()


@pytest.fixture(scope="module")
def pair():
    X = make_layout("jittered", 300, seed=5).positions
    return _csv(X), _csv(X @ A.T)


@pytest.fixture(scope="module")
def library(pair):
    a, b = (fem_strain.read_snapshot(io.BytesIO(t), format="csv") for t in pair)
    return fem_strain.compute_strain(a, b, fields="E12,J", warn=False)


def _post(client, pair, **data):
    return client.post("/v1/strain", files={"reference": ("r.csv", pair[0]), "current": ("c.csv", pair[1])},
                       data={"fields": "E12,J", **data})


def _err(r, status, code, words=()):
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] == code, err
    for w in words:
        assert w in err["message"], err
    return err


def test_the_form_value_means_what_the_library_does():
    assert element_choice(None) == () and element_choice(" ") == ()
    for text in ("false", "none", "no", "0", "off", "null"):
        assert element_choice(text) == (), text
    for text in ("true", "all", "ALL", "1", "yes"):
        assert element_choice(text) is True, text
    assert element_choice(" E12, J ,E12") == fem_strain.result.check_element_fields("E12,J") == ("E12", "J")
    assert StrainForm.model_validate({"element_fields": "area,F"}).element == ("area", "F")
    assert StrainForm.model_validate({}).element == ()
    with pytest.raises(ValueError, match="bogus"):
        StrainForm.model_validate({"element_fields": "J,bogus"})


@pytest.mark.parametrize("streamed", [True, False])
@pytest.mark.parametrize("element", [None, "J", "true", "E12,area"])
def test_npz_holds_the_library_arrays_for_the_same_choice(pair, library, streamed, element):
    from fastapi.testclient import TestClient

    with TestClient(create_app(Settings(stream_responses=streamed))) as client:
        data = {"output": "npz"} if element is None else {"output": "npz", "element_fields": element}
        r = _post(client, pair, **data)
    assert r.status_code == 200, r.text
    assert int(r.headers["content-length"]) == len(r.content)
    got = np.load(io.BytesIO(r.content), allow_pickle=False)
    choice = element_choice(element)
    want = library.npz_arrays(choice)
    via_to_npz = np.load(io.BytesIO(library.to_bytes("npz", element=choice)), allow_pickle=False)
    assert list(got.files) == list(want) == list(via_to_npz.files)
    for name, arr in want.items():
        assert got[name].dtype == arr.dtype and got[name].shape == arr.shape, name
        assert np.array_equal(got[name], arr, equal_nan=arr.dtype.kind == "f"), name
    assert "triangles" in got.files and got["triangles"].dtype == library.mesh.triangles.dtype
    members = {f for f in got.files if f.startswith("element_")}
    if element is None:
        assert members == set()  # nothing per triangle unless asked (the triangles are still there)
    else:
        names = library.element_names(choice)
        assert {f"element_{n}" for n in names} <= members and names
        if "J" in names:
            np.testing.assert_allclose(got["element_J"], np.linalg.det(A), rtol=1e-12)


def test_vtu_cell_data_only_when_asked(pair, library, client, tmp_path):
    import meshio

    for element, cell_names in ((None, set()), ("J", {"J", "flag_inverted"})):
        data = {"output": "vtu"} if element is None else {"output": "vtu", "element_fields": element}
        r = _post(client, pair, **data)
        assert r.status_code == 200, r.text
        assert r.content == library.to_bytes("vtu", element=element_choice(element))
        p = tmp_path / "r.vtu"
        p.write_bytes(r.content)
        m = meshio.read(p)
        assert m.cells[0].type == "triangle" and np.array_equal(m.cells[0].data, library.mesh.triangles)
        assert set(m.cell_data) == cell_names
        if element:
            np.testing.assert_allclose(m.cell_data["J"][0], np.linalg.det(A), rtol=1e-12)


def test_json_elements_only_when_asked(pair, library, client):
    doc = _post(client, pair, output="json").json()
    assert "elements" not in doc
    doc = json.loads(_post(client, pair, output="json", element_fields="J,E12").content)
    el = doc["elements"]
    assert list(el["fields"]) == ["J", "E12"] and el["triangles"] == library.mesh.triangles.tolist()
    np.testing.assert_allclose(el["fields"]["J"], np.linalg.det(A), rtol=1e-12)
    assert el["flags"]["inverted"] == [False] * len(el["triangles"])


def test_refusals_are_clear_and_before_any_work(pair, client):
    _err(_post(client, pair, output="csv", element_fields="J"), 422, "invalid_input", ("csv", "per-element"))
    _err(_post(client, pair, output="csv", element_fields="all"), 422, "invalid_input", ("csv",))
    _err(_post(client, pair, output="npz", element_fields="J,bogus"), 422, "invalid_input",
         ("element_fields", "bogus"))
    _err(_post(client, pair, output="npz", method="fd", element_fields="J"), 422, "invalid_input",
         ("element_fields", "fd"))
    r = _post(client, pair, output="csv", element_fields="none")  # "none" is no element values: fine
    assert r.status_code == 200, r.text
    # a plot draws particle values: element_fields is no option there (the library's unknown-option error)
    r = client.post("/v1/strain/plot", files={"reference": ("r.csv", pair[0]), "current": ("c.csv", pair[1])},
                    data={"element_fields": "J", "output": "json"})
    _err(r, 422, "invalid_input", ("element_fields",))


def test_the_openapi_schema_lists_the_option(client):
    spec = client.get("/openapi.json").json()
    form = spec["paths"]["/v1/strain"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert "per-triangle" in form["properties"]["element_fields"]["description"]
    plot = spec["paths"]["/v1/strain/plot"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert "element_fields" not in plot["properties"]
    assert "elements" in spec["components"]["schemas"]["StrainResponse"]["properties"]


@pytest.mark.parametrize("method", ["fd", "lsq"])
def test_element_values_of_a_method_without_triangles_are_refused_before_any_work(pair, client, monkeypatch,
                                                                                   method):
    # nothing is read, budgeted or computed: the worker's stages are replaced by ones that record a call
    import service.jobs as jobs

    calls = []
    for name in ("_read", "_check_budget", "_compute"):
        monkeypatch.setattr(jobs, name, lambda *a, _name=name, **k: calls.append(_name))
    monkeypatch.setattr(fem_strain, "compute_strain", lambda *a, **k: calls.append("compute_strain"))
    for output in ("npz", "vtu", "json"):
        _err(_post(client, pair, output=output, method=method, element_fields="J"), 422, "invalid_input",
             ("element_fields", method, "no per-triangle values"))
    assert calls == []
    monkeypatch.undo()  # the same request without element_fields is computed
    assert _post(client, pair, output="npz", method=method).status_code == 200
