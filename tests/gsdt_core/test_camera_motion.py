"""Camera-motion estimation on real frames moved by a known amount: a pan (crops of a bundled frame), a turn,
the resized copy the service hands the step, a flat image, a change of frame size, its snapshot, and a group of
people walking one way (crops of the bundled frame's people) with their boxes left out of the fit."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from clips import people_of, walking_past

from gsdt_core.camera_motion import EXCLUDE_MARGIN, MOTION_WIDTH, CameraMotion, exclusion_mask
from gsdt_core.letterbox import prepare_frame

SAMPLE = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1"


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    image = cv2.imread(str(SAMPLE / "000001.jpg"))
    assert image is not None
    return image  # [480, 640, 3] BGR


def _crop(image: np.ndarray, x: int, y: int) -> np.ndarray:
    return np.ascontiguousarray(image[y:y + 384, x:x + 512])


@pytest.mark.parametrize("dx, dy", [(24, 0), (-17, 9), (40, -30)])
def test_a_pan_is_measured_in_the_frames_pixels(frame: np.ndarray, dx: int, dy: int) -> None:
    """The camera turns right by dx, down by dy: what was at (x, y) is now at (x - dx, y - dy)."""
    motion = CameraMotion()
    assert motion.update(_crop(frame, 64, 48), (512, 384)) is None  # the first frame: nothing to compare
    affine = motion.update(_crop(frame, 64 + dx, 48 + dy), (512, 384))
    assert affine is not None and affine.shape == (2, 3)
    np.testing.assert_allclose(affine[:, :2], np.eye(2), atol=0.01)
    np.testing.assert_allclose(affine[:, 2], [-dx, -dy], atol=1.0)


def test_a_turn_of_the_camera_is_measured(frame: np.ndarray) -> None:
    turn = cv2.getRotationMatrix2D((320.0, 240.0), 3.0, 1.0)  # 3 degrees anticlockwise about the centre
    turned = cv2.warpAffine(frame, turn, (640, 480), borderMode=cv2.BORDER_REFLECT)
    motion = CameraMotion()
    motion.update(frame, (640, 480))
    affine = motion.update(turned, (640, 480))
    assert affine is not None
    angle = np.degrees(np.arctan2(affine[1, 0], affine[0, 0]))
    assert angle == pytest.approx(-3.0, abs=0.3)  # image y points down: OpenCV's +3 is -3 here
    for point in ([100.0, 100.0], [500.0, 400.0]):
        np.testing.assert_allclose(affine @ [*point, 1.0], turn @ [*point, 1.0], atol=2.0)


def test_the_resized_rgb_copy_gives_the_motion_of_the_frame(frame: np.ndarray) -> None:
    """The service hands the step its frame resized for the network (``PreparedFrame.rgb``): the same motion."""
    a, b = _crop(frame, 64, 48), _crop(frame, 84, 40)
    from_bgr, from_rgb = CameraMotion(), CameraMotion()
    from_bgr.update(a, (512, 384))
    from_rgb.update(prepare_frame(a, 768, 576).rgb, (512, 384), rgb=True)
    bgr = from_bgr.update(b, (512, 384))
    rgb = from_rgb.update(prepare_frame(b, 768, 576).rgb, (512, 384), rgb=True)
    assert bgr is not None and rgb is not None
    np.testing.assert_allclose(rgb, bgr, atol=0.5)
    np.testing.assert_allclose(rgb[:, 2], [-20, 8], atol=1.0)


def test_a_fixed_camera_reports_no_motion() -> None:
    """Consecutive frames of the bundled (fixed) camera: the fit's noise is under MIN_MOTION, so nothing moves."""
    motion = CameraMotion()
    frames = [cv2.imread(str(SAMPLE / f"{i:06d}.jpg")) for i in range(1, 11)]
    assert [motion.update(f, (640, 480)) for f in frames] == [None] * 10


def test_no_motion_where_it_cannot_be_told(frame: np.ndarray) -> None:
    motion = CameraMotion()
    flat = np.full((480, 640, 3), 128, dtype=np.uint8)
    motion.update(flat, (640, 480))
    assert motion.update(flat, (640, 480)) is None  # no corners to follow
    motion.update(frame, (640, 480))
    small, moved = np.ascontiguousarray(frame[:240, :320]), np.ascontiguousarray(frame[10:250, 20:340])
    assert motion.update(small, (320, 240)) is None  # another frame size: a new start
    assert motion.update(moved, (320, 240)) is not None
    motion.reset()
    assert motion.update(small, (320, 240)) is None


