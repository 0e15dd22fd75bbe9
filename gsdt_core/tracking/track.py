"""One tracked object: Kalman state, smoothed appearance embedding and lifecycle."""

from __future__ import annotations

from typing import Any

import numpy as np

from gsdt_core.tracking.boxes import xyah_to_xyxy
from gsdt_core.tracking.state_codec import pack_array, unpack_array
from gsdt_core.tracking.track_state import ALLOWED_TRANSITIONS, TrackState


def normalise(embedding: np.ndarray) -> np.ndarray:
    """``[D]`` or ``[N, D]`` -> float32 rows of unit L2 norm (all-zero rows stay zero)."""
    e = np.asarray(embedding, dtype=np.float32)
    norm = np.sqrt(np.einsum("...d,...d->...", e, e))[..., None]
    return e / np.maximum(norm, np.float32(1e-12))


def smooth_embeddings(track_embeddings: np.ndarray, det_embeddings: np.ndarray, momentum: float) -> np.ndarray:
    """Exponential moving average of embeddings, re-normalised, vectorised over K matched pairs.

    ``e = normalise(momentum * e_track + (1 - momentum) * e_det)``; both inputs ``[K, D]`` unit norm,
    output ``[K, D] float32``.
    """
    t = np.asarray(track_embeddings, dtype=np.float32)
    d = np.asarray(det_embeddings, dtype=np.float32)
    return normalise(np.float32(momentum) * t + np.float32(1.0 - momentum) * d)


