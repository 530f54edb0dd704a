"""The web page in a real headless chromium (Debian's package; skipped when it is not installed).

Driven over the DevTools protocol on ``--remote-debugging-pipe`` (no Playwright):
the test puts two real files into the page's file inputs, picks a field,
clicks *Compute strain*, and checks the rendered summary table against the
library's own numbers for the same files, and that the PNG map decoded.
A second test runs the page's ``?demo=1`` mode with ``--dump-dom``; a third opens ``/docs``
with every host name but the local server made unresolvable (no internet), and checks that
Swagger UI rendered the API from files the service serves itself.
"""
from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import time

import pytest

import fem_strain
from fem_strain.benchmark import get_deformation, make_layout
from service_harness import running_server, warm_up

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (.ci/install-browser.sh)")

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--mute-audio"]


class Browser:
    """Minimal CDP client over chromium's pipe (fd 3: commands in, fd 4: replies out, NUL-framed)."""

    def __init__(self, profile, extra_flags=()):
        cmd_r, self._cmd_w = os.pipe()
        self._out_r, out_w = os.pipe()

        def child_fds():  # runs in the child: put the pipe ends on fds 3 and 4
            a, b = os.dup(cmd_r), os.dup(out_w)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen([CHROMIUM, *FLAGS, *extra_flags, f"--user-data-dir={profile}", "--remote-debugging-pipe",
                                      "about:blank"], preexec_fn=child_fds, pass_fds=(3, 4),
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(cmd_r)
        os.close(out_w)
        self._buf = b""
        self._id = 0
        self.session = None

    def send(self, method, params=None, timeout=30.0, session=True):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session and self.session:
            msg["sessionId"] = self.session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                raise TimeoutError(f"no reply to {method}")
            if select.select([self._out_r], [], [], left)[0]:
                chunk = os.read(self._out_r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed the pipe")
                self._buf += chunk

    def open(self, url):
        target = self.send("Target.createTarget", {"url": "about:blank"}, session=False)["targetId"]
        self.session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True},
                                 session=False)["sessionId"]
        self.send("Page.enable")
        self.send("Page.navigate", {"url": url})

    def eval(self, expr):
        r = self.send("Runtime.evaluate", {"expression": expr, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expr, want, timeout=60.0):
        deadline = time.monotonic() + timeout
        value = None
        while time.monotonic() < deadline:
            try:
                value = self.eval(expr)
            except RuntimeError:
                value = None
            if value in want:
                return value
            time.sleep(0.1)
        raise TimeoutError(f"{expr} stayed {value!r}")

    def set_file(self, selector, path):
        root = self.send("DOM.getDocument")["root"]["nodeId"]
        node = self.send("DOM.querySelector", {"nodeId": root, "selector": selector})["nodeId"]
        self.send("DOM.setFileInputFiles", {"nodeId": node, "files": [str(path)]})

    def close(self):
        try:
            self.send("Browser.close", session=False, timeout=5)
        except Exception:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._cmd_w)
        os.close(self._out_r)


@pytest.fixture(scope="module")
def server():
    with running_server() as srv:
        warm_up(srv.url)  # numba's first compile (cold cache) happens here, not under the page's timeout
        yield srv


@pytest.fixture
def browser(tmp_path):
    b = Browser(tmp_path / "profile")
    try:
        yield b
    finally:
        b.close()


@pytest.fixture(scope="module")
def dumps(tmp_path_factory):
    d = tmp_path_factory.mktemp("page")
    L = make_layout("packing", 1500, seed=4)
    x = get_deformation("shear_band")(L.positions)
    ref = fem_strain.Snapshot(L.positions, radius=L.radius)
    cur = fem_strain.Snapshot(x, radius=L.radius)
    fem_strain.write_snapshot(ref, d / "reference.dump")
    fem_strain.write_snapshot(cur, d / "snapshot_0001.dump")
    (d / "broken.dump").write_text("ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\nmany\n")
    return d


