"""Held-out frame ranges as sequences of their own, and their small-people (shrunk) view."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from gsdt_core.io.seqinfo import read_seqinfo
from gsdt_core.training.subsequence import make_subsequence, parse_range_spec


def _gt(seq: Path) -> np.ndarray:
    return np.loadtxt(seq / "gt" / "gt.txt", delimiter=",", ndmin=2)


def test_range_is_renumbered_and_linked(shared_data: Path, tmp_path: Path) -> None:
    src = shared_data / "TUD-Stadtmitte"
    out = make_subsequence(src, 141, 143, tmp_path)
    assert out.name == "TUD-Stadtmitte-141-143" and read_seqinfo(out / "seqinfo.ini").seq_length == 3
    assert (out / "img1" / "000001.jpg").resolve() == (src / "img1" / "000141.jpg").resolve()
    full, cut = _gt(src), _gt(out)
    want = full[(full[:, 0] >= 141) & (full[:, 0] <= 143)].copy()
    want[:, 0] -= 140
    np.testing.assert_allclose(cut, want)


def test_shrunk_view_keeps_boxes_on_the_people(shared_data: Path, tmp_path: Path) -> None:
    src = shared_data / "TUD-Stadtmitte"
    out = make_subsequence(src, 141, 142, tmp_path, shrink=0.5)
    assert out.name == "TUD-Stadtmitte-141-142-x0.5"
    full, small = _gt(src), _gt(out)
    full = full[full[:, 0] == 141]
    small = small[small[:, 0] == 1]
    np.testing.assert_allclose(small[:, 4:6], full[:, 4:6] * 0.5, atol=0.01)  # sizes halve
    image = cv2.imread(str(out / "img1" / "000001.jpg"))
    original = cv2.imread(str(src / "img1" / "000141.jpg"))
    assert image.shape == original.shape  # same canvas size, the frame centred in it
    h, w = original.shape[:2]
    np.testing.assert_allclose(small[:, 2:4], full[:, 2:4] * 0.5 + [w // 4, h // 4], atol=0.01)
    # the pixels inside a shrunk box are the original's, downscaled
    x, y, bw, bh = (int(round(v)) for v in small[0, 2:6])
    ox, oy, obw, obh = (int(round(v)) for v in full[0, 2:6])
    crop = image[y:y + bh, x:x + bw].astype(np.float32)
    ref = cv2.resize(original[oy:oy + obh, ox:ox + obw], (crop.shape[1], crop.shape[0]),
                     interpolation=cv2.INTER_AREA).astype(np.float32)
    assert np.abs(crop - ref).mean() < 12.0
    with pytest.raises(ValueError, match="shrink must be in"):
        make_subsequence(src, 141, 142, tmp_path, shrink=1.5)


def test_range_spec_errors_say_what_is_expected() -> None:
    assert parse_range_spec("a/b:3-7") == (Path("a/b"), 3, 7)
    with pytest.raises(ValueError, match="PATH:FIRST-LAST"):
        parse_range_spec("a/b:x-7")


SAMPLE = Path(__file__).resolve().parents[3] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"


def test_camera_views_are_windows_of_the_frames_with_the_boxes_moved_alike(tmp_path: Path) -> None:
    from gsdt_core.training.subsequence import CameraPath, camera_offsets, make_camera_view

    still = make_camera_view(SAMPLE, 3, 12, tmp_path, "still")
    pan = make_camera_view(SAMPLE, 3, 12, tmp_path, "pan")
    info = read_seqinfo(pan / "seqinfo.ini")
    assert (pan.name, info.seq_length, info.im_width, info.im_height) == ("TUD-Stadtmitte-141-179-3-12-pan", 10,
                                                                          512, 384)
    offsets = camera_offsets(CameraPath.PAN, 10, (128, 96))
    assert offsets[0] == (64, 48) and len(set(offsets)) == 10  # moving every frame
    assert max(abs(a[0] - b[0]) for a, b in zip(offsets, offsets[1:], strict=False)) >= 15
    for k, (x, y) in enumerate(offsets):
        frame = cv2.imread(str(SAMPLE / "img1" / f"{k + 3:06d}.jpg"))
        window = cv2.imread(str(pan / "img1" / f"{k + 1:06d}.jpg"))
        assert window.shape == (384, 512, 3)
        assert np.abs(window.astype(int) - frame[y:y + 384, x:x + 512]).mean() < 3  # JPEG 95 of that window
    src, moved, fixed = _gt(SAMPLE), _gt(pan), _gt(still)
    src = src[(src[:, 0] >= 3) & (src[:, 0] <= 12)]
    whole = src[(src[:, 2] >= 64) & (src[:, 3] >= 48) & (src[:, 2] + src[:, 4] <= 576) & (src[:, 3] + src[:, 5] <= 432)]
    for row in whole:  # a box wholly inside the still window: moved by (64, 48), nothing else changed
        match = fixed[(fixed[:, 0] == row[0] - 2) & (fixed[:, 1] == row[1])]
        np.testing.assert_allclose(match[0, 2:6], row[2:6] - [64, 48, 0, 0], atol=0.01)
    assert len(whole) > 10 and np.all(moved[:, 2] >= 0) and np.all(moved[:, 2] + moved[:, 4] <= 512.01)
    with pytest.raises(ValueError, match="a 800x600 window needs frames at least that large"):
        make_camera_view(SAMPLE, 1, 2, tmp_path, "shake", size=(800, 600))
