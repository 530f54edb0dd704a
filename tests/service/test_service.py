"""HTTP API of the strain service through FastAPI's TestClient.

Truth: an affine map x = A X + b has F = A everywhere (closed form), and the
service must return exactly what the library computes for the same files
(same arrays, the library's own writers for NPZ/VTU/CSV).
"""
from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile

import numpy as np
import pytest

import fem_strain
from fem_strain.benchmark import make_layout
from service.app import create_app
from service.config import Settings

from naive import green_lagrange  # tests/naive.py

A = np.array([[1.3, 0.4], [-0.2, 0.8]])
B = np.array([0.1, -0.3])
N = 300
SUFFIX = {"lammps-dump": ".dump", "csv": ".csv", "npz": ".npz", "vtu": ".vtu"}


@pytest.fixture(scope="module")
def pair():
    X = make_layout("jittered", N, seed=3).positions[:N]
    ids = np.arange(10, 10 + len(X)) * 3  # non-trivial ids, shuffled in the current file
    ref = fem_strain.Snapshot(X, ids=ids)
    perm = np.random.default_rng(1).permutation(len(X))
    cur = fem_strain.Snapshot((X @ A.T + B)[perm], ids=ids[perm])
    return ref, cur


@pytest.fixture(scope="module")
def files(pair, tmp_path_factory):
    """{format: (reference bytes, current bytes)} written by the library's writers."""
    d = tmp_path_factory.mktemp("snaps")
    out = {}
    for fmt, suf in SUFFIX.items():
        paths = []
        for name, snap in zip(("ref", "cur"), pair):
            p = d / f"{name}{suf}"
            fem_strain.write_snapshot(snap, p)
            paths.append(p.read_bytes())
        out[fmt] = tuple(paths)
    return out


def _post(client, ref, cur, names=("ref.csv", "cur.csv"), url="/v1/strain", headers=None, **data):
    return client.post(url, files={"reference": (names[0], ref), "current": (names[1], cur)}, data=data,
                       headers=headers or {})


def _err(r, status, code):
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "detail"}, body
    assert body["error"]["code"] == code, body
    return body["error"]


def _nan_equal(service_list, library_array):
    got = np.array([np.nan if v is None else v for v in np.ravel(service_list).tolist()], dtype=float) \
        if np.ndim(service_list) == 1 else np.array(
            [[np.nan if v is None else v for v in row] for row in service_list], dtype=float)
    ref = np.asarray(library_array, dtype=float).reshape(got.shape)
    np.testing.assert_array_equal(got, ref)


# ---- results -----------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", list(SUFFIX))
def test_every_format_gives_the_closed_form_strain(client, files, fmt):
    ref, cur = files[fmt]
    suf = SUFFIX[fmt]
    r = _post(client, ref, cur, names=("reference" + suf, "current" + suf))
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["n_particles"] == N and doc["method"] == "fem"
    assert list(doc["fields"]) == list(fem_strain.DEFAULT_FIELDS)
    F = np.array(doc["fields"]["F"], dtype=float)  # tensors: [F11, F12, F21, F22] per particle
    assert F.shape == (N, 4)
    np.testing.assert_allclose(F, np.tile(A.ravel(), (N, 1)), atol=1e-9)
    np.testing.assert_allclose(doc["fields"]["J"], np.linalg.det(A), atol=1e-9)
    E = green_lagrange(A)
    np.testing.assert_allclose(doc["fields"]["E12"], E[0, 1], atol=1e-9)
    assert doc["ids"] == sorted(doc["ids"]) and len(doc["ids"]) == N
    assert set(doc["flags"]) >= {"no_element", "inverted"} and not any(doc["flags"]["inverted"])
    assert doc["summary"]["J"]["count"] == N
    assert doc["elapsed_s"] > 0 and doc["timings"]["total"] > 0


def test_json_equals_the_library_on_the_same_files(client, files):
    ref, cur = files["csv"]
    lib = fem_strain.compute_strain(fem_strain.read_snapshot(io.BytesIO(ref), format="csv"),
                                    fem_strain.read_snapshot(io.BytesIO(cur), format="csv"),
                                    fields="E,J,rotation", recovery="average", warn=False)
    r = _post(client, ref, cur, fields="E,J,rotation", recovery="average")
    doc = r.json()
    assert doc["options"]["recovery"] == "average"
    assert doc["ids"] == lib.ids.tolist()
    for name in ("E", "J", "rotation"):
        _nan_equal(doc["fields"][name], lib[name])
    assert list(doc["fields"]) == ["E", "J", "rotation"]


