"""One counter's running totals and what it remembers of each live track."""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from gsdt_core.affine import apply_affine, compose_affine, invert_affine
from gsdt_core.counting.geometry import (
    Point,
    anchor_points,
    distances_to_boundary,
    inside_polygon,
    move_crosses,
    signed_distances,
)
from gsdt_core.counting.spec import CounterKind, CounterSpec


class CountEvent(str, Enum):
    """ENTERED: a line crossed from its left-hand side to its right-hand side, or a zone entered; EXITED: the
    reverse (``CounterSpec``)."""

    ENTERED = "entered"
    EXITED = "exited"


@dataclass(frozen=True)
class Crossing:
    """A track counted in one frame: ``counter`` (its name), the track's id, and which way; a zone's exit also
    says how long the track was inside (``dwell_s``: from the frame it entered, or was first seen inside, to this
    one, at the stream's frame rate; None otherwise)."""

    counter: str
    track_id: int
    event: CountEvent
    dwell_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """``{"counter", "track_id", "event", "dwell_s"}`` in plain values: a result's ``count_events`` entry."""
        return {"counter": self.counter, "track_id": self.track_id, "event": self.event.value, "dwell_s": self.dwell_s}


@dataclass(frozen=True)
class CounterTotals:
    """A counter's totals after a frame: ``entered`` / ``exited`` since the stream began; ``inside``: a zone's
    tracks inside it in this frame (None for a line); ``points``: where the camera has moved since the counter
    was drawn (``Counter.follow_camera``), its line's or zone's points in this frame's pixels, as they follow the
    scene (None: where they were drawn)."""

    name: str
    kind: CounterKind
    entered: int
    exited: int
    inside: int | None
    points: tuple[Point, ...] | None = None

    def to_dict(self) -> dict[str, Any]:
        """``{"name", "kind", "entered", "exited", "inside", "points"}`` in plain values (``points`` ``[[x, y],
        ...]`` to 0.1 px, or None): a result's ``counts`` entry."""
        points = None if self.points is None else [[round(x, 1), round(y, 1)] for x, y in self.points]
        return {"name": self.name, "kind": self.kind.value, "entered": self.entered, "exited": self.exited,
                "inside": self.inside, "points": points}


