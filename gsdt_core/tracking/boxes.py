"""Box format conversions, IoU and boxes moved with the camera, vectorised over boxes."""

from __future__ import annotations

import numpy as np

from gsdt_core.affine import similarity_parts


def xyxy_to_xyah(boxes: np.ndarray) -> np.ndarray:
    """``[N, 4]`` x1, y1, x2, y2 -> ``[N, 4] float64`` centre x, centre y, aspect w/h, height h."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    out = np.empty_like(b)
    w = b[:, 2] - b[:, 0]
    h = b[:, 3] - b[:, 1]
    out[:, 0] = b[:, 0] + w / 2.0
    out[:, 1] = b[:, 1] + h / 2.0
    out[:, 2] = w / h
    out[:, 3] = h
    return out


def xyah_to_xyxy(xyah: np.ndarray) -> np.ndarray:
    """``[N, 4]`` centre x, centre y, aspect w/h, height h -> ``[N, 4] float64`` x1, y1, x2, y2."""
    s = np.asarray(xyah, dtype=np.float64).reshape(-1, 4)
    out = np.empty_like(s)
    w = s[:, 2] * s[:, 3]
    h = s[:, 3]
    out[:, 0] = s[:, 0] - w / 2.0
    out[:, 1] = s[:, 1] - h / 2.0
    out[:, 2] = out[:, 0] + w
    out[:, 3] = out[:, 1] + h
    return out


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise intersection over union.

    Args:
        a: ``[N, 4]`` x1, y1, x2, y2.
        b: ``[M, 4]`` x1, y1, x2, y2 (same units as ``a``).

    Returns:
        ``[N, M] float64`` in [0, 1]; continuous areas (no +1 pixel convention); 0 where the union is empty.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    ix1 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy1 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix2 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.maximum(ix2 - ix1, 0.0) * np.maximum(iy2 - iy1, 0.0)
    area_a = np.maximum(a[:, 2] - a[:, 0], 0.0) * np.maximum(a[:, 3] - a[:, 1], 0.0)
    area_b = np.maximum(b[:, 2] - b[:, 0], 0.0) * np.maximum(b[:, 3] - b[:, 1], 0.0)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0.0)


def warp_boxes(boxes: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """``[N, 4]`` x1, y1, x2, y2 boxes moved by ``affine [2, 3]`` (a similarity, previous frame's pixels ->
    this frame's): each centre mapped, width and height scaled; the boxes stay upright. Same dtype out."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    rotation, shift, scale = similarity_parts(affine)
    centres = (b[:, 0:2] + b[:, 2:4]) / 2 @ rotation.T + shift
    half = (b[:, 2:4] - b[:, 0:2]) * (scale / 2)
    return np.concatenate([centres - half, centres + half], axis=1).astype(np.asarray(boxes).dtype, copy=False)