def test_nan_is_null_in_json(client):
    # lsq with a particle far from every other: too few neighbours -> NaN -> null, flagged
    X = make_layout("jittered", 100, seed=0).positions
    X = np.vstack([X, [[50.0, 50.0]]])
    text = ("id,x,y\n" + "".join(f"{i},{x!r},{y!r}\n" for i, (x, y) in enumerate(X.tolist()))).encode()
    r = _post(client, text, text, method="lsq", fields="J,E")
    assert r.status_code == 200, r.text
    def no_constants(c):
        raise AssertionError(f"non-JSON constant {c} in the response")

    doc = json.loads(r.text, parse_constant=no_constants)  # strict JSON: no NaN / Infinity tokens
    assert doc["fields"]["J"][-1] is None and doc["fields"]["E"][-1] == [None] * 4
    assert doc["valid"][-1] is False and doc["flags"]["too_few_neighbours"][-1] is True
    np.testing.assert_allclose(doc["fields"]["J"][:-1], 1.0, atol=1e-12)  # identity map
    assert doc["warnings"], "the library's warning about flagged particles is passed on"


@pytest.mark.parametrize("output", ["npz", "vtu", "csv"])
def test_binary_outputs_are_the_library_writers(client, files, tmp_path, output):
    ref, cur = files["npz"]
    lib = fem_strain.compute_strain(fem_strain.read_snapshot(io.BytesIO(ref), format="npz"),
                                    fem_strain.read_snapshot(io.BytesIO(cur), format="npz"), fields="E12,J",
                                    warn=False)
    r = _post(client, ref, cur, names=("a.npz", "b.npz"), fields="E12,J", output=output)
    assert r.status_code == 200, r.text
    assert "attachment" in r.headers["content-disposition"]
    if output == "npz":
        assert r.headers["content-type"] == "application/x-npz"
        with np.load(io.BytesIO(r.content), allow_pickle=False) as z:
            np.testing.assert_array_equal(z["ids"], lib.ids)
            np.testing.assert_array_equal(z["J"], lib["J"])
            np.testing.assert_array_equal(z["triangles"], lib.mesh.triangles)
    elif output == "vtu":
        import meshio

        p = tmp_path / "r.vtu"
        p.write_bytes(r.content)
        m = meshio.read(p)
        np.testing.assert_array_equal(m.point_data["J"], lib["J"])
        np.testing.assert_allclose(m.points[:, :2], lib.current_positions)
    else:
        assert r.headers["content-type"].startswith("text/csv")
        assert r.content == lib.to_bytes("csv")


def test_accept_header_negotiation(client, files):
    ref, cur = files["csv"]
    r = _post(client, ref, cur, fields="J", headers={"Accept": "text/html;q=0.9, application/x-npz"})
    assert r.headers["content-type"] == "application/x-npz"
    with np.load(io.BytesIO(r.content), allow_pickle=False) as z:
        np.testing.assert_allclose(z["J"], np.linalg.det(A), atol=1e-9)
    r = _post(client, ref, cur, fields="J", headers={"Accept": "*/*"})
    assert r.headers["content-type"] == "application/json"
    _err(_post(client, ref, cur, fields="J", headers={"Accept": "image/png"}), 406, "not_acceptable")
    # the output field wins over Accept
    r = _post(client, ref, cur, fields="J", output="csv", headers={"Accept": "application/json"})
    assert r.headers["content-type"].startswith("text/csv")
    _err(_post(client, ref, cur, output="xlsx"), 422, "invalid_input")


def test_explicit_format_overrides_the_file_name(client, files):
    ref, cur = files["lammps-dump"]
    r = _post(client, ref, cur, names=("ref.txt", "cur.txt"), format="lammps-dump", fields="J")
    assert r.status_code == 200, r.text
    r = _post(client, files["csv"][0], cur, names=("ref.txt", "cur.txt"), reference_format="csv",
              current_format="lammps-dump", fields="J")
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["fields"]["J"], np.linalg.det(A), atol=1e-9)


