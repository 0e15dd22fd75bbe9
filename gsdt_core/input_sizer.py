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
"""

from __future__ import annotations

from typing import Any

import numpy as np

# the training recipe's default --person-height upper bound, for checkpoints that do not record theirs
DEFAULT_MAX_PERSON_HEIGHT = 150.0
BOXES_NEEDED = 30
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
    """

    def __init__(self, base: tuple[int, int], max_height: float = DEFAULT_MAX_PERSON_HEIGHT,
                 boxes_needed: int = BOXES_NEEDED) -> None:
        if max_height <= 0 or boxes_needed < 1:
            raise ValueError(f"max_height must be > 0 and boxes_needed >= 1, got {max_height}, {boxes_needed}")
        self.base = (int(base[0]), int(base[1]))
        self.max_height = float(max_height)
        self.boxes_needed = int(boxes_needed)
        self.size = self.base
        self.decided = False
        self._heights: list[float] = []  # at most boxes_needed: cleared when the choice is made

    @property
    def median_height(self) -> float | None:
        """The median of the heights collected so far (base-input pixels), None before the first."""
        return float(np.median(self._heights)) if self._heights else None

    def observe(self, heights: np.ndarray, frame_width: int, frame_height: int) -> bool:
        """Collect the heights (original pixels, ``[N]``) of a frame's tracked boxes; returns True when this
        call made the choice (``size`` may have changed)."""
        if self.decided or len(heights) == 0:
            return False
        scale = min(self.base[0] / frame_width, self.base[1] / frame_height)  # the base letterbox's
        room = self.boxes_needed - len(self._heights)
        self._heights.extend(float(h) * scale for h in np.asarray(heights, dtype=np.float64)[:room])
        if len(self._heights) < self.boxes_needed:
            return False
        self.size = choose_size(self.base, float(np.median(self._heights)), self.max_height)
        self.decided = True
        self._heights.clear()
        return True

    def reset(self) -> None:
        """Back to the base size, undecided (the frames changed size: another camera)."""
        self.size = self.base
        self.decided = False
        self._heights.clear()

    def to_dict(self) -> dict[str, Any]:
        return {"base": list(self.base), "max_height": self.max_height, "boxes_needed": self.boxes_needed,
                "size": list(self.size), "decided": self.decided, "heights": list(self._heights)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> InputSizer:
        sizer = cls(tuple(d["base"]), float(d["max_height"]), int(d["boxes_needed"]))
        sizer.size = (int(d["size"][0]), int(d["size"][1]))
        sizer.decided = bool(d["decided"])
        sizer._heights = [float(h) for h in d["heights"]][: sizer.boxes_needed]
        return sizer
