"""Fixtures for the training tests: the development data and a painted copy of real TUD-Stadtmitte frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[3]
SHARED_DATA = REPO.parent / "shared" / "data"
TUD = SHARED_DATA / "TUD-Stadtmitte"
MOT17_MINI = SHARED_DATA / "MOT17-mini" / "train"

# Painted boxes x1, y1, x2, y2 (pixels, [x1, x2) x [y1, y2)) of frames 1..3: one box moving right and down.
PAINTED_BOXES = np.array(
    [[200, 100, 260, 260], [224, 108, 284, 268], [248, 116, 308, 276]], dtype=np.float32
)
MAGENTA_BGR = (255, 0, 255)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not (TUD / "seqinfo.ini").is_file() or not MOT17_MINI.is_dir():
        pytest.skip(f"development data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def painted_sequence(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> Path:
    """A MOT15-layout sequence of 3 real TUD frames (PNG, lossless) with one magenta box painted per frame,
    whose ground truth is exactly those boxes (identity 1)."""
    root = tmp_path_factory.mktemp("painted") / "PAINTED"
    (root / "img1").mkdir(parents=True)
    (root / "gt").mkdir()
    rows = []
    for k, (x1, y1, x2, y2) in enumerate(PAINTED_BOXES.astype(int), start=1):
        image = cv2.imread(str(TUD / "img1" / f"{k:06d}.jpg"))
        assert image is not None
        image[y1:y2, x1:x2] = MAGENTA_BGR
        cv2.imwrite(str(root / "img1" / f"{k:06d}.png"), image)
        rows.append(f"{k},1,{x1},{y1},{x2 - x1},{y2 - y1},1,-1,-1,-1")
    (root / "gt" / "gt.txt").write_text("\n".join(rows) + "\n")
    (root / "seqinfo.ini").write_text(
        "[Sequence]\nname=PAINTED\nimDir=img1\nframeRate=25\nseqLength=3\nimWidth=640\nimHeight=480\nimExt=.png\n"
    )
    return root
