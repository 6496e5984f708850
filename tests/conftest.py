"""Shared test fixtures: where the project's shared reference material lives."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
# The shared folder sits beside the checkout; NANONAV_SHARED overrides it.
SHARED = Path(os.environ.get("NANONAV_SHARED", ROOT.parent / "shared"))
VECTORS = SHARED / "vectors" / "planner_vectors.json"


@pytest.fixture(scope="session")
def planner_vectors() -> dict[str, Any]:
    if not VECTORS.exists():
        pytest.fail(f"planner vectors not found at {VECTORS} (set NANONAV_SHARED)")
    return json.loads(VECTORS.read_text())
