"""The lifecycle of one track: a single enum, changed only by :class:`gsdt_core.tracking.track.Track`."""

from __future__ import annotations

from enum import Enum


class TrackState(str, Enum):
    """Where a track stands in its lifecycle.

    TENTATIVE: started from an unmatched high detection after the stream's first frame; confirmed on its
        second hit, removed if the next frame does not match it.
    TRACKED: confirmed and matched in the latest frame.
    LOST: confirmed, unmatched in the latest frame(s); kept (Kalman-predicted) for ``max_lost_frames``.
    REMOVED: finished; the tracker forgets it at the end of the frame in which it got this state.
    """

    TENTATIVE = "tentative"
    TRACKED = "tracked"
    LOST = "lost"
    REMOVED = "removed"


# Allowed transitions (from -> set of to). TRACKED -> TRACKED is a matched track matched again.
ALLOWED_TRANSITIONS: dict[TrackState, frozenset[TrackState]] = {
    TrackState.TENTATIVE: frozenset({TrackState.TRACKED, TrackState.REMOVED}),
    TrackState.TRACKED: frozenset({TrackState.TRACKED, TrackState.LOST, TrackState.REMOVED}),
    TrackState.LOST: frozenset({TrackState.TRACKED, TrackState.REMOVED}),
    TrackState.REMOVED: frozenset(),
}
