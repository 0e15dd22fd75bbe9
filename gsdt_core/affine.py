"""Affine maps of the image plane, ``[2, 3]`` float (``[x', y'] = A [x, y, 1]``): how a moving camera carries
one frame's pixels to another's. Shared by camera-motion estimation, the tracker (Kalman states and boxes moved
with the camera) and the counters (lines and zones kept on the scene). numpy only."""

from __future__ import annotations

import numpy as np


def apply_affine(affine: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points [N, 2]`` mapped by ``affine [2, 3]`` -> ``[N, 2]`` float64."""
    a = np.asarray(affine, dtype=np.float64)
    return np.asarray(points, dtype=np.float64).reshape(-1, 2) @ a[:, :2].T + a[:, 2]


def compose_affine(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """The ``[2, 3]`` map of ``inner`` then ``outer`` (``outer(inner(p))``)."""
    o, i = np.asarray(outer, dtype=np.float64), np.asarray(inner, dtype=np.float64)
    return np.concatenate([o[:, :2] @ i[:, :2], (o[:, :2] @ i[:, 2:3]) + o[:, 2:3]], axis=1)


def invert_affine(affine: np.ndarray) -> np.ndarray:
    """The ``[2, 3]`` inverse of ``affine``.

    Raises:
        ValueError: not a finite, invertible ``[2, 3]`` matrix.
    """
    a = np.asarray(affine, dtype=np.float64)
    if a.shape != (2, 3) or not np.isfinite(a).all() or abs(np.linalg.det(a[:, :2])) < 1e-12:
        raise ValueError(f"expected a finite, invertible [2, 3] affine matrix, got {a.tolist()!r}")
    linear = np.linalg.inv(a[:, :2])
    return np.concatenate([linear, -(linear @ a[:, 2:3])], axis=1)


def similarity_parts(affine: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``affine [2, 3]`` (a similarity: rotation, uniform scale, translation, ``[x', y'] = R [x, y] + t``) ->
    ``R [2, 2]``, ``t [2]`` and the scale ``sqrt(|det R|)``.

    Raises:
        ValueError: not a finite ``[2, 3]`` matrix.
    """
    a = np.asarray(affine, dtype=np.float64)
    if a.shape != (2, 3):
        raise ValueError(f"expected a finite [2, 3] affine matrix, got shape {list(a.shape)}")
    if not np.isfinite(a).all():
        raise ValueError(f"expected a finite [2, 3] affine matrix, got {a.tolist()!r}")
    rotation = a[:, :2]
    return rotation, a[:, 2], float(np.sqrt(abs(np.linalg.det(rotation))))
