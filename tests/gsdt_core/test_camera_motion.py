"""Camera-motion estimation on real frames moved by a known amount: a pan (crops of a bundled frame), a turn,
the resized copy the service hands the step, a flat image, a change of frame size, and its snapshot."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from gsdt_core.camera_motion import MOTION_WIDTH, CameraMotion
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
