"""A stream's network input size chosen from the people it tracks (``StreamOptions.input_size="auto"``).

Why: the model learned people whose median height in the network input was 40-150 px (the training recipe's
``--person-height``, stored in new checkpoints as ``extras.person_height``). A near-field camera letterboxed to
the default 768x576 shows people taller than that; the model then finds their heads, torsos and legs as well
(several boxes per person) and tracks them worse and slower than at a smaller input (the model card's "Input
size": TUD-Stadtmitte, people ~185 px at 768x576, MOTA 59 there and 82-92 at 640x480-512x384), while small,
far people want the full size.

How: a stream starts at the engine's input (the base). From its first confirmed, matched tracks the sizer
collects box heights, in base-input pixels, until it has ``boxes_needed`` of them; then it takes the largest
rung of the base (x1, x5/6, x2/3, x1/2, each side a multiple of 32) at which their median is no taller than the
tallest median the model was trained on, and the stream keeps that size. It decides once: a size that changed
every few frames would change the detections and embeddings the tracks are matched on. Frames of a new size
(another camera) start it over (:meth:`InputSizer.reset`).

The probe: people much taller than the model learned are not seen whole at the base, only their parts, whose
boxes are short; on all of TUD-Stadtmitte (people ~260 px at 768x576 in its first frames) the tracked boxes had a
median of 135 px, and the stream stayed at 768x576 (HOTA 36, MOTA 14). So while it is undecided, a stream's frame
is also run at the smallest rung (``probe_size``, a quarter of the pixels), where such people fit, and the heights
of its confident detections there are collected as well (at most ``PROBE_FRAMES`` frames): parts only ever make
people look shorter, so the decision takes the larger of the two medians (the probe's when it holds at least half
``boxes_needed`` heights), and a full probe whose median is taller than the model learned decides at once. Far
people the probe misses leave it short of heights and the tracked boxes decide alone, as before.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# the training recipe's default --person-height upper bound, for checkpoints that do not record theirs
DEFAULT_MAX_PERSON_HEIGHT = 150.0
BOXES_NEEDED = 30
PROBE_FRAMES = 30  # frames an undecided stream is also measured at the probe size, at most
RUNG_FACTORS = (1.0, 5 / 6, 2 / 3, 1 / 2)
MIN_SIDE = 64


def size_rungs(base: tuple[int, int]) -> list[tuple[int, int]]:
    """The sizes a stream of network input ``base`` (width, height) may move to, largest first: ``base`` scaled
    by :data:`RUNG_FACTORS`, each side rounded to a multiple of 32 and at least 64, duplicates dropped."""
    rungs: list[tuple[int, int]] = []
    for f in RUNG_FACTORS:
        size = tuple(max(MIN_SIDE, int(round(side * f / 32)) * 32) for side in base)
        if size not in rungs:
            rungs.append((size[0], size[1]))
    return rungs


def choose_size(base: tuple[int, int], median_height: float, max_height: float) -> tuple[int, int]:
    """The largest rung of ``base`` at which people of ``median_height`` (pixels at ``base``) are no taller than
    ``max_height``; the smallest rung when none is."""
    rungs = size_rungs(base)
    for size in rungs:
        if median_height * size[1] / base[1] <= max_height:
            return size
    return rungs[-1]


class InputSizer:
    """The input-size choice of one stream.

    Args:
        base: ``(width, height)`` the stream starts at (the engine's input).
        max_height: the tallest median person height (network-input pixels) the model was trained on.
        boxes_needed: tracked boxes to collect before deciding.

    Attributes:
        size: the stream's network input now, ``(width, height)``.
        decided: whether ``size`` is final.
        probe_size: the smallest rung, where the probe measures people (module docstring).
    """

    def __init__(self, base: tuple[int, int], max_height: float = DEFAULT_MAX_PERSON_HEIGHT,
                 boxes_needed: int = BOXES_NEEDED) -> None:
        if max_height <= 0 or boxes_needed < 1:
            raise ValueError(f"max_height must be > 0 and boxes_needed >= 1, got {max_height}, {boxes_needed}")
        self.base = (int(base[0]), int(base[1]))
        self.max_height = float(max_height)
        self.boxes_needed = int(boxes_needed)
        self.probe_size = size_rungs(self.base)[-1]
        self.size = self.base
        self.decided = False
        self._heights: list[float] = []  # at most boxes_needed: cleared when the choice is made
        self._probe: list[float] = []  # the probe's, at most boxes_needed, cleared with the above
        self._probed_frames = 0

    @property
    def median_height(self) -> float | None:
        """The median of the tracked heights collected so far (base-input pixels), None before the first."""
        return float(np.median(self._heights)) if self._heights else None

    @property
    def probe_median_height(self) -> float | None:
        """The median of the probe's heights collected so far (base-input pixels), None before the first."""
        return float(np.median(self._probe)) if self._probe else None

    @property
    def wants_probe(self) -> bool:
        """Whether the stream's next frame should also be measured at ``probe_size``: undecided, the probe short
        of heights and within its ``PROBE_FRAMES`` frames, and the base larger than the probe."""
        return (not self.decided and self.probe_size != self.base and len(self._probe) < self.boxes_needed
                and self._probed_frames < PROBE_FRAMES)

    def _base_heights(self, heights: np.ndarray, frame_width: int, frame_height: int, room: int) -> list[float]:
        scale = min(self.base[0] / frame_width, self.base[1] / frame_height)  # the base letterbox's
        return [float(h) * scale for h in np.asarray(heights, dtype=np.float64).reshape(-1)[:room]]

    def _decide(self, median: float) -> None:
        self.size = choose_size(self.base, median, self.max_height)
        self.decided = True
        self._heights.clear()
        self._probe.clear()

    def observe(self, heights: np.ndarray, frame_width: int, frame_height: int) -> bool:
        """Collect the heights (original pixels, ``[N]``) of a frame's tracked boxes; returns True when this
        call made the choice (``size`` may have changed)."""
        if self.decided or len(heights) == 0:
            return False
        self._heights.extend(self._base_heights(heights, frame_width, frame_height,
                                                self.boxes_needed - len(self._heights)))
        if len(self._heights) < self.boxes_needed:
            return False
        median = float(np.median(self._heights))
        if len(self._probe) >= max(1, self.boxes_needed // 2):  # parts only make people look shorter
            median = max(median, self.probe_median_height or 0.0)
        self._decide(median)
        return True

    def observe_probe(self, heights: np.ndarray, frame_width: int, frame_height: int) -> bool:
        """Collect the heights (original pixels, ``[N]``) of a frame's confident detections at ``probe_size``
        (one call per probed frame, boxes or not); returns True when this call made the choice: a full probe
        whose median is taller than the model learned (the larger of it and the tracked median decides)."""
        if not self.wants_probe:
            return False
        self._probed_frames += 1
        self._probe.extend(self._base_heights(heights, frame_width, frame_height,
                                              self.boxes_needed - len(self._probe)))
        probe = self.probe_median_height or 0.0
        if len(self._probe) < self.boxes_needed or probe <= self.max_height:
            return False
        self._decide(max(probe, self.median_height or 0.0))
        return True

    def reset(self) -> None:
        """Back to the base size, undecided (the frames changed size: another camera)."""
        self.size = self.base
        self.decided = False
        self._heights.clear()
        self._probe.clear()
        self._probed_frames = 0

    def to_dict(self) -> dict[str, Any]:
        return {"base": list(self.base), "max_height": self.max_height, "boxes_needed": self.boxes_needed,
                "size": list(self.size), "decided": self.decided, "heights": list(self._heights),
                "probe": list(self._probe), "probed_frames": self._probed_frames}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> InputSizer:
        sizer = cls(tuple(d["base"]), float(d["max_height"]), int(d["boxes_needed"]))
        sizer.size = (int(d["size"][0]), int(d["size"][1]))
        sizer.decided = bool(d["decided"])
        sizer._heights = [float(h) for h in d["heights"]][: sizer.boxes_needed]
        # a snapshot from before the probe has none: the stream goes on probing from here
        sizer._probe = [float(h) for h in d.get("probe", [])][: sizer.boxes_needed]
        sizer._probed_frames = int(d.get("probed_frames", 0))
        return sizer
