"""Shared test fixtures: where the project's shared reference material lives."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
# The planner contract's worked vectors, copied from the spec's shared folder so
# that a bare clone tests itself; where that folder sits beside the checkout
# (or NANONAV_SHARED names it), test_vectors_copy_is_the_spec_s checks the copy.
SHARED = Path(os.environ.get("NANONAV_SHARED", ROOT.parent / "shared"))
SPEC_VECTORS = SHARED / "vectors" / "planner_vectors.json"
VECTORS = ROOT / "tests" / "vectors" / "planner_vectors.json"


@pytest.fixture(scope="session")
def planner_vectors() -> dict[str, Any]:
    if not VECTORS.exists():
        pytest.fail(f"planner vectors not found at {VECTORS}")
    return json.loads(VECTORS.read_text())
