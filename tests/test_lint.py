"""ruff (configured in pyproject.toml) finds nothing in the tree: part of the README's test command, so of CI."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_check_is_clean():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise", "."],
                          cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0 and "No module named ruff" in proc.stderr:
        raise AssertionError("ruff is not installed: pip install -e '.[test]' (ruff is in the test extra)")
    assert proc.returncode == 0, f"ruff check found problems (fix them, or adjust [tool.ruff] in pyproject.toml):\n" \
                                 f"{proc.stdout}{proc.stderr}"