def test_plot_png_and_json(client, files):
    ref, cur = files["csv"]
    r = _post(client, ref, cur, url="/v1/strain/plot", field="J")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png" and r.content.startswith(b"\x89PNG\r\n\x1a\n")
    r = _post(client, ref, cur, url="/v1/strain/plot", field="E12", output="json")
    doc = r.json()
    import base64

    assert base64.b64decode(doc["image_png_base64"]).startswith(b"\x89PNG")
    assert doc["field"] == "E12" and "J" in doc["summary"]
    assert doc["summary"]["J"]["mean"] == pytest.approx(np.linalg.det(A), abs=1e-9)
    _err(_post(client, ref, cur, url="/v1/strain/plot", field="E"), 422, "invalid_input")  # a tensor
    _err(_post(client, ref, cur, url="/v1/strain/plot", field="nope"), 422, "invalid_input")
    _err(_post(client, ref, cur, url="/v1/strain/plot", configuration="sideways"), 422, "invalid_input")



def test_plot_colour_options_are_the_library_s(client, files):
    """vmin / vmax / cmap give the PNG the library draws with the same options; bad values are one 422."""
    from fem_strain.plot import png_bytes

    ref, cur = files["csv"]
    opts = {"vmin": "0.9", "vmax": "1.3", "cmap": "viridis"}
    r = _post(client, ref, cur, url="/v1/strain/plot", field="J", **opts)
    assert r.status_code == 200, r.text
    a = fem_strain.read_snapshot(io.BytesIO(ref), format="csv")
    b = fem_strain.read_snapshot(io.BytesIO(cur), format="csv")
    res = fem_strain.compute_strain(a, b, fields=("J",), warn=False)
    assert r.content == png_bytes(res, "J", vmin=0.9, vmax=1.3, cmap="viridis")
    assert r.content != _post(client, ref, cur, url="/v1/strain/plot", field="J").content  # the options count
    for bad, words in (({"vmin": "abc"}, "vmin"), ({"vmax": "nan"}, "vmax must be finite"),
                       ({"vmin": "2", "vmax": "1"}, "vmin must be below vmax"),
                       ({"cmap": "viridiss"}, "unknown colour map 'viridiss'")):
        e = _err(_post(client, ref, cur, url="/v1/strain/plot", field="J", **bad), 422, "invalid_input")
        assert words in e["message"], e