class Counter:
    """The totals of one :class:`CounterSpec` and, for each live track it has seen, where the track last stood
    clear of the line or the zone's edge (by at least ``margin``): its side (+1 right-hand / inside, -1
    left-hand / outside) and its anchor there. A track's side changes only from such a place to another, so a
    crossing is counted once however its box jitters on the line, and a track lost while it crossed is counted
    when it is seen again on the other side (the move from where it was last seen meets the line).

    On a moving camera (:meth:`follow_camera`) the line or zone stays where it was drawn in the scene: the
    anchors are carried back into the pixels of the frame it was drawn on and counted there."""

    def __init__(self, spec: CounterSpec) -> None:
        self.spec = spec
        self.entered = 0
        self.exited = 0
        self._sides: dict[int, tuple[int, Point]] = {}  # sides and anchors in the pixels the counter was drawn in
        self._frames = 0  # frames this counter has seen
        self._since: dict[int, int] = {}  # zone: the frame each track inside it entered (or was first seen inside)
        self._to_drawn: np.ndarray | None = None  # [2, 3] this frame's pixels -> those drawn in; None: the same

    def observe(self, track_ids: Sequence[int], boxes: np.ndarray) -> list[tuple[int, CountEvent, int | None]]:
        """A frame's tracked boxes (``[N, 4]`` x1, y1, x2, y2 pixels) of ``track_ids`` ``[N]``: the events they
        make, in that order, each with the frames a zone's leaving track was inside (None otherwise)."""
        self._frames += 1
        zone = self.spec.kind is CounterKind.ZONE
        points = anchor_points(boxes, self.spec.anchor)  # [N, 2]
        if self._to_drawn is not None:
            points = apply_affine(self._to_drawn, points)  # where the counter was drawn
        events: list[tuple[int, CountEvent, int | None]] = []
        for track_id, side, p in zip(track_ids, self._sides_of(points), points.tolist(), strict=True):
            if side == 0:
                continue  # within the margin: where it stood before still holds
            before = self._sides.get(track_id)
            self._sides[track_id] = (side, (p[0], p[1]))
            if zone and side > 0 and (before is None or before[0] != side):
                self._since[track_id] = self._frames  # entered, or first seen inside
            if before is None or before[0] == side:
                continue
            a, b = self.spec.points[0], self.spec.points[1]
            if not zone and not move_crosses(a, b, before[1], (p[0], p[1])):
                continue  # went round an end of the line
            if side > 0:
                self.entered += 1
                events.append((track_id, CountEvent.ENTERED, None))
            else:
                self.exited += 1
                since = self._since.pop(track_id, None)
                events.append((track_id, CountEvent.EXITED, None if since is None else self._frames - since))
        return events

    def inside(self, track_ids: Collection[int]) -> int:
        """How many of ``track_ids`` stand inside the zone (by where they last stood clear of its edge)."""
        return sum(1 for t in track_ids if (s := self._sides.get(t)) is not None and s[0] > 0)

    def totals(self, tracked: Collection[int]) -> CounterTotals:
        inside = self.inside(tracked) if self.spec.kind is CounterKind.ZONE else None
        return CounterTotals(self.spec.name, self.spec.kind, self.entered, self.exited, inside, self.points_here())

    def follow_camera(self, affine: np.ndarray) -> None:
        """The camera moved by ``affine`` ``[2, 3]`` (the previous frame's pixels -> this frame's): the counter
        keeps its place in the scene, not in the image.

        Raises:
            ValueError: not a finite, invertible ``[2, 3]`` matrix (nothing changes).
        """
        back = invert_affine(affine)  # this frame's pixels -> the previous frame's
        self._to_drawn = back if self._to_drawn is None else compose_affine(self._to_drawn, back)

    def unfollow_camera(self) -> None:
        """Read the line or zone as pixels of the coming frames again, as drawn (the frames changed size)."""
        self._to_drawn = None

    def points_here(self) -> tuple[Point, ...] | None:
        """The line's or zone's points in this frame's pixels where the camera has moved since it was drawn,
        else None."""
        if self._to_drawn is None:
            return None
        here = apply_affine(invert_affine(self._to_drawn), np.asarray(self.spec.points, dtype=np.float64))
        return tuple((float(x), float(y)) for x, y in here)

    def keep(self, live: Collection[int]) -> None:
        """Forget the tracks that are not in ``live`` (ended): what a counter remembers stays bounded by the
        stream's live tracks."""
        for track_id in [t for t in self._sides if t not in live]:
            del self._sides[track_id]
            self._since.pop(track_id, None)

    def forget_tracks(self) -> None:
        self._sides.clear()
        self._since.clear()

    def _sides_of(self, points: np.ndarray) -> list[int]:
        """+1 / -1 / 0 (within the margin) for each anchor ``[N, 2]``."""
        spec = self.spec
        if spec.kind is CounterKind.LINE:
            d = signed_distances(spec.points[0], spec.points[1], points)
            side = np.where(d > 0, 1, -1)
            side[(np.abs(d) < spec.margin) | (d == 0)] = 0
        else:
            side = np.where(inside_polygon(spec.points, points), 1, -1)
            side[distances_to_boundary(spec.points, points) < spec.margin] = 0
        return [int(v) for v in side]

    def to_dict(self) -> dict[str, Any]:
        return {"entered": self.entered, "exited": self.exited, "frames": self._frames,
                "sides": [[t, s, p[0], p[1]] for t, (s, p) in self._sides.items()],
                "since": [[t, f] for t, f in self._since.items()],
                "to_drawn": None if self._to_drawn is None else self._to_drawn.ravel().tolist()}

    def load(self, data: Mapping[str, Any]) -> None:
        """Totals and track sides written by :meth:`to_dict`; raises ValueError on anything else."""
        try:
            entered, exited = int(data["entered"]), int(data["exited"])
            sides = {int(t): (int(s), (float(x), float(y))) for t, s, x, y in data["sides"]}
            frames = int(data.get("frames", 0))
            since = {int(t): int(f) for t, f in data.get("since", [])}
            moved = data.get("to_drawn")  # absent in a snapshot from before the counters followed the camera
            to_drawn = None if moved is None else np.array([float(v) for v in moved], dtype=np.float64).reshape(2, 3)
            if to_drawn is not None:
                invert_affine(to_drawn)  # finite and invertible
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"counter {self.spec.name!r}: unreadable state ({exc})") from None
        if entered < 0 or exited < 0 or any(s not in (-1, 1) for s, _ in sides.values()) \
                or any(not 0 < f <= frames for f in since.values()):
            raise ValueError(f"counter {self.spec.name!r}: state out of range")
        self.entered, self.exited, self._sides, self._frames, self._since = entered, exited, sides, frames, since
        self._to_drawn = to_drawn