class Track:
    """A track of one object in one stream.

    Attributes:
        track_id: id within the stream (from 1).
        mean: ``[8] float64`` Kalman state cx, cy, a, h, vcx, vcy, va, vh (original pixels, per frame).
        covariance: ``[8, 8] float64``.
        embedding: ``[D] float32`` unit-norm moving average of matched detections' embeddings.
        score: score of the latest matched detection.
        start_frame: frame the track started in. end_frame: frame of its latest match.
        hits: number of detections matched to it (the starting one included).
    The state changes only through :meth:`mark_matched`, :meth:`mark_lost` and :meth:`mark_removed`.
    """

    __slots__ = ("track_id", "mean", "covariance", "embedding", "score", "start_frame", "end_frame",
                 "hits", "_state")

    def __init__(self, track_id: int, mean: np.ndarray, covariance: np.ndarray, embedding: np.ndarray,
                 score: float, start_frame: int, end_frame: int, hits: int, state: TrackState) -> None:
        mean = np.asarray(mean, dtype=np.float64)
        covariance = np.asarray(covariance, dtype=np.float64)
        embedding = np.asarray(embedding, dtype=np.float32)
        if mean.shape != (8,):
            raise ValueError(f"Track {track_id}: expected mean of shape [8], got {list(mean.shape)}")
        if covariance.shape != (8, 8):
            raise ValueError(f"Track {track_id}: expected covariance of shape [8, 8], got {list(covariance.shape)}")
        if embedding.ndim != 1:
            raise ValueError(f"Track {track_id}: expected embedding of shape [D], got {list(embedding.shape)}")
        self.track_id = int(track_id)
        self.mean = mean
        self.covariance = covariance
        self.embedding = embedding
        self.score = float(score)
        self.start_frame = int(start_frame)
        self.end_frame = int(end_frame)
        self.hits = int(hits)
        self._state = TrackState(state)

    @classmethod
    def start(cls, track_id: int, mean: np.ndarray, covariance: np.ndarray, embedding: np.ndarray,
              score: float, frame_id: int, confirmed: bool) -> Track:
        """A new track from one detection: TRACKED if ``confirmed`` (stream's first frame), else TENTATIVE."""
        state = TrackState.TRACKED if confirmed else TrackState.TENTATIVE
        return cls(track_id, mean, covariance, normalise(embedding), score, frame_id, frame_id, 1, state)

    @property
    def state(self) -> TrackState:
        return self._state

    @property
    def history_length(self) -> int:
        """Frames between the start and the latest match (``end_frame - start_frame``)."""
        return self.end_frame - self.start_frame

    @property
    def box(self) -> np.ndarray:
        """``[4] float64`` x1, y1, x2, y2 in original image pixels, from the Kalman state."""
        return xyah_to_xyxy(self.mean[None, :4])[0]

    def _transition(self, new_state: TrackState) -> None:
        if new_state not in ALLOWED_TRANSITIONS[self._state]:
            allowed = sorted(s.value for s in ALLOWED_TRANSITIONS[self._state])
            raise RuntimeError(f"Track {self.track_id}: transition {self._state.value} -> {new_state.value} "
                               f"is not allowed; expected one of {allowed}")
        self._state = new_state

    def set_prediction(self, mean: np.ndarray, covariance: np.ndarray) -> None:
        """Replace the Kalman state by its one-frame prediction, or by itself moved with the camera (no change of
        lifecycle state)."""
        self.mean = mean
        self.covariance = covariance

    def mark_matched(self, mean: np.ndarray, covariance: np.ndarray, embedding: np.ndarray,
                     score: float, frame_id: int) -> None:
        """Take a matched detection: Kalman-corrected state, smoothed embedding, score.

        TENTATIVE -> TRACKED (second hit), TRACKED -> TRACKED, LOST -> TRACKED (re-found, same id).

        Args:
            mean: ``[8]`` and covariance: ``[8, 8]`` after the Kalman update with the detection.
            embedding: ``[D]`` the new smoothed embedding (:func:`smooth_embeddings` of the old one and
                the detection's).
            score: the detection's score. frame_id: the current frame.
        """
        embedding = np.asarray(embedding, dtype=np.float32)
        if embedding.shape != self.embedding.shape:
            raise ValueError(f"Track {self.track_id}: expected an embedding of shape "
                             f"{list(self.embedding.shape)}, got {list(embedding.shape)}")
        self._transition(TrackState.TRACKED)
        self.mean = mean
        self.covariance = covariance
        self.embedding = embedding
        self.score = float(score)
        self.end_frame = int(frame_id)
        self.hits += 1

    def mark_lost(self) -> None:
        """TRACKED -> LOST: unmatched in this frame."""
        self._transition(TrackState.LOST)

    def mark_removed(self) -> None:
        """Any live state -> REMOVED (the tracker then forgets the track)."""
        self._transition(TrackState.REMOVED)

    def to_dict(self) -> dict[str, Any]:
        """Plain, msgpack-ready map (arrays via :func:`pack_array`)."""
        return {"track_id": self.track_id, "mean": pack_array(self.mean), "covariance": pack_array(self.covariance),
                "embedding": pack_array(self.embedding), "score": self.score, "start_frame": self.start_frame,
                "end_frame": self.end_frame, "hits": self.hits, "state": self._state.value}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Track:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` on missing or malformed fields."""
        expected = {"track_id", "mean", "covariance", "embedding", "score", "start_frame", "end_frame",
                    "hits", "state"}
        if not isinstance(values, dict) or set(values) != expected:
            got = sorted(values) if isinstance(values, dict) else type(values).__name__
            raise ValueError(f"track state: expected keys {sorted(expected)}, got {got}")
        try:
            state = TrackState(values["state"])
        except ValueError as exc:
            raise ValueError(f"track state: expected state in {[s.value for s in TrackState]}, "
                             f"got {values['state']!r}") from exc
        if state is TrackState.REMOVED:
            raise ValueError("track state: a stored track cannot be REMOVED (removed tracks are forgotten)")
        tid = values["track_id"]
        return cls(tid, unpack_array(values["mean"], f"track {tid} mean"),
                   unpack_array(values["covariance"], f"track {tid} covariance"),
                   unpack_array(values["embedding"], f"track {tid} embedding"),
                   values["score"], values["start_frame"], values["end_frame"], values["hits"], state)
