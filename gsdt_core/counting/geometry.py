"""Plane geometry of counting, in original frame pixels (x right, y down): a box's anchor point, a point's side
of a directed line, whether a move crosses a segment, and a point's place relative to a polygon."""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import Enum

Point = tuple[float, float]


class Anchor(str, Enum):
    """The point of a track's box that is counted.

    BOTTOM: the middle of the box's bottom edge, where a walking person meets the ground: a line or zone drawn
        on the floor counts feet, not heads (the default).
    CENTER: the box's centre.
    """

    BOTTOM = "bottom"
    CENTER = "center"


def anchor_point(box: Sequence[float], anchor: Anchor) -> Point:
    """The ``anchor`` of ``box`` (x1, y1, x2, y2 pixels)."""
    x1, y1, x2, y2 = (float(v) for v in box)
    return (x1 + x2) / 2.0, (y2 if anchor is Anchor.BOTTOM else (y1 + y2) / 2.0)


def signed_distance(a: Point, b: Point, p: Point) -> float:
    """Distance of ``p`` from the line through ``a`` and ``b`` (pixels), positive on the right-hand side of
    ``a -> b`` as seen on the image (y down: a line drawn left to right has its right-hand side below it)."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (dx * (p[1] - a[1]) - dy * (p[0] - a[0])) / math.hypot(dx, dy)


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


def inside_polygon(points: Sequence[Point], p: Point) -> bool:
    """Whether ``p`` lies inside the polygon ``points`` (even-odd rule: a crossing ray)."""
    inside = False
    x, y = p
    n = len(points)
    for i in range(n):
        (x1, y1), (x2, y2) = points[i], points[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def distance_to_boundary(points: Sequence[Point], p: Point) -> float:
    """The distance from ``p`` to the nearest edge of the polygon ``points`` (pixels)."""
    best = math.inf
    n = len(points)
    for i in range(n):
        (x1, y1), (x2, y2) = points[i], points[(i + 1) % n]
        dx, dy = x2 - x1, y2 - y1
        length2 = dx * dx + dy * dy
        t = 0.0 if length2 == 0 else min(1.0, max(0.0, ((p[0] - x1) * dx + (p[1] - y1) * dy) / length2))
        best = min(best, math.hypot(p[0] - (x1 + t * dx), p[1] - (y1 + t * dy)))
    return best