ROWS = "JSON.stringify([...document.querySelectorAll('#summary tbody tr')].map(tr => [...tr.children].map(td => td.textContent)))"


def test_upload_two_files_and_see_map_and_table(server, browser, dumps):
    browser.open(server.url + "/")
    browser.wait_for("document.body.dataset.state", {"ready"})
    options = browser.eval("[...document.querySelectorAll('#method option')].map(o => o.value)")
    assert options == [m["name"] for m in fem_strain.describe_methods()]
    browser.set_file("#reference", dumps / "reference.dump")
    browser.set_file("#current", dumps / "snapshot_0001.dump")
    browser.eval("document.getElementById('field').value = 'E12'")
    browser.eval("document.getElementById('submit').click()")
    assert browser.wait_for("document.body.dataset.state", {"done", "error"}) == "done", \
        browser.eval("document.getElementById('status').textContent")
    # the map is a PNG the browser decoded
    assert browser.eval("document.getElementById('map').complete && document.getElementById('map').naturalWidth") > 100
    rows = {r[0]: r[1:] for r in json.loads(browser.eval(ROWS))}
    lib = fem_strain.compute_strain(fem_strain.read_snapshot(dumps / "reference.dump"),
                                    fem_strain.read_snapshot(dumps / "snapshot_0001.dump"),
                                    fields=("E12", "J"), warn=False).summary()
    assert {"E12", "J"} <= set(rows)
    for name in ("E12", "J"):
        count, lo, hi, mean, median, std = rows[name]
        assert int(count) == lib[name]["count"]
        for shown, key in ((lo, "min"), (hi, "max"), (mean, "mean"), (median, "median")):
            assert float(shown) == pytest.approx(lib[name][key], rel=2e-3, abs=1e-12), (name, key)
    title = browser.eval("document.getElementById('result-title').textContent")
    assert "E12" in title and "1500" in title or str(lib["E12"]["count"]) in title


def test_a_bad_file_shows_the_error_message(server, browser, dumps):
    browser.open(server.url + "/")
    browser.wait_for("document.body.dataset.state", {"ready"})
    browser.set_file("#reference", dumps / "broken.dump")
    browser.set_file("#current", dumps / "snapshot_0001.dump")
    browser.eval("document.getElementById('submit').click()")
    assert browser.wait_for("document.body.dataset.state", {"done", "error"}) == "error"
    status = browser.eval("document.getElementById('status').textContent")
    assert status.startswith("422 unreadable_file") and "broken.dump" in status and "line" in status


def test_demo_mode_renders_with_dump_dom(server, tmp_path):
    out = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'p'}", "--virtual-time-budget=30000",
                          "--dump-dom", server.url + "/?demo=1"], capture_output=True, timeout=120, text=True)
    dom = out.stdout
    assert 'data-state="done"' in dom, dom[-2000:]
    for name in ("E12", "J", "distortion"):
        assert f'<tr data-field="{name}">' in dom
    assert 'src="data:image/png;base64,' in dom


# no DNS for anything but the local server: a page that needs a CDN cannot load it
OFFLINE = ["--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1"]


def test_docs_render_offline(server, tmp_path):
    b = Browser(tmp_path / "profile", extra_flags=OFFLINE)
    try:
        b.open(server.url + "/docs")
        # Swagger UI builds one .opblock per operation once its script ran and fetched /openapi.json
        n = b.wait_for("document.querySelectorAll('.opblock').length >= 4 ? 'rendered' : 'waiting'",
                       {"rendered"}, timeout=60)
        assert n == "rendered"
        paths = b.eval("[...document.querySelectorAll('.opblock-summary-path')].map(e => e.textContent)")
        assert "/v1/strain" in "".join(paths) and "/v1/formats" in "".join(paths)
        loaded = b.eval("performance.getEntriesByType('resource').map(e => e.name)")
        assert any(u.endswith("swagger-ui-bundle.js") for u in loaded)
        assert all(u.startswith(server.url) for u in loaded), loaded
    finally:
        b.close()
