"""Shared test set-up.

The test folders mirror the packages (``tests/fem_strain``, ``tests/dem``,
``tests/service``); the house-wide checks (lint, layers, doctests, numba cache)
sit here. The source tree goes first on ``sys.path`` so that ``import
fem_strain`` is the package, never the test folder of the same name (pytest
puts test folders on ``sys.path``).
"""
from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if sys.path[:1] != [str(ROOT)]:
    sys.path.insert(0, str(ROOT))
