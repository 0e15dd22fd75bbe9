"""What the tracker reports for one track in one frame."""

from __future__ import annotations

from dataclasses import dataclass

from gsdt_core.tracking.track_state import TrackState


@dataclass(frozen=True)
class TrackOutput:
    """One output track of one frame.

    Attributes:
        track_id: the stream's id of the track (from 1).
        box: x1, y1, x2, y2 in original image pixels, from the Kalman-filtered state.
        score: detection score of the track's latest matched detection, in [0, 1].
        state: the track's state (output tracks are TRACKED).
    """

    track_id: int
    box: tuple[float, float, float, float]
    score: float
    state: TrackState
