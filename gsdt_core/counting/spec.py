"""What a stream counts: a line (crossings, both ways) or a zone (entries, exits and who is inside), in original
frame pixels."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

from gsdt_core.counting.geometry import Anchor, Point, polygon_area

MAX_COUNTERS = 16  # per stream
MAX_ZONE_POINTS = 64
MAX_COORDINATE = 100_000.0  # |x|, |y| in pixels: beyond any frame, but no float overflow in the products
MAX_MARGIN = 1000.0
DEFAULT_MARGIN = 2.0  # pixels: a track standing on a line does not count in and out with every jitter
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class CounterKind(str, Enum):
    """LINE: two points, a directed segment ``a -> b``; ZONE: a polygon of 3 or more points."""

    LINE = "line"
    ZONE = "zone"


@dataclass(frozen=True)
class CounterSpec:
    """One counter of a stream.

    Attributes:
        name: unique within the stream; letters, digits, ``_ . -``, 1-64 characters, starting with a letter or
            digit.
        kind: a line or a zone.
        points: ``((x, y), ...)`` original frame pixels: a line's two ends ``a``, ``b``, or a zone's corners in
            order (either winding; the even-odd rule decides inside).
        anchor: the point of a track's box that is counted (default its bottom middle: the feet).
        margin: pixels the anchor must be from the line (or the zone's edge) for its side to change: a track
            that stands on it is not counted again with every jitter of its box.

    A line counts ``entered`` when an anchor crosses it from the left-hand side of ``a -> b`` to the right-hand
    side as seen on the image (a line drawn left to right: from above it to below it), ``exited`` the other way;
    only crossings between ``a`` and ``b`` count. A zone counts ``entered`` when an anchor that was outside is
    inside, ``exited`` the reverse; a track first seen inside is inside but did not enter.

    Raises:
        ValueError: a name, kind, point count, coordinate, anchor or margin out of the above.
    """

    name: str
    kind: CounterKind
    points: tuple[Point, ...]
    anchor: Anchor = Anchor.BOTTOM
    margin: float = DEFAULT_MARGIN

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not NAME_PATTERN.fullmatch(self.name):
            raise ValueError(f"counter name {self.name!r}: expected 1-64 letters, digits, '_', '.' or '-', "
                             "starting with a letter or digit")
        try:
            kind = CounterKind(self.kind)
        except ValueError:
            raise ValueError(f"counter {self.name!r}: kind {self.kind!r}, expected 'line' or 'zone'") from None
        try:
            anchor = Anchor(self.anchor)
        except ValueError:
            raise ValueError(f"counter {self.name!r}: anchor {self.anchor!r}, expected 'bottom' or "
                             "'center'") from None
        points = tuple(_point(self.name, p) for p in self.points)
        if kind is CounterKind.LINE:
            if len(points) != 2:
                raise ValueError(f"line {self.name!r}: expected 2 points [[x1, y1], [x2, y2]], got {len(points)}")
            if points[0] == points[1]:
                raise ValueError(f"line {self.name!r}: its two points are the same, {list(points[0])}")
        else:
            if not 3 <= len(points) <= MAX_ZONE_POINTS:
                raise ValueError(f"zone {self.name!r}: expected 3 to {MAX_ZONE_POINTS} points, got {len(points)}")
            if polygon_area(points) <= 0.0:
                raise ValueError(f"zone {self.name!r}: its points enclose no area (all on one line)")
        margin = self.margin
        if isinstance(margin, bool) or not isinstance(margin, int | float) or not 0.0 <= margin <= MAX_MARGIN:
            raise ValueError(f"counter {self.name!r}: margin {margin!r}, expected 0 to {MAX_MARGIN:g} pixels")
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "anchor", anchor)
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "margin", float(margin))

    def to_dict(self) -> dict[str, Any]:
        """Plain values (str, float, lists) for a snapshot or JSON; :meth:`from_dict` reads them back."""
        return {"name": self.name, "kind": self.kind.value, "points": [list(p) for p in self.points],
                "anchor": self.anchor.value, "margin": self.margin}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CounterSpec:
        if not isinstance(data, Mapping) or not {"name", "kind", "points"} <= set(data):
            raise ValueError(f"counter: expected a mapping with name, kind and points, got {data!r}")
        unknown = set(data) - {"name", "kind", "points", "anchor", "margin"}
        if unknown:
            raise ValueError(f"counter {data.get('name')!r}: unknown fields {sorted(unknown)}")
        points = data["points"]
        if not isinstance(points, Sequence) or isinstance(points, str):
            raise ValueError(f"counter {data.get('name')!r}: points must be a list of [x, y], got {points!r}")
        return cls(name=data["name"], kind=data["kind"], points=tuple(points),
                   anchor=data.get("anchor", Anchor.BOTTOM), margin=data.get("margin", DEFAULT_MARGIN))


def _point(name: str, p: Any) -> Point:
    if isinstance(p, str) or not isinstance(p, Sequence) or len(p) != 2:
        raise ValueError(f"counter {name!r}: a point must be [x, y], got {p!r}")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in p):
        raise ValueError(f"counter {name!r}: a point must be two numbers, got {p!r}")
    x, y = float(p[0]), float(p[1])
    if not all(math.isfinite(v) and abs(v) <= MAX_COORDINATE for v in (x, y)):
        raise ValueError(f"counter {name!r}: point {[x, y]}: expected finite numbers within +-{MAX_COORDINATE:g} "
                         "pixels")
    return x, y


def check_counters(specs: Sequence[CounterSpec]) -> tuple[CounterSpec, ...]:
    """``specs`` as a tuple, refused when there are more than :data:`MAX_COUNTERS` or two share a name."""
    specs = tuple(specs)
    if len(specs) > MAX_COUNTERS:
        raise ValueError(f"at most {MAX_COUNTERS} counters a stream, got {len(specs)}")
    names = [s.name for s in specs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"counter names must be unique in a stream: {twice} given more than once")
    return specs