# ---- metadata ----------------------------------------------------------------------------------
def test_formats_methods_health_docs(client):
    names = [f["name"] for f in client.get("/v1/formats").json()["formats"]]
    assert names == [f["name"] for f in fem_strain.formats() if f["can_read"]]
    doc = client.get("/v1/methods").json()
    assert doc["methods"] == json.loads(json.dumps(fem_strain.describe_methods()))
    assert doc["default_fields"] == list(fem_strain.DEFAULT_FIELDS)
    assert doc["fields"]["J"]["kind"] == "scalar" and doc["fields"]["E"]["kind"] == "tensor"
    h = client.get("/healthz").json()
    assert h["status"] == "ok" and h["jobs"]["max"] == 2
    spec = client.get("/openapi.json").json()
    body = spec["paths"]["/v1/strain"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert {"reference", "current", "method", "fields", "output"} <= set(body["properties"])
    assert "recovery" in body["properties"]  # method options, generated from the library
    assert client.get("/docs").status_code == 200
    page = client.get("/")
    assert page.status_code == 200 and 'id="strain-form"' in page.text


# ---- bad input: one error shape, the right status, an actionable message ---------------------------
SQ = b"id,x,y\n0,0,0\n1,1,0\n2,0,1\n3,1,1\n"


def test_unknown_format_is_415(client):
    e = _err(_post(client, b"1 2 3", SQ, names=("ref.pdb", "cur.csv")), 415, "unsupported_format")
    assert "ref.pdb" in e["message"] and "format" in e["message"] and e["detail"]["file"] == "reference"
    _err(_post(client, SQ, SQ, format="pdb"), 415, "unsupported_format")
    e = _err(client.post("/v1/strain", files={"reference": ("r", SQ), "current": ("c.csv", SQ)}), 415,
             "unsupported_format")
    assert "'format' form field" in e["message"]


def test_malformed_file_names_upload_and_line(client):
    bad = b"id,x,y\n0,0,0\n1,1,0\n2,zero,1\n3,1,1\n"
    e = _err(_post(client, SQ, bad, names=("ref.csv", "moved.csv")), 422, "unreadable_file")
    assert "current" in e["message"] and "moved.csv" in e["message"] and "line 4" in e["message"]
    assert e["detail"] == {"file": "current", "filename": "moved.csv"}
    dump = b"ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\n3\nITEM: BOX BOUNDS pp pp pp\n0 1\n0 1\n0 1\n" \
           b"ITEM: ATOMS id x y\n1 0 0\n2 1 oops\n"
    e = _err(_post(client, dump, SQ, names=("ref.dump", "cur.csv")), 422, "unreadable_file")
    assert "ref.dump" in e["message"] and "line" in e["message"]


@pytest.mark.parametrize("ref,cur,data,words", [
    (SQ, b"id,x,y\n0,0,0\n1,1,0\n2,0,1\n4,1,1\n", {}, ["common_only", "only in the reference"]),
    (b"id,x,y\n0,0,0\n1,nan,0\n2,0,1\n3,1,1\n", SQ, {}, ["reference", "NaN", "ids 1"]),
    (b"id,x,y\n0,0,0\n1,1,0\n", b"id,x,y\n0,0,0\n1,1,0\n", {}, ["at least 3"]),
    (b"id,x,y\n0,0,0\n1,1,0\n2,2,0\n3,3,0\n", b"id,x,y\n0,0,0\n1,1,0\n2,2,0\n3,3,0\n", {}, ["collinear"]),
    (SQ, SQ, {"method": "magic"}, ["unknown method", "fem"]),
    (SQ, SQ, {"fields": "J,E13"}, ["unknown field", "E13", "E12"]),
    (SQ, SQ, {"bogus": "1"}, ["unknown option", "bogus", "recovery"]),
    (SQ, SQ, {"alpha": "-1"}, ["alpha", "> 0"]),
    (SQ, SQ, {"recovery": "best"}, ["recovery", "ppr"]),
    (SQ, SQ, {"common_only": "maybe"}, ["common_only"]),
])
def test_bad_input_is_422_with_an_actionable_message(client, ref, cur, data, words):
    r = _post(client, ref, cur, **data)
    e = _err(r, 422, r.json()["error"]["code"])
    assert e["code"] in ("invalid_input", "unreadable_file")
    for w in words:
        assert w in e["message"], (w, e["message"])


def test_common_only_analyses_the_common_particles(client):
    r = _post(client, SQ, b"id,x,y\n0,0,0\n1,1,0\n2,0,1\n4,1,1\n5,2,2\n", common_only="true", fields="J")
    assert r.status_code == 200, r.text
    assert r.json()["ids"] == [0, 1, 2]


def test_missing_and_misused_fields(client):
    e = _err(client.post("/v1/strain", files={"reference": ("r.csv", SQ)}), 422, "missing_field")
    assert "'current'" in e["message"]
    _err(client.post("/v1/strain", data={"reference": "x", "current": "y"}), 422, "missing_field")
    _err(client.post("/v1/strain", json={"reference": "x"}), 422, "missing_field")
    r = client.post("/v1/strain", files=[("reference", ("r.csv", SQ)), ("current", ("c.csv", SQ)),
                                         ("method", (None, "fem")), ("method", (None, "lsq"))])
    assert "given 2 times" in _err(r, 422, "invalid_input")["message"]
    r = client.post("/v1/strain", files=[("reference", ("r.csv", SQ)), ("current", ("c.csv", SQ)),
                                         ("x", ("x.csv", SQ))])
    _err(r, 400, "bad_request")  # a third file: refused by the multipart parser


def test_framework_errors_share_the_shape(make_client):
    app = create_app(Settings())

    @app.get("/test/int")
    async def needs_int(n: int):
        return {"n": n}

    @app.get("/test/boom")
    async def boom():
        raise RuntimeError("secret internal detail")

    c = make_client(app)
    e = _err(c.get("/test/int", params={"n": "x"}), 422, "validation_error")
    assert "n" in e["message"] and isinstance(e["detail"], list)
    _err(c.get("/nowhere"), 404, "not_found")
    _err(c.delete("/healthz"), 405, "method_not_allowed")
    _err(c.get("/v1/strain"), 405, "method_not_allowed")
    e = _err(c.get("/test/boom"), 500, "internal_error")
    assert "secret" not in e["message"]


# ---- safety ------------------------------------------------------------------------------------
def test_vtu_with_dtd_or_entities_is_refused(client, files):
    good = files["vtu"][0].decode("latin-1")
    evil = good.replace("<?xml version=\"1.0\"?>", "", 1) if good.startswith("<?xml") else good
    evil = ('<?xml version="1.0"?>\n<!DOCTYPE lol [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;">]>\n'
            + evil)
    e = _err(_post(client, evil.encode("latin-1"), files["vtu"][1], names=("r.vtu", "c.vtu")), 422,
             "unreadable_file")
    assert "DOCTYPE" in e["message"] and "reference" in e["message"]


def test_npz_with_pickled_objects_is_never_unpickled(client, tmp_path):
    sentinel = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (exec, (f"open({str(sentinel)!r}, 'w').close()",))

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        pos = io.BytesIO()
        np.save(pos, np.zeros((4, 2)))
        z.writestr("positions.npy", pos.getvalue())
        obj = io.BytesIO()
        np.save(obj, np.array([Evil()], dtype=object), allow_pickle=True)
        z.writestr("ids.npy", obj.getvalue())
    e = _err(_post(client, buf.getvalue(), SQ, names=("r.npz", "c.csv")), 422, "unreadable_file")
    assert "r.npz" in e["message"]
    assert not sentinel.exists()


def test_client_file_names_never_become_paths(client, tmp_path, files):
    # a real, readable file on disk named by the client is NOT read: only the uploaded bytes are
    real = tmp_path / "real.csv"
    real.write_bytes(files["csv"][0])
    e = _err(_post(client, b"not,a,table\n", files["csv"][1], names=(str(real), "../../cur.csv")), 422,
             "unreadable_file")
    assert str(real) in e["message"]
    r = _post(client, files["csv"][0], files["csv"][1], names=("../../../etc/ref.csv", "/tmp/cur.csv"),
              fields="J")
    assert r.status_code == 200
    assert not (tmp_path / "etc").exists()


def _open_fds():
    return len(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else 0


def test_temporary_files_are_removed_even_on_failure(client, files, tmp_path, monkeypatch):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    big = files["vtu"][0] * 1  # large enough with the others to roll the multipart spool over to disk
    pad = b"#" + b"x" * (512 * 1024) + b"\n"  # a long comment line (within ReadLimits.max_line_bytes)
    before = _open_fds()
    cases = [
        (files["vtu"][0], files["vtu"][1], ("r.vtu", "c.vtu"), 200),
        (big[: len(big) // 2], files["vtu"][1], ("r.vtu", "c.vtu"), 422),  # truncated XML
        (pad + SQ, SQ, ("r.csv", "c.csv"), 200),
        (pad + b"id,x,y\n0,0,0\n1,one,0\n", SQ, ("r.csv", "c.csv"), 422),
        (files["vtu"][0], b"\x00\xff" * 1000, ("r.vtu", "c.vtu"), 422),
    ]
    for ref, cur, names, status in cases:
        r = _post(client, ref, cur, names=names, fields="J", output="vtu" if status == 200 else "json")
        assert r.status_code == status, r.text
    assert list(tmp.iterdir()) == []
    assert _open_fds() <= before + 1


def test_server_timing_header_lists_the_job_stages(client, files):
    before = ["receive", "parse", "read-reference", "read-current", "budget", "compute"]
    # a streamed body (NPZ) starts when the strain is computed: its encoding is not in the header
    for output, stages_expected in (("csv", before + ["encode"]), ("npz", before)):
        r = _post(client, *files["csv"], fields="J", output=output)
        assert r.status_code == 200
        stages = dict(item.strip().split(";dur=") for item in r.headers["server-timing"].split(","))
        assert list(stages) == stages_expected
        total = sum(float(v) for v in stages.values()) / 1000
        assert 0 < total <= float(r.headers["x-elapsed-seconds"])  # the stages are parts of the elapsed time
