"""Tracking results as JSON lines: one object per frame tracked, frames without tracks included.

    {"frame_index": 7, "tracks": [{"track_id": 3, "box": [101.5, 88.25, 160.0, 270.75], "score": 0.8731,
     "state": "tracked"}]}

``box`` is x1, y1, x2, y2 in the frame's pixels (2 decimals; the score 4, as the MOT rows), and each track has
the fields of the service's results (``api_schemas.TrackOut``), so one parser reads both. Unlike MOT rows, a frame
that was tracked and held no one has its line (``"tracks": []``), and a track's ``state`` is kept.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gsdt_core.io.result_file import ResultFile


def frame_record(frame_index: int, ids: Sequence[int], boxes_xyxy: Sequence[Sequence[float]],
                 scores: Sequence[float], states: Sequence[str], counts: Sequence[dict[str, Any]] = (),
                 count_events: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """One frame's line as a dict: ``{"frame_index": ..., "tracks": [{"track_id", "box", "score", "state"}]}``
    (boxes ``[K, 4]`` x1, y1, x2, y2 rounded to 2 decimals, scores to 4); a stream with counters also has
    ``"counts"`` (``{"name", "kind", "entered", "exited", "inside", "points"}`` each) and ``"count_events"``
    (``{"counter", "track_id", "event", "dwell_s"}``), the fields of the service's result.

    Raises ValueError when the sequences differ in length."""
    if not len(ids) == len(boxes_xyxy) == len(scores) == len(states):
        raise ValueError(f"expected ids, boxes, scores and states of one length, got {len(ids)}, "
                         f"{len(boxes_xyxy)}, {len(scores)} and {len(states)}")
    tracks = [{"track_id": int(i), "box": [round(float(v), 2) for v in box], "score": round(float(s), 4),
               "state": str(state)}
              for i, box, s, state in zip(ids, boxes_xyxy, scores, states, strict=True)]
    record: dict[str, Any] = {"frame_index": int(frame_index), "tracks": tracks}
    if counts:
        record["counts"] = [dict(c) for c in counts]
        record["count_events"] = [dict(e) for e in count_events]
    return record


class JsonlResultWriter(ResultFile):
    """Write one JSON line per frame (a context manager); ``frames_written`` counts them."""

    def __init__(self, path: Path | str) -> None:
        """Open (create or truncate) ``path``; its parent folders are created."""
        super().__init__(path)
        self.frames_written = 0

    def write_record(self, record: dict[str, Any]) -> None:
        """The line of one frame, as :func:`frame_record` (or ``TrackedFrame.to_dict``) makes it; raises
        ValueError when the writer is closed."""
        self._write(json.dumps(record, separators=(",", ":")) + "\n")
        self.frames_written += 1
