"""Stale cached machine code after an edit to a jitted helper in another file cannot be loaded
(fem_strain.numba_config.register_package), while an unchanged package still loads from the cache."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

RUN = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, sys.argv[1])
    import inlinepkg.caller as c
    value = float(c.kernel(2.0))
    print(json.dumps({"value": value, "hits": sum(c.kernel.stats.cache_hits.values()),
                      "misses": sum(c.kernel.stats.cache_misses.values())}))
""")


def _make_package(where: Path, helper_value: float) -> None:
    pkg = where / "inlinepkg"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("from pathlib import Path\n"
                                     "from fem_strain.numba_config import register_package\n"
                                     "register_package(Path(__file__).parent)\n")
    (pkg / "helper.py").write_text("import numba\n\n"
                                   "@numba.njit(cache=True, inline='always')\n"
                                   f"def helper(x):\n    return x * {helper_value!r}\n")
    (pkg / "caller.py").write_text("import numba\nfrom .helper import helper\n\n"
                                   "@numba.njit(cache=True)\n"
                                   "def kernel(x):\n    return helper(x) + 1.0\n")


def _run(where: Path) -> dict:
    env_path = str(ROOT)
    proc = subprocess.run([sys.executable, "-c", RUN, str(where)], capture_output=True, text=True, timeout=300,
                          env={**__import__("os").environ, "PYTHONPATH": env_path})
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_an_edit_to_an_inlined_helper_recompiles_its_unchanged_caller(tmp_path):
    _make_package(tmp_path, 10.0)
    first = _run(tmp_path)
    assert first["value"] == 21.0 and first["misses"] == 1
    warm = _run(tmp_path)
    assert warm["value"] == 21.0 and warm["hits"] == 1 and warm["misses"] == 0  # the cache is used
    _make_package(tmp_path, 100.0)  # caller.py is byte-for-byte the same
    edited = _run(tmp_path)
    assert edited["value"] == 201.0 and edited["misses"] == 1


WAIT = "import os, fem_strain; print(os.environ.get('OMP_WAIT_POLICY'), os.environ.get('GOMP_SPINCOUNT'))"


def _wait_settings(**env) -> list[str]:
    base = {k: v for k, v in __import__("os").environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    proc = subprocess.run([sys.executable, "-c", WAIT], capture_output=True, text=True, timeout=120,
                          env={**base, "PYTHONPATH": str(ROOT), **env})
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split()


def test_the_house_wait_policy_is_passive_with_a_bounded_spin_and_a_users_own_policy_wins():
    # nothing set: passive workers that spin 20,000 rounds before they sleep (numba_config.py says why)
    assert _wait_settings() == ["PASSIVE", "20000"]
    # the user's spin count is kept
    assert _wait_settings(GOMP_SPINCOUNT="0") == ["PASSIVE", "0"]
    # the user's own policy: neither is touched (an ACTIVE policy's unbounded spin is not capped behind their back)
    assert _wait_settings(OMP_WAIT_POLICY="ACTIVE") == ["ACTIVE", "None"]
