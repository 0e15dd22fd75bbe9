"""Letterbox resize of a frame to the network input, and the map back to original pixels.

As the released code: keep the aspect ratio, resize with INTER_AREA, pad both sides evenly with 127.5 grey, RGB,
values / 255 with no mean/std normalisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

PAD_VALUE = 127.5


@dataclass(frozen=True)
class Letterbox:
    """The transform from an original frame to the network input: ``input = original * ratio + (pad_x, pad_y)``."""

    ratio: float
    pad_x: float
    pad_y: float
    orig_width: int
    orig_height: int

    def to_original(self, boxes: np.ndarray) -> np.ndarray:
        """``[N, 4]`` x1, y1, x2, y2 network-input pixels -> original pixels, clipped to the frame."""
        out = boxes.astype(np.float32, copy=True)
        out[:, [0, 2]] = (out[:, [0, 2]] - self.pad_x) / self.ratio
        out[:, [1, 3]] = (out[:, [1, 3]] - self.pad_y) / self.ratio
        np.clip(out[:, [0, 2]], 0, self.orig_width, out=out[:, [0, 2]])
        np.clip(out[:, [1, 3]], 0, self.orig_height, out=out[:, [1, 3]])
        return out

    def to_input(self, boxes: np.ndarray) -> np.ndarray:
        """``[N, 4]`` original pixels -> network-input pixels."""
        out = boxes.astype(np.float32, copy=True)
        out[:, [0, 2]] = out[:, [0, 2]] * self.ratio + self.pad_x
        out[:, [1, 3]] = out[:, [1, 3]] * self.ratio + self.pad_y
        return out


def letterbox_params(width: int, height: int, target_w: int, target_h: int) -> tuple[Letterbox, int, int, int, int]:
    """The transform and the integer (new_w, new_h, left, top) of the resized image inside the target."""
    ratio = min(target_h / height, target_w / width)
    new_w, new_h = round(width * ratio), round(height * ratio)
    dw, dh = (target_w - new_w) / 2, (target_h - new_h) / 2
    top, left = round(dh - 0.1), round(dw - 0.1)
    return Letterbox(ratio, float(left), float(top), width, height), new_w, new_h, left, top


def check_bgr(image: np.ndarray) -> None:
    """Raises ValueError unless ``image`` is a BGR uint8 ``[H, W, 3]`` frame."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected a BGR uint8 image [H, W, 3], got {image.dtype} {image.shape}")


@dataclass(frozen=True)
class PreparedFrame:
    """A frame resized for a ``width`` x ``height`` network input but not yet padded or scaled: the part of the
    letterbox that can run ahead of the batch (on the thread that decoded the frame), 1 byte per value.

    Attributes:
        rgb: ``[new_h, new_w, 3]`` uint8 RGB, the resized frame, placed at (``left``, ``top``) of the input.
        letterbox: the transform back to the original frame.
        original: the BGR frame it was made from (a reference, not a copy), so that a step whose stream has
            moved to another input size (``StreamOptions.input_size="auto"``) prepares it again from the frame
            itself and not from this resized copy; None: not kept.
    """

    rgb: np.ndarray
    letterbox: Letterbox
    left: int
    top: int
    width: int
    height: int
    original: np.ndarray | None = field(default=None, repr=False, compare=False)


def prepare_frame(image_bgr: np.ndarray, target_w: int, target_h: int) -> PreparedFrame:
    """``[H, W, 3]`` BGR uint8 -> the resized RGB frame for a ``target_w`` x ``target_h`` input (INTER_AREA)."""
    check_bgr(image_bgr)
    h, w = image_bgr.shape[:2]
    lb, new_w, new_h, left, top = letterbox_params(w, h, target_w, target_h)
    resized = cv2.resize(image_bgr, (new_w, new_h), interpolation=cv2.INTER_AREA) \
        if (new_w, new_h) != (w, h) else image_bgr
    return PreparedFrame(cv2.cvtColor(resized, cv2.COLOR_BGR2RGB), lb, left, top, target_w, target_h, image_bgr)


def letterbox_image(image_bgr: np.ndarray, target_w: int, target_h: int) -> tuple[np.ndarray, Letterbox]:
    """``[H, W, 3]`` BGR uint8 -> (``[3, target_h, target_w]`` float32 RGB in [0, 1], transform)."""
    check_bgr(image_bgr)
    h, w = image_bgr.shape[:2]
    lb, new_w, new_h, left, top = letterbox_params(w, h, target_w, target_h)
    canvas = np.full((target_h, target_w, 3), PAD_VALUE, dtype=np.float32)
    resized = cv2.resize(image_bgr, (new_w, new_h), interpolation=cv2.INTER_AREA)
    canvas[top:top + new_h, left:left + new_w] = resized
    chw = canvas[:, :, ::-1].transpose(2, 0, 1) * np.float32(1 / 255.0)
    return np.ascontiguousarray(chw, dtype=np.float32), lb