def test_the_snapshot_carries_the_previous_frame(frame: np.ndarray) -> None:
    motion = CameraMotion()
    motion.update(_crop(frame, 64, 48), (512, 384))
    blob = motion.to_dict()
    assert blob["width"] == MOTION_WIDTH and blob["frame_size"] == [512, 384]
    restored = CameraMotion.from_dict(blob)
    nxt = _crop(frame, 70, 50)
    np.testing.assert_array_equal(restored.update(nxt, (512, 384)), motion.update(nxt, (512, 384)))
    assert CameraMotion.from_dict(CameraMotion().to_dict()).update(nxt, (512, 384)) is None
    with pytest.raises(ValueError, match="camera-motion estimate is damaged"):
        CameraMotion.from_dict({**blob, "previous": {"shape": [3, 3], "data": b"12"}})
    with pytest.raises(ValueError, match="width must be in 32..1920"):
        CameraMotion(8)


@pytest.mark.parametrize("count", [6, 9])
def test_people_walking_one_way_past_a_fixed_camera_are_not_a_pan(frame: np.ndarray, count: int) -> None:
    """Six (nine) people walk right, 6 px a frame, across a fixed camera's view (frame 39 of the bundled clip).
    Their corners are a large share of the image's, and without their boxes the fit follows them part of the way
    (a pan of a few px that the tracks would be moved by); with the boxes of the previous frame's people left out,
    nothing moves. (Nine, packed in a row, still read as a 2 px pan once in 7 frame pairs with a 1 px margin
    around the boxes: the corners just beside them.)"""
    people = people_of(frame)
    assert len(people) == 6
    background = cv2.imread(str(SAMPLE / "000039.jpg"))
    scenes = [walking_past(background, people, 6 * k, count) for k in range(8)]
    seen, blind = CameraMotion(), CameraMotion()
    with_boxes, without = [], []
    previous = None
    for image, boxes in scenes:
        with_boxes.append(seen.update(image, (640, 480), exclude=previous))
        without.append(blind.update(image, (640, 480)))
        previous = boxes
    assert with_boxes == [None] * 8
    assert any(affine is not None and abs(affine[0, 2]) > 1.0 for affine in without)


def test_where_standing_still_explains_the_corners_no_motion_is_reported(frame: np.ndarray) -> None:
    """The six walkers with no boxes to leave out: the background's corners did not move, and the fit that
    follows the walkers part of the way explains hardly more of them than no motion does; measured when this was
    written, a pan on 7 of 7 frame pairs without that check, on 1 with it."""
    people = people_of(frame)
    background = cv2.imread(str(SAMPLE / "000039.jpg"))
    motion = CameraMotion()
    reported = [motion.update(walking_past(background, people, 6 * k)[0], (640, 480)) for k in range(8)]
    assert sum(affine is not None for affine in reported) <= 1


def test_a_pan_is_measured_with_people_walking_against_it(frame: np.ndarray) -> None:
    """The camera turns right 8 px a frame while the six people walk right 6 px a frame: their boxes left out,
    the pan is what is measured; with every pixel left out, all of the image's corners are taken (the same)."""
    people = people_of(frame)
    wide = cv2.copyMakeBorder(cv2.imread(str(SAMPLE / "000039.jpg")), 0, 0, 0, 80, cv2.BORDER_REFLECT)
    motion, everywhere = CameraMotion(), CameraMotion()
    previous = None
    for k in range(5):
        view = np.ascontiguousarray(wide[:, 8 * k:8 * k + 640])
        image, boxes = walking_past(view, people, 6 * k)
        affine = motion.update(image, (640, 480), exclude=previous)
        whole = everywhere.update(image, (640, 480), exclude=np.array([[0.0, 0.0, 640.0, 480.0]]))
        previous = boxes
        if k == 0:
            assert affine is None and whole is None
            continue
        assert affine is not None and whole is not None
        np.testing.assert_allclose(affine[:, 2], [-8, 0], atol=1.0)
        np.testing.assert_allclose(whole[:, 2], [-8, 0], atol=1.0)


def test_the_exclusion_mask_covers_the_boxes_at_the_grey_copys_scale() -> None:
    assert exclusion_mask((120, 160), np.zeros((0, 4)), 4.0) is None
    mask = exclusion_mask((120, 160), np.array([[40.0, 40.0, 80.0, 100.0], [600.0, -20.0, 700.0, 30.0]]), 4.0)
    assert mask is not None and mask.shape == (120, 160) and mask.dtype == np.uint8
    m = EXCLUDE_MARGIN
    assert (mask[10 - m:25 + m, 10 - m:20 + m] == 0).all()  # the first box, / 4, widened by the margin
    assert mask[10 - m - 1, 15] == 255 and mask[15, 20 + m] == 255
    assert (mask[:8 + m, 150 - m:] == 0).all()  # the second, cut to the image
    assert mask[60, 100] == 255 and int((mask == 0).sum()) == (15 + 2 * m) * (10 + 2 * m) + (8 + m) * (10 + m)
