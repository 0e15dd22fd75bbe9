"""A stream's counters, updated with its tracks frame by frame."""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from typing import Any

import numpy as np

from gsdt_core.counting.counter import Counter, CounterTotals, Crossing
from gsdt_core.counting.spec import CounterSpec, check_counters


class StreamCounters:
    """Every counter of one stream (``specs``, names unique), fed each frame's tracked boxes.

    Typical use, after the tracker's update of a frame::

        crossings = counters.update([(o.track_id, o.box) for o in outputs], tracker.track_ids)
        totals = counters.totals()
    """

    def __init__(self, specs: Sequence[CounterSpec], fps: float = 30.0) -> None:
        """``fps``: the stream's frame rate, which a zone's dwell times (``Crossing.dwell_s``) are counted at."""
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self._counters = [Counter(s) for s in check_counters(specs)]
        self._tracked: list[int] = []
        self.fps = float(fps)

    def __len__(self) -> int:
        return len(self._counters)

    @property
    def specs(self) -> tuple[CounterSpec, ...]:
        return tuple(c.spec for c in self._counters)

    def update(self, tracked: Sequence[tuple[int, Sequence[float]]], live: Collection[int]) -> list[Crossing]:
        """One frame: ``tracked`` the (track id, box x1, y1, x2, y2 pixels) of the frame's tracked tracks,
        ``live`` the ids of every track the tracker still holds (tracked, lost, tentative); a counter forgets the
        others. Returns the frame's crossings, in counter then track order."""
        crossings: list[Crossing] = []
        self._tracked = [int(t) for t, _ in tracked]
        boxes = np.array([b for _, b in tracked], dtype=np.float64).reshape(-1, 4)
        for counter in self._counters:
            crossings += [Crossing(counter.spec.name, t, e, None if frames is None else frames / self.fps)
                          for t, e, frames in counter.observe(self._tracked, boxes)]
            counter.keep(live)
        return crossings

    def totals(self) -> list[CounterTotals]:
        """Each counter's totals after the latest frame (zones: who is inside in that frame)."""
        return [c.totals(self._tracked) for c in self._counters]

    def reconfigure(self, specs: Sequence[CounterSpec]) -> None:
        """Count with ``specs`` from the next frame on: a counter given again unchanged (the same spec) keeps its
        totals, what it knows of the tracks and, on a moving camera, its place in the scene; a new or changed one
        starts from zero, drawn in the pixels of the last frame counted; one left out is gone."""
        kept = {c.spec: c for c in self._counters}
        self._counters = [kept.get(s) or Counter(s) for s in check_counters(specs)]

    def forget_tracks(self) -> None:
        """The stream's tracks were dropped (new ids follow): totals stay, what each counter knew of them goes."""
        self._tracked = []
        for counter in self._counters:
            counter.forget_tracks()

    def follow_camera(self, affine: np.ndarray) -> None:
        """The camera moved by ``affine`` ``[2, 3]`` (a similarity, the previous frame's pixels -> this frame's),
        before this frame's :meth:`update`: every line and zone keeps its place in the scene
        (``Counter.follow_camera``)."""
        for counter in self._counters:
            counter.follow_camera(affine)

    def unfollow_camera(self) -> None:
        """Every line and zone is read again as pixels of the coming frames, as drawn (the frames changed size:
        the scene they followed is another's)."""
        for counter in self._counters:
            counter.unfollow_camera()

    def to_dict(self) -> dict[str, Any]:
        return {"tracked": list(self._tracked), "counters": [c.to_dict() for c in self._counters]}

    @classmethod
    def from_dict(cls, specs: Sequence[CounterSpec], data: Mapping[str, Any] | None,
                  fps: float = 30.0) -> StreamCounters:
        """The counters of ``specs`` (at ``fps``) with the state :meth:`to_dict` wrote (None: from zero, e.g. a
        snapshot from before counters)."""
        out = cls(specs, fps)
        if data is None:
            return out
        states = data.get("counters") if isinstance(data, Mapping) else None
        if not isinstance(states, list) or len(states) != len(out._counters):
            raise ValueError(f"stream counters: expected the state of {len(out._counters)} counters, got {data!r}")
        for counter, state in zip(out._counters, states, strict=True):
            counter.load(state)
        out._tracked = [int(t) for t in data.get("tracked", [])]
        return out
