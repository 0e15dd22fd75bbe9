"""``SceneAnchor``: the motion that scene-anchored geometry (counting lines and zones) follows, registered against a
reference frame, on windows of a real frame moved as a shaking or panning camera moves them: no drift over a long
stream where chaining the frame-to-frame motion drifts; a fixed camera; a view that leaves the reference; the
snapshot."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from gsdt_core.affine import apply_affine, compose_affine
from gsdt_core.camera_motion import CameraMotion
from gsdt_core.scene_anchor import SceneAnchor
from gsdt_core.training.subsequence import CameraPath, camera_offsets

SAMPLE = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"
SIZE = (512, 384)
CENTRE = np.array([[256.0, 192.0]])  # a point of the first window, in its pixels


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    image = cv2.imread(str(SAMPLE / "img1" / "000039.jpg"))
    assert image is not None and image.shape == (480, 640, 3)
    return image


def windows(frame: np.ndarray, offsets: list[tuple[int, int]]) -> list[np.ndarray]:
    w, h = SIZE
    return [np.ascontiguousarray(frame[y:y + h, x:x + w]) for x, y in offsets]


def follow(images: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Where the first window's ``CENTRE`` is in each window: carried by the anchor's motion, and by the
    frame-to-frame motion chained (``CameraMotion.update``'s); two lists of ``[1, 2]``."""
    camera, anchor = CameraMotion(), SceneAnchor()
    anchored, chained = np.eye(2, 3), np.eye(2, 3)  # the first window's pixels -> this one's
    by_anchor, by_chain = [], []
    for image in images:
        step = camera.update(image, SIZE)
        assert camera.grey is not None
        motion = anchor.update(camera.grey, SIZE[0], step)
        if motion is not None:
            anchored = compose_affine(motion, anchored)
        if step is not None:
            chained = compose_affine(step, chained)
        by_anchor.append(apply_affine(anchored, CENTRE))
        by_chain.append(apply_affine(chained, CENTRE))
    return by_anchor, by_chain


def errors(found: list[np.ndarray], offsets: list[tuple[int, int]]) -> np.ndarray:
    """The largest x or y error of each frame's ``found`` point against where the window's motion put it."""
    x0, y0 = offsets[0]
    truth = [CENTRE - [x - x0, y - y0] for x, y in offsets]
    return np.array([float(np.abs(f - t).max()) for f, t in zip(found, truth, strict=True)])


@pytest.mark.parametrize("path", [CameraPath.SHAKE, CameraPath.PAN])
def test_the_scene_does_not_drift_over_a_long_stream(frame: np.ndarray, path: CameraPath) -> None:
    """400 frames of a camera shaking by up to 16 px each way, or panning to and fro. Measured when this was
    written: anchored at most 3.0 / 0.16 px off (mean 0.28 / 0.09); the frame-to-frame motion chained (which
    leaves out, as noise, motions under 1 px of its 160 px grey copy) 17.5 / 37.7 px off by the end."""
    offsets = camera_offsets(path, 400, (128, 96))
    by_anchor, by_chain = follow(windows(frame, offsets))
    anchored, chained = errors(by_anchor, offsets), errors(by_chain, offsets)
    assert anchored.max() < 4.0 and anchored.mean() < 1.0, (anchored.max(), anchored.mean())
    assert chained[-100:].mean() > 5.0, chained[-100:].mean()  # what the reference is there for


def test_a_fixed_camera_reports_no_motion(frame: np.ndarray) -> None:
    camera, anchor = CameraMotion(), SceneAnchor()
    for image in windows(frame, [(64, 48)] * 10):
        step = camera.update(image, SIZE)
        assert camera.grey is not None and anchor.update(camera.grey, SIZE[0], step) is None


def test_a_view_the_reference_no_longer_shares_starts_again_from_it(frame: np.ndarray) -> None:
    """A flat grey frame cannot be registered: the frame-to-frame motion (none told here) carries on, and it
    becomes the reference; back to the street, the same again, then registered against that frame."""
    camera, anchor = CameraMotion(), SceneAnchor()
    street = windows(frame, [(64, 48), (72, 48)])
    flat = np.full_like(street[0], 128)
    moves = []
    for image in [street[0], flat, street[0], street[1]]:
        step = camera.update(image, SIZE)
        assert camera.grey is not None
        moves.append(anchor.update(camera.grey, SIZE[0], step))
    assert moves[:3] == [None, None, None]
    assert moves[3] is not None and moves[3][:, 2] == pytest.approx([-8.0, 0.0], abs=0.5)


def test_the_anchor_survives_a_snapshot(frame: np.ndarray) -> None:
    images = windows(frame, camera_offsets(CameraPath.SHAKE, 12, (128, 96)))
    camera, anchor = CameraMotion(), SceneAnchor()
    for image in images[:6]:
        camera.update(image, SIZE)
        assert camera.grey is not None
        anchor.update(camera.grey, SIZE[0], None)
    restored = SceneAnchor.from_dict(anchor.to_dict())
    for image in images[6:]:
        camera.update(image, SIZE)
        assert camera.grey is not None
        a, b = anchor.update(camera.grey, SIZE[0], None), restored.update(camera.grey, SIZE[0], None)
        assert (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
    with pytest.raises(ValueError, match="scene anchor"):
        SceneAnchor.from_dict({**anchor.to_dict(), "to_reference": [0.0] * 6})
