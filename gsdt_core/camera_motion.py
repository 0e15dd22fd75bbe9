"""Camera-motion compensation: how the whole image moved between a stream's previous frame and this one.

A camera that pans, shakes or is carried moves every person in the image at once. The tracks' Kalman states, the
graph's tracklet windows (``s x s`` pixels of the map around each tracklet's last position) and the IoU stage all
assume that people move on their own, slowly; a pan of 20 px a frame puts a person outside their own window and
their predicted box. So, as BoT-SORT does, the image's own motion is estimated and the tracks moved with it before
the frame is matched: corners (Shi-Tomasi) of a small grey copy of the previous frame followed into this one by
pyramidal Lucas-Kanade optical flow, and a similarity (rotation, uniform scale, translation) fitted to them with
RANSAC. Corners are not taken inside the boxes of the people tracked in the previous frame (their own motion is
not the camera's: a group walking one way across a fixed camera's view otherwise reads as a pan), unless too few
are left outside them; RANSAC leaves out the people the tracker did not see as outliers, and where a camera that
did not move explains nearly as many corners as the fit does, no motion is reported.

Per stream: :class:`CameraMotion` keeps the previous frame's grey copy (``MOTION_WIDTH`` pixels wide, ~19 kB for
4:3) and nothing else; it goes into the stream's snapshot. OpenCV and numpy only.
"""

from __future__ import annotations

import cv2
import numpy as np

from gsdt_core.affine import apply_affine, similarity_parts

MOTION_WIDTH = 160  # the grey copy's width, pixels; its height keeps the frame's aspect
MAX_CORNERS = 200
MIN_POINTS = 8  # corners followed (and RANSAC inliers) below which no motion is reported
MAX_SCALE_CHANGE = 0.2  # a fitted zoom beyond 1 +- this between two frames is taken as a failed fit
RANSAC_THRESHOLD = 1.0  # pixels of the grey copy
# a fit that moves no corner of the grey copy this far is taken as no motion: a fixed camera's estimate is noise
# (TUD-Stadtmitte's: 0.05-0.86 px, mostly a zoom or turn of a few thousandths), and moving its tracks by it only
# adds that noise; a camera this slow (4 px a frame of a 640 px wide frame) stays inside the tracks' own windows
MIN_MOTION = 1.0  # pixels of the grey copy
# no motion is reported where the image left as it was explains this share of the corners the fit explains: six
# people walking one way past a fixed camera, their boxes not left out, read as a pan on 7 of 7 frame pairs
# without this check and on 1 with it
STILL_SHARE = 0.8
# grey-copy pixels added around each excluded box: a corner just beside a person is followed over a 21 px window
# that takes in their motion (nine people walking one way in a row across a 640 px frame still read as a 2 px pan
# with a margin of 1, not with 2, which also brought the estimate on TUD-Stadtmitte's moving views closer)
EXCLUDE_MARGIN = 2


