"""Drawing a tracked frame: boxes and ids in each track's colour, the tracks' recent paths (trails), and the
stream's counting lines and zones with their totals. Images are BGR ``uint8 [H, W, 3]``; boxes x1, y1, x2, y2
in the image's pixels."""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np

from gsdt_core.counting import CounterKind, CounterSpec

if TYPE_CHECKING:
    from gsdt_core.pipeline import FrameResult

TRAIL_POINTS = 30  # positions kept per track, as the live viewer draws them
TRAIL_FORGET_FRAMES = 90  # frames after which a track not seen again is forgotten (bounds the trails)

TrailMap = Mapping[int, tuple[tuple[float, float], ...]]  # track id -> its path, oldest point first


def id_colour(track_id: int) -> tuple[int, int, int]:
    """A stable, well-spread BGR colour for a track id (golden-ratio hue steps)."""
    hue = int((track_id * 0.618033988749895 % 1.0) * 179)
    hsv = np.array([[[hue, 220, 255]]], dtype=np.uint8)
    b, g, r = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


class Trails:
    """Each track's recent path, for drawing: the bottom middle of its box (the feet, where a person walks) in
    the last ``points`` frames it was output in. A track not output for ``forget_after`` frames is forgotten, so
    a long stream holds at most ``points`` positions of the tracks seen in its last ``forget_after`` frames.

    One per stream (ids are a stream's own); :meth:`update` with every frame's result, in order."""

    def __init__(self, points: int = TRAIL_POINTS, forget_after: int = TRAIL_FORGET_FRAMES) -> None:
        if points < 1:
            raise ValueError(f"points must be at least 1, got {points}")
        if forget_after < 1:
            raise ValueError(f"forget_after must be at least 1, got {forget_after}")
        self.points = points
        self.forget_after = forget_after
        self._paths: dict[int, deque[tuple[float, float]]] = {}
        self._last_seen: dict[int, int] = {}
        self._frames = 0

    def __len__(self) -> int:
        """The tracks that have a path now."""
        return len(self._paths)

    def update(self, result: FrameResult) -> dict[int, tuple[tuple[float, float], ...]]:
        """Add the frame's tracks' positions and forget the tracks gone too long; the paths of the frame's own
        tracks, oldest point first (a copy: later frames do not change it)."""
        self._frames += 1
        for t in result.tracks:
            x1, _, x2, y2 = t.box
            path = self._paths.get(t.track_id)
            if path is None:
                path = self._paths[t.track_id] = deque(maxlen=self.points)
            path.append(((x1 + x2) / 2.0, y2))
            self._last_seen[t.track_id] = self._frames
        for track_id in [i for i, seen in self._last_seen.items() if self._frames - seen >= self.forget_after]:
            del self._paths[track_id], self._last_seen[track_id]
        return {t.track_id: tuple(self._paths[t.track_id]) for t in result.tracks}


def draw_counters(out: np.ndarray, counters: Sequence[CounterSpec], result: FrameResult) -> None:
    """Each counter's line or zone on ``out`` (BGR, drawn in place), its totals beside its first point; on a
    moving camera where the result says it now stands in the image (``CounterTotals.points``)."""
    totals = {t.name: t for t in result.counts}
    for spec in counters:
        t = totals.get(spec.name)
        where = spec.points if t is None or t.points is None else t.points
        pts = np.array([[int(round(x)), int(round(y))] for x, y in where], dtype=np.int32)
        cv2.polylines(out, [pts], spec.kind is CounterKind.ZONE, (0, 255, 255), 2)
        label = spec.name if t is None else f"{spec.name} in {t.entered} out {t.exited}" + (
            f" now {t.inside}" if t.inside is not None else "")
        x, y = int(pts[0][0]), int(pts[0][1])
        h, w = out.shape[:2]
        cv2.putText(out, label, (min(max(4, x + 4), w - 8), min(max(16, y + 16), h - 6)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.55, (0, 255, 255), 2)


def draw_trails(out: np.ndarray, trails: TrailMap) -> None:
    """Each track's path on ``out`` (BGR, drawn in place) in its colour, from its oldest point to its newest."""
    for track_id, path in trails.items():
        if len(path) < 2:
            continue
        pts = np.round(np.asarray(path, dtype=np.float64)).astype(np.int32)  # [P, 2]
        cv2.polylines(out, [pts], False, id_colour(track_id), 2, cv2.LINE_AA)


def draw_tracks(image: np.ndarray, result: FrameResult, counters: Sequence[CounterSpec] = (),
                trails: TrailMap | None = None) -> np.ndarray:
    """A copy of ``image`` (BGR) with each track's box and id drawn in its colour, its path under it where
    ``trails`` has one (:class:`Trails`), and ``counters`` (the stream's ``options.counters``) with their totals."""
    out = image.copy()
    draw_counters(out, counters, result)
    if trails:
        draw_trails(out, trails)
    for t in result.tracks:
        x1, y1, x2, y2 = (int(round(v)) for v in t.box)
        colour = id_colour(t.track_id)
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2)
        cv2.putText(out, str(t.track_id), (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 2)
    cv2.putText(out, f"frame {result.frame_index}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
    return out
