"""Synthetic detection streams for the tracker tests (no network): people as moving boxes.

Each person has a fixed random unit embedding; every detection of it adds small Gaussian noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EMB_DIM = 64


def unit_vector(rng: np.random.Generator, dim: int = EMB_DIM) -> np.ndarray:
    """``[dim] float32`` random direction."""
    v = rng.normal(size=dim).astype(np.float32)
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class Person:
    """A box ``w x h`` whose top-left corner moves from ``start`` by ``velocity`` px per frame.

    Visible on frames ``first..last`` (1-based, inclusive) except those in ``hidden``.
    """

    embedding: np.ndarray
    start: tuple[float, float]
    velocity: tuple[float, float] = (0.0, 0.0)
    size: tuple[float, float] = (50.0, 120.0)
    first: int = 1
    last: int = 10**9
    hidden: frozenset[int] = frozenset()
    score: float = 0.9

    def box(self, frame: int) -> np.ndarray | None:
        """``[4] float32`` x1, y1, x2, y2 at ``frame``, or None when not visible."""
        if not self.first <= frame <= self.last or frame in self.hidden:
            return None
        t = frame - self.first
        x1 = self.start[0] + self.velocity[0] * t
        y1 = self.start[1] + self.velocity[1] * t
        return np.array([x1, y1, x1 + self.size[0], y1 + self.size[1]], dtype=np.float32)


def frame_detections(people: list[Person], frame: int, rng: np.random.Generator,
                     noise: float = 0.02) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detections of the visible people: boxes ``[N, 4]``, scores ``[N]``, embeddings ``[N, D]``."""
    boxes, scores, embs = [], [], []
    for p in people:
        b = p.box(frame)
        if b is None:
            continue
        e = p.embedding + noise * rng.normal(size=p.embedding.shape).astype(np.float32)
        boxes.append(b)
        scores.append(p.score)
        embs.append(e / np.linalg.norm(e))
    if not boxes:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros((0, EMB_DIM), np.float32)
    return np.stack(boxes), np.array(scores, np.float32), np.stack(embs).astype(np.float32)


def nearest_id(outputs: list, box: np.ndarray) -> int | None:
    """Id of the output whose box centre is nearest ``box``'s centre (None if no output)."""
    if not outputs:
        return None
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    dist = [((o.box[0] + o.box[2]) / 2 - cx) ** 2 + ((o.box[1] + o.box[3]) / 2 - cy) ** 2 for o in outputs]
    return outputs[int(np.argmin(dist))].track_id
