"""Plane geometry of counting, in original frame pixels (x right, y down), vectorised over a frame's tracks:
their boxes' anchor points, a point's side of a directed line, whether a move crosses a segment and a point's
place relative to a polygon. (The affine maps that carry points from one frame's pixels to another's on a moving
camera are ``gsdt_core.affine``.)"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import Enum

import numpy as np

Point = tuple[float, float]


class Anchor(str, Enum):
    """The point of a track's box that is counted.

    BOTTOM: the middle of the box's bottom edge, where a walking person meets the ground: a line or zone drawn
        on the floor counts feet, not heads (the default).
    CENTER: the box's centre.
    """

    BOTTOM = "bottom"
    CENTER = "center"


def anchor_points(boxes: np.ndarray, anchor: Anchor) -> np.ndarray:
    """``[N, 4]`` x1, y1, x2, y2 pixels -> ``[N, 2]`` float64 the ``anchor`` of each box."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    y = b[:, 3] if anchor is Anchor.BOTTOM else (b[:, 1] + b[:, 3]) / 2.0
    return np.stack([(b[:, 0] + b[:, 2]) / 2.0, y], axis=1)


def signed_distances(a: Point, b: Point, p: np.ndarray) -> np.ndarray:
    """Distances ``[N]`` of the points ``p [N, 2]`` from the line through ``a`` and ``b`` (pixels), positive on the
    right-hand side of ``a -> b`` as seen on the image (y down: a line drawn left to right has its right-hand side
    below it)."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (dx * (p[:, 1] - a[1]) - dy * (p[:, 0] - a[0])) / math.hypot(dx, dy)


def _cross(o: Point, u: Point, v: Point) -> float:
    return (u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0])


def move_crosses(a: Point, b: Point, p: Point, q: Point) -> bool:
    """Whether the move ``p -> q`` meets the segment ``a b`` (ends included): the move starts on one side of
    the line and ends on the other, and where it meets the line lies between ``a`` and ``b``."""
    d1, d2 = _cross(a, b, p), _cross(a, b, q)
    d3, d4 = _cross(p, q, a), _cross(p, q, b)
    return d1 * d2 <= 0 and d3 * d4 <= 0 and (d1 != 0 or d2 != 0)


def polygon_area(points: Sequence[Point]) -> float:
    """The (unsigned) area of a simple polygon, shoelace formula."""
    n = len(points)
    twice = sum(points[i][0] * points[(i + 1) % n][1] - points[(i + 1) % n][0] * points[i][1] for i in range(n))
    return abs(twice) / 2.0


def _edges(points: Sequence[Point]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The polygon's edges ``(x1, y1, x2, y2)``, each ``[1, E]``."""
    start = np.asarray(points, dtype=np.float64)
    end = np.roll(start, -1, axis=0)
    return start[None, :, 0], start[None, :, 1], end[None, :, 0], end[None, :, 1]


def inside_polygon(points: Sequence[Point], p: np.ndarray) -> np.ndarray:
    """``[N]`` bool: whether each point of ``p [N, 2]`` lies inside the polygon ``points`` (even-odd rule: a ray
    to the right crosses its edges an odd number of times)."""
    x1, y1, x2, y2 = _edges(points)
    px, py = p[:, 0:1], p[:, 1:2]  # [N, 1]
    spans = (y1 > py) != (y2 > py)  # [N, E]: the edge spans the ray's height (never a horizontal edge)
    dy = np.where(y2 == y1, 1.0, y2 - y1)
    crossing = spans & (px < x1 + (py - y1) * (x2 - x1) / dy)
    return np.asarray(crossing.sum(axis=1) % 2 == 1)


def distances_to_boundary(points: Sequence[Point], p: np.ndarray) -> np.ndarray:
    """``[N]`` the distance from each point of ``p [N, 2]`` to the nearest edge of the polygon ``points``."""
    x1, y1, x2, y2 = _edges(points)
    dx, dy = x2 - x1, y2 - y1
    length2 = dx * dx + dy * dy
    px, py = p[:, 0:1], p[:, 1:2]
    t = np.clip(((px - x1) * dx + (py - y1) * dy) / np.where(length2 == 0, 1.0, length2), 0.0, 1.0)  # [N, E]
    return np.asarray(np.hypot(px - (x1 + t * dx), py - (y1 + t * dy)).min(axis=1))

