"""Camera-motion compensation: how the whole image moved between a stream's previous frame and this one.

A camera that pans, shakes or is carried moves every person in the image at once. The tracks' Kalman states, the
graph's tracklet windows (``s x s`` pixels of the map around each tracklet's last position) and the IoU stage all
assume that people move on their own, slowly; a pan of 20 px a frame puts a person outside their own window and
their predicted box. So, as BoT-SORT does, the image's own motion is estimated and the tracks moved with it before
the frame is matched: corners (Shi-Tomasi) of a small grey copy of the previous frame followed into this one by
pyramidal Lucas-Kanade optical flow, and a similarity (rotation, uniform scale, translation) fitted to them with
RANSAC, so that the people walking in the image, a minority of the corners, are left out as outliers.

Per stream: :class:`CameraMotion` keeps the previous frame's grey copy (``MOTION_WIDTH`` pixels wide, ~19 kB for
4:3) and nothing else; it goes into the stream's snapshot. OpenCV and numpy only.
"""

from __future__ import annotations

import cv2
import numpy as np

MOTION_WIDTH = 160  # the grey copy's width, pixels; its height keeps the frame's aspect
MAX_CORNERS = 200
MIN_POINTS = 8  # corners followed (and RANSAC inliers) below which no motion is reported
MAX_SCALE_CHANGE = 0.2  # a fitted zoom beyond 1 +- this between two frames is taken as a failed fit
RANSAC_THRESHOLD = 1.0  # pixels of the grey copy
# a fit that moves no corner of the grey copy this far is taken as no motion: a fixed camera's estimate is noise
# (TUD-Stadtmitte's: 0.05-0.86 px, mostly a zoom or turn of a few thousandths), and moving its tracks by it only
# adds that noise; a camera this slow (4 px a frame of a 640 px wide frame) stays inside the tracks' own windows
MIN_MOTION = 1.0  # pixels of the grey copy


def grey_copy(image: np.ndarray, rgb: bool, width: int, height: int) -> np.ndarray:
    """``image [H, W, 3]`` uint8 (BGR, or RGB when ``rgb``) -> ``[height, width]`` uint8 grey (INTER_AREA)."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY if rgb else cv2.COLOR_BGR2GRAY)
    if grey.shape != (height, width):
        grey = cv2.resize(grey, (width, height), interpolation=cv2.INTER_AREA)
    return grey


def fit_motion(previous: np.ndarray, current: np.ndarray) -> np.ndarray | None:
    """The similarity ``[2, 3]`` mapping ``previous``'s pixels to ``current``'s (two grey images of one size), or
    None where it cannot be told (a flat image, too few corners followed, a fit beyond ``MAX_SCALE_CHANGE``) or
    where it moves no corner of the image by ``MIN_MOTION`` (a camera that did not move)."""
    corners = cv2.goodFeaturesToTrack(previous, maxCorners=MAX_CORNERS, qualityLevel=0.01, minDistance=6,
                                      blockSize=3)
    if corners is None or len(corners) < MIN_POINTS:
        return None
    moved, status, _ = cv2.calcOpticalFlowPyrLK(previous, current, corners, None,  # type: ignore[call-overload]
                                                 winSize=(21, 21), maxLevel=3)  # None: no initial guess
    followed = status.reshape(-1) == 1
    if int(followed.sum()) < MIN_POINTS:
        return None
    affine, inliers = cv2.estimateAffinePartial2D(corners[followed], moved[followed], method=cv2.RANSAC,
                                                  ransacReprojThreshold=RANSAC_THRESHOLD)
    if affine is None or inliers is None or int(inliers.sum()) < MIN_POINTS:
        return None
    scale = float(np.sqrt(abs(np.linalg.det(affine[:, :2]))))
    if abs(scale - 1.0) > MAX_SCALE_CHANGE:
        return None
    h, w = previous.shape
    corners_xy = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], dtype=np.float64)
    if float(np.abs(corners_xy @ affine.T - corners_xy[:, :2]).max()) < MIN_MOTION:
        return None
    return np.asarray(affine, dtype=np.float64)


class CameraMotion:
    """One stream's camera-motion estimate, frame by frame.

    ``update(image, ...)`` takes each frame (the original BGR frame, or its resized RGB copy: both are read at
    ``MOTION_WIDTH`` pixels wide) and returns the similarity ``[2, 3]`` that maps the previous frame's original
    pixels to this frame's, or None on the first frame, after a change of frame size or where the motion cannot
    be told (then the tracks stay where they are, as without compensation).
    """

    def __init__(self, width: int = MOTION_WIDTH) -> None:
        if not 32 <= width <= 1920:
            raise ValueError(f"camera motion: width must be in 32..1920 pixels, got {width}")
        self.width = int(width)
        self._previous: np.ndarray | None = None  # [h, width] uint8
        self._frame_size: tuple[int, int] | None = None  # the previous frame's original (width, height)

    def reset(self) -> None:
        """Forget the previous frame (the next update reports no motion)."""
        self._previous = None
        self._frame_size = None

    def update(self, image: np.ndarray, frame_size: tuple[int, int], rgb: bool = False) -> np.ndarray | None:
        """This frame's motion from the previous one, in original pixels.

        Args:
            image: ``[H, W, 3]`` uint8, the frame (BGR) or a resized copy of all of it (RGB when ``rgb``).
            frame_size: the original frame's ``(width, height)`` (the pixels of the tracks' boxes).

        Returns:
            ``[2, 3] float64``: ``[x', y'] = A [x, y, 1]`` from the previous frame's pixels to this one's, or None.
        """
        width, height = frame_size
        small = (self.width, max(1, round(height * self.width / width)))
        grey = grey_copy(image, rgb, *small)
        previous, before = self._previous, self._frame_size
        self._previous, self._frame_size = grey, (int(width), int(height))
        if previous is None or before != self._frame_size:
            return None
        affine = fit_motion(previous, grey)
        if affine is None:
            return None
        affine[:, 2] *= width / self.width  # the translation in original pixels (R is scale-free)
        return affine

    def to_dict(self) -> dict[str, object]:
        """What a stream's snapshot keeps: the width and the previous grey copy (raw bytes) with its frame size."""
        previous = self._previous
        return {
            "width": self.width,
            "frame_size": list(self._frame_size) if self._frame_size is not None else None,
            "previous": None if previous is None else {"shape": list(previous.shape), "data": previous.tobytes()},
        }

    @classmethod
    def from_dict(cls, blob: dict[str, object]) -> CameraMotion:
        """The estimator :meth:`to_dict` wrote (raises ValueError for a damaged one)."""
        try:
            motion = cls(int(blob["width"]))  # type: ignore[call-overload]
            previous = blob.get("previous")
            if previous is not None:
                shape = tuple(int(v) for v in previous["shape"])  # type: ignore[index]
                data = np.frombuffer(previous["data"], dtype=np.uint8)  # type: ignore[index]
                motion._previous = data.reshape(shape).copy()
                size = blob["frame_size"]
                motion._frame_size = (int(size[0]), int(size[1]))  # type: ignore[index]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"stream state: the camera-motion estimate is damaged ({exc})") from None
        return motion
