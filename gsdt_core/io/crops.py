"""Each track's best view as an image file: the crop of its highest-scoring box, written when the track ends.

A gallery of the people a stream saw, one JPEG a track (``<track id>.jpg``), for a person to look through or a
re-identification system to index. Memory is one crop per track held by the tracker (tentative, tracked or
lost): a track's crop is written and forgotten once the tracker lets the track go, and the rest on ``close``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

MIN_CROP_SIDE = 8  # pixels: a box narrower or shorter than this inside the image gives no crop
JPEG_QUALITY = 90


@dataclass
class _Best:
    score: float
    frame_index: int
    crop: np.ndarray  # BGR uint8 [h, w, 3], a copy


class BestCrops:
    """The crop of each track's highest-scoring box so far, written to ``folder/<track id>.jpg`` when the track
    is no longer held (:meth:`update`'s ``held``) or on :meth:`close`. ``folder`` is created if missing."""

    def __init__(self, folder: Path | str) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._best: dict[int, _Best] = {}
        self.written = 0

    def __len__(self) -> int:
        """Tracks whose crop is held (not written yet)."""
        return len(self._best)

    def update(self, frame_index: int, image: np.ndarray,
               tracks: Iterable[tuple[int, tuple[float, float, float, float], float]],
               held: Iterable[int]) -> None:
        """One frame: ``image`` BGR ``[H, W, 3]``, its ``(track id, box x1, y1, x2, y2 in the image's pixels,
        score)`` of the tracks seen in it; ``held``: the ids the tracker still holds after it (the others' crops
        are written now)."""
        h, w = image.shape[:2]
        for track_id, box, score in tracks:
            best = self._best.get(track_id)
            if best is not None and best.score >= score:
                continue
            x1, y1 = max(int(np.floor(box[0])), 0), max(int(np.floor(box[1])), 0)
            x2, y2 = min(int(np.ceil(box[2])), w), min(int(np.ceil(box[3])), h)
            if x2 - x1 < MIN_CROP_SIDE or y2 - y1 < MIN_CROP_SIDE:
                continue
            self._best[track_id] = _Best(float(score), frame_index, image[y1:y2, x1:x2].copy())
        kept = set(held)
        for track_id in [i for i in self._best if i not in kept]:
            self._write(track_id)

    def close(self) -> None:
        """Write the crops still held (the tracks alive at the end)."""
        for track_id in list(self._best):
            self._write(track_id)

    def _write(self, track_id: int) -> None:
        best = self._best.pop(track_id)
        path = self.folder / f"{track_id}.jpg"
        if not cv2.imwrite(str(path), best.crop, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
            raise OSError(f"could not write the crop of track {track_id} to {path}")
        self.written += 1