def grey_copy(image: np.ndarray, rgb: bool, width: int, height: int) -> np.ndarray:
    """``image [H, W, 3]`` uint8 (BGR, or RGB when ``rgb``) -> ``[height, width]`` uint8 grey (INTER_AREA)."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY if rgb else cv2.COLOR_BGR2GRAY)
    if grey.shape != (height, width):
        grey = cv2.resize(grey, (width, height), interpolation=cv2.INTER_AREA)
    return grey


def exclusion_mask(shape: tuple[int, int], boxes: np.ndarray, scale: float) -> np.ndarray | None:
    """The corner mask of a ``shape`` (height, width) grey copy: 0 inside ``boxes`` ``[N, 4]`` (x1, y1, x2, y2 in
    pixels ``scale`` times the copy's, widened by ``EXCLUDE_MARGIN``), 255 elsewhere; None for no boxes."""
    if len(boxes) == 0:
        return None
    h, w = shape
    mask = np.full((h, w), 255, dtype=np.uint8)
    small = np.asarray(boxes, dtype=np.float64).reshape(-1, 4) / scale
    x1 = np.clip(np.floor(small[:, 0]) - EXCLUDE_MARGIN, 0, w).astype(int)
    y1 = np.clip(np.floor(small[:, 1]) - EXCLUDE_MARGIN, 0, h).astype(int)
    x2 = np.clip(np.ceil(small[:, 2]) + EXCLUDE_MARGIN, 0, w).astype(int)
    y2 = np.clip(np.ceil(small[:, 3]) + EXCLUDE_MARGIN, 0, h).astype(int)
    for a, b, c, d in zip(x1, y1, x2, y2, strict=True):
        mask[b:d, a:c] = 0
    return mask


def _corners(image: np.ndarray, mask: np.ndarray | None) -> np.ndarray | None:
    return cv2.goodFeaturesToTrack(image, maxCorners=MAX_CORNERS, qualityLevel=0.01, minDistance=6, blockSize=3,
                                   mask=mask)


def fit_motion(previous: np.ndarray, current: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray | None:
    """The similarity ``[2, 3]`` mapping ``previous``'s pixels to ``current``'s (two grey images of one size), or
    None where it cannot be told (a flat image, too few corners followed, a fit beyond ``MAX_SCALE_CHANGE``) or
    where it moves no corner of the image by ``MIN_MOTION`` or where no motion at all explains nearly as many
    corners (``STILL_SHARE``) as the fit does (a camera that did not move).

    ``mask``: ``previous``'s shape, uint8, 0 where no corner is to be taken (the people tracked there; see
    :func:`exclusion_mask`); where fewer than ``MIN_POINTS`` corners lie outside it, all of the image's are taken.
    """
    fit = register(previous, current, mask)
    return None if fit is None or not fit[1] else fit[0]


def corners_of(image: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray | None:
    """The corners ``[N, 1, 2]`` float32 of a grey image that :func:`register` follows: outside ``mask`` (see
    :func:`fit_motion`) unless fewer than ``MIN_POINTS`` lie there; None where there are fewer than that."""
    corners = _corners(image, mask)
    if mask is not None and (corners is None or len(corners) < MIN_POINTS):
        corners = _corners(image, None)
    return None if corners is None or len(corners) < MIN_POINTS else corners


def register(previous: np.ndarray, current: np.ndarray, mask: np.ndarray | None = None,
             corners: np.ndarray | None = None, guess: np.ndarray | None = None) -> tuple[np.ndarray, bool] | None:
    """As :func:`fit_motion`, telling a camera that did not move apart from a motion that cannot be told (None):
    ``(similarity [2, 3], True)`` for a motion, ``(the identity, False)`` where the image did not move (a fit
    under ``MIN_MOTION``, or one that no motion explains nearly as well: ``STILL_SHARE``).

    ``corners``: ``corners_of(previous, mask)`` where the caller has them already (a reference frame registered
    again and again); ``guess``: ``[2, 3]`` where the motion is expected to be (grey pixels), the optical flow's
    starting point, from which two pyramid levels follow it instead of four (a motion far from the identity is
    followed in about a third of the time from near where it is)."""
    if corners is None:
        corners = corners_of(previous, mask)
    if corners is None:
        return None
    start, flags = None, 0
    if guess is not None:
        start = apply_affine(guess, corners).astype(np.float32).reshape(-1, 1, 2)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    moved, status, _ = cv2.calcOpticalFlowPyrLK(previous, current, corners, start,  # type: ignore[arg-type]
                                                 winSize=(21, 21), maxLevel=3 if guess is None else 1, flags=flags)
    followed = status.reshape(-1) == 1
    if int(followed.sum()) < MIN_POINTS:
        return None
    affine, inliers = cv2.estimateAffinePartial2D(corners[followed], moved[followed], method=cv2.RANSAC,
                                                  ransacReprojThreshold=RANSAC_THRESHOLD)
    if affine is None or inliers is None or int(inliers.sum()) < MIN_POINTS:
        return None
    _, _, scale = similarity_parts(affine)
    if abs(scale - 1.0) > MAX_SCALE_CHANGE:
        return None
    h, w = previous.shape
    image_corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], dtype=np.float64)
    if float(np.abs(apply_affine(affine, image_corners) - image_corners).max()) < MIN_MOTION:
        return np.eye(2, 3), False
    # a camera that did not move explains as many corners as the fit does (the background's, which stayed where
    # they were): then the fit is the people who walked past, not the camera
    flow = (moved[followed] - corners[followed]).reshape(-1, 2)
    still = int((np.linalg.norm(flow, axis=1) <= RANSAC_THRESHOLD).sum())
    if still >= STILL_SHARE * int(inliers.sum()):
        return np.eye(2, 3), False
    return np.asarray(affine, dtype=np.float64), True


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

    @property
    def grey(self) -> np.ndarray | None:
        """The latest frame's grey copy ``[h, width]`` uint8 (None before the first): what
        ``gsdt_core.scene_anchor`` registers."""
        return self._previous

    def reset(self) -> None:
        """Forget the previous frame (the next update reports no motion)."""
        self._previous = None
        self._frame_size = None

    def update(self, image: np.ndarray, frame_size: tuple[int, int], rgb: bool = False,
               exclude: np.ndarray | None = None) -> np.ndarray | None:
        """This frame's motion from the previous one, in original pixels.

        Args:
            image: ``[H, W, 3]`` uint8, the frame (BGR) or a resized copy of all of it (RGB when ``rgb``).
            frame_size: the original frame's ``(width, height)`` (the pixels of the tracks' boxes).
            exclude: ``[N, 4]`` boxes (x1, y1, x2, y2, original pixels) of the people tracked in the previous
                frame, where no corner is taken (see :func:`fit_motion`); None: none.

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
        scale = width / self.width
        mask = exclusion_mask(previous.shape, exclude, scale) if exclude is not None else None
        affine = fit_motion(previous, grey, mask)
        if affine is None:
            return None
        affine[:, 2] *= scale  # the translation in original pixels (R is scale-free)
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
