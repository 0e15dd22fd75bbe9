"""Where a moving camera's scene is, frame by frame: what keeps a stream's counting lines and zones on the street
rather than on the image (``gsdt_core.counting``).

:class:`~gsdt_core.camera_motion.CameraMotion` tells how the image moved since the previous frame, which is what
the tracks need; chained over a long stream, its small errors and the motions it leaves out as noise (under
``MIN_MOTION``) add up, and a line carried along by them drifts off its door. So each frame is registered
directly against one reference frame (its grey copy, the people tracked in it left out of its corners, as
``CameraMotion`` does), and the motion handed to the counters is the difference of two such registrations: while
the reference stays in view the counters' place has no drift, only the error of the latest registration. Where a
frame cannot be registered against it (the camera turned away from it), the frame-to-frame motion carries the
counters on and that frame becomes the reference.

Per stream with counters and ``camera_motion``: one more grey copy (``MOTION_WIDTH`` pixels wide) in the state
and its snapshot, and one more fit a frame. OpenCV and numpy only.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from gsdt_core.affine import compose_affine, invert_affine
from gsdt_core.camera_motion import corners_of, exclusion_mask, register


class SceneAnchor:
    """One stream's reference frame and how its latest frame maps into it.

    ``update`` takes each frame's grey copy (``CameraMotion.grey``) and returns the motion (a similarity ``[2,
    3]``, the previous frame's original pixels -> this one's) that scene-anchored geometry follows, or None where
    it did not move.
    """

    def __init__(self) -> None:
        self._reference: np.ndarray | None = None  # [h, w] uint8 grey copy
        self._people = np.zeros((0, 4))  # [N, 4] float64 x1, y1, x2, y2 of the people in it, its grey pixels
        self._to_reference = np.eye(2, 3)  # [2, 3] the latest frame's original pixels -> the reference's
        self._corners: np.ndarray | None = None  # the reference's corners, found once (not in the snapshot)

    def update(self, grey: np.ndarray, frame_width: int, step: np.ndarray | None,
               people: np.ndarray | None = None) -> np.ndarray | None:
        """This frame's motion for scene-anchored geometry.

        Args:
            grey: this frame's grey copy ``[h, w]`` uint8, ``w`` pixels of the ``frame_width`` wide original.
            step: the frame-to-frame motion ``CameraMotion.update`` found (previous -> this frame, original
                pixels), None where it told none: what carries on where this frame cannot be registered.
            people: ``[N, 4]`` boxes (original pixels) of the people where they stand in this frame (as near as
                is known before it is tracked), left out of its corners should it become the reference.

        Returns:
            ``[2, 3]`` float64 from the previous frame's pixels to this one's, or None where that is the identity.
        """
        previous_to_reference = self._to_reference
        scale = frame_width / grey.shape[1]  # original pixels per grey pixel
        fit = None
        if self._reference is not None and self._reference.shape == grey.shape:
            if self._corners is None:
                self._corners = corners_of(self._reference, exclusion_mask(grey.shape, self._people, 1.0))
            if self._corners is not None:
                # expected: where the previous frame was, moved by the frame-to-frame step (grey pixels)
                guess = compose_affine(step if step is not None else np.eye(2, 3),
                                       invert_affine(previous_to_reference))
                guess[:, 2] /= scale
                fit = register(self._reference, grey, corners=self._corners, guess=guess)
        if fit is None:  # the first frame, another size, or a view the reference no longer shares: start again
            self._reference = grey.copy()
            self._people = np.zeros((0, 4)) if people is None \
                else np.asarray(people, dtype=np.float64).reshape(-1, 4) / scale
            self._to_reference = np.eye(2, 3)
            self._corners = None
            return step
        reference_to_here, moved = fit
        if moved:
            reference_to_here[:, 2] *= scale  # the translation in original pixels (a fresh array of register's)
            self._to_reference = invert_affine(reference_to_here)
        else:
            self._to_reference = np.eye(2, 3)
        motion = compose_affine(reference_to_here, previous_to_reference)  # previous -> reference -> here
        return None if _is_identity(motion) else motion

    def to_dict(self) -> dict[str, Any]:
        """What a stream's snapshot keeps: the reference's grey copy (raw bytes), its people and the latest map."""
        reference = self._reference
        return {
            "reference": None if reference is None else {"shape": list(reference.shape), "data": reference.tobytes()},
            "people": self._people.ravel().tolist(),
            "to_reference": self._to_reference.ravel().tolist(),
        }

    @classmethod
    def from_dict(cls, blob: Mapping[str, Any]) -> SceneAnchor:
        """The anchor :meth:`to_dict` wrote (raises ValueError for a damaged one)."""
        anchor = cls()
        try:
            reference = blob.get("reference")
            if reference is not None:
                shape = tuple(int(v) for v in reference["shape"])
                anchor._reference = np.frombuffer(reference["data"], dtype=np.uint8).reshape(shape).copy()
            anchor._people = np.array([float(v) for v in blob["people"]], dtype=np.float64).reshape(-1, 4)
            anchor._to_reference = np.array([float(v) for v in blob["to_reference"]], dtype=np.float64).reshape(2, 3)
            invert_affine(anchor._to_reference)  # finite and invertible
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"stream state: the scene anchor is damaged ({exc})") from None
        return anchor


def _is_identity(affine: np.ndarray) -> bool:
    return bool(np.array_equal(affine, np.eye(2, 3)))
