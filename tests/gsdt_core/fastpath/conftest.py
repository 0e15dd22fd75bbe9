"""Shared fixtures of the fast path's tests: real frames of the bundled TUD-Stadtmitte clip."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

SAMPLE = Path(__file__).resolve().parents[3] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1"


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    files = sorted(SAMPLE.glob("*.jpg"))
    assert len(files) >= 10
    return [cv2.imread(str(p)) for p in files[:10]]
