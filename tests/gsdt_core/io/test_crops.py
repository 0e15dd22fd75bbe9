"""gsdt_core.io.crops: each track's best view, written when the tracker lets the track go (a real frame)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from gsdt_core.io.crops import BestCrops

FRAME = Path(__file__).resolve().parents[3] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1" / "000001.jpg"


def _close_to(written: Path, expected: np.ndarray) -> bool:
    image = cv2.imread(str(written))
    return image is not None and image.shape == expected.shape and \
        float(np.abs(image.astype(int) - expected.astype(int)).mean()) < 4.0  # JPEG at quality 90


def test_the_highest_scoring_box_is_written_once_the_track_is_let_go(tmp_path: Path) -> None:
    image = cv2.imread(str(FRAME))
    crops = BestCrops(tmp_path / "crops")
    crops.update(1, image, [(1, (100.0, 100.0, 160.0, 260.0), 0.5), (2, (300.0, 50.0, 340.0, 150.0), 0.9)], {1, 2})
    crops.update(2, image, [(1, (110.0, 120.0, 170.0, 280.0), 0.8)], {1, 2})  # track 1's best view now
    crops.update(3, image, [(1, (0.0, 0.0, 50.0, 90.0), 0.6)], {1, 2})  # lower: kept as it was
    assert not any((tmp_path / "crops").iterdir()) and len(crops) == 2  # nothing written while held
    crops.update(4, image, [], {2})  # the tracker let track 1 go
    assert sorted(p.name for p in (tmp_path / "crops").iterdir()) == ["1.jpg"] and len(crops) == 1
    assert _close_to(tmp_path / "crops" / "1.jpg", image[120:280, 110:170])
    crops.close()  # the tracks alive at the end
    assert _close_to(tmp_path / "crops" / "2.jpg", image[50:150, 300:340])
    assert crops.written == 2 and len(crops) == 0


def test_boxes_are_cut_to_the_image_and_slivers_give_no_crop(tmp_path: Path) -> None:
    image = cv2.imread(str(FRAME))
    h, w = image.shape[:2]
    crops = BestCrops(tmp_path)
    crops.update(1, image, [(1, (w - 30.5, h - 60.0, w + 40.0, h + 20.0), 0.7), (2, (10.0, 10.0, 15.0, 200.0), 0.9),
                            (3, (-50.0, -50.0, 4.0, 4.0), 0.9)], set())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["1.jpg"]  # 2 is 5 px wide, 3 lies outside
    assert _close_to(tmp_path / "1.jpg", image[h - 60:h, w - 31:w])
