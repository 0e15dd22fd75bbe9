"""The online tracker of one stream: FairMOT/GSDT association (paper Section III-E)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from gsdt_core.tracking import kalman, state_codec
from gsdt_core.tracking.boxes import xyah_to_xyxy, xyxy_to_xyah
from gsdt_core.tracking.config import TrackerConfig
from gsdt_core.tracking.matching import embedding_distance, fuse_motion, iou_distance, linear_assignment
from gsdt_core.tracking.track import Track, normalise, smooth_embeddings
from gsdt_core.tracking.track_output import TrackOutput
from gsdt_core.tracking.track_state import TrackState


def part_boxes(boxes: np.ndarray, scores: np.ndarray, embeddings: np.ndarray, containment: float,
               height_ratio: float, similarity: float = -1.0) -> np.ndarray:
    """Which detections are parts of a higher-scoring detection of the same person (a head or legs box inside
    a body box).

    Detection ``i`` is a part when some ``j`` with a higher score (ties: the earlier index wins) holds at least
    ``containment`` of ``i``'s own area (``area(i & j) / area(i)``), ``i`` is at most ``height_ratio`` as tall
    as ``j``, and the cosine similarity of their embeddings is at least ``similarity``.

    Args:
        boxes: ``[N, 4]`` x1, y1, x2, y2 (any units, non-empty boxes).
        scores: ``[N]`` detection scores.
        embeddings: ``[N, D]`` unit-norm identity embeddings.
        containment: in (0, 1]. height_ratio: in [0, 1]. similarity: in [-1, 1].

    Returns:
        ``[N] bool``, True for the parts.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    n = b.shape[0]
    if n < 2:
        return np.zeros(n, dtype=bool)
    s = np.asarray(scores, dtype=np.float64)
    ix = np.maximum(np.minimum(b[:, None, 2], b[None, :, 2]) - np.maximum(b[:, None, 0], b[None, :, 0]), 0.0)
    iy = np.maximum(np.minimum(b[:, None, 3], b[None, :, 3]) - np.maximum(b[:, None, 1], b[None, :, 1]), 0.0)
    height = b[:, 3] - b[:, 1]
    area = (b[:, 2] - b[:, 0]) * height
    inside = ix * iy >= containment * area[:, None]  # [i, j]: i lies inside j
    smaller = height[:, None] <= height_ratio * height[None, :]
    order = np.arange(n)
    stronger = (s[None, :] > s[:, None]) | ((s[None, :] == s[:, None]) & (order[None, :] < order[:, None]))
    related = inside & smaller & stronger
    if similarity > -1.0 and related.any():
        e = np.asarray(embeddings, dtype=np.float32)
        related &= (e @ e.T) >= similarity
    return related.any(axis=1)


class Tracker:
    """Turns per-frame detections of one stream into tracks with ids that stay stable.

    Per frame (:meth:`update`):
      0. drop detections with ``score <= det_thresh`` (or an empty box), then part boxes (:func:`part_boxes`: a
         head or legs box inside a higher-scoring body box; when ``part_height_ratio > 0``); split the rest into
         high (``score >= high_thresh``) and low ones; Kalman-predict every track (a lost track's height velocity
         is zeroed first);
      1. tracked + lost tracks vs high detections: embedding cosine distance fused with Kalman gating,
         Hungarian assignment, threshold ``embedding_thresh``; matched lost tracks are re-found;
      2. remaining tracked (not lost) tracks vs remaining high detections: ``1 - IoU``, threshold ``iou_thresh``;
      2b. tracked tracks still unmatched vs low detections: ``1 - IoU``, threshold ``iou_thresh`` (ByteTrack's
         second association: an occluded person's weak detection carries its track on; the track keeps its
         embedding, since a weak detection's appearance is mostly the occluder's); tracked tracks still unmatched
         become lost; low detections left over are dropped;
      3. tentative tracks vs remaining high detections: ``1 - IoU``, threshold ``tentative_iou_thresh``;
         matched ones are confirmed, unmatched ones removed;
      4. remaining high detections with ``score >= new_track_thresh`` start tracks (confirmed at once on the
         stream's first frame, tentative otherwise);
      5. lost tracks unmatched for more than :attr:`max_lost_frames` are removed; duplicates between
         tracked/tentative and lost tracks (``1 - IoU < duplicate_iou_dist``) lose the shorter history;
         removed tracks are forgotten, so memory is bounded however long the stream runs.

    Ids are numbered from 1 per instance. Tracks are kept in id order, which fixes every tie-break.
    """

    def __init__(self, config: TrackerConfig | None = None, frame_rate: float = 30.0) -> None:
        """
        Args:
            config: thresholds and weights (defaults of the released FairMOT/GSDT code).
            frame_rate: frames per second of the stream (> 0); scales how long lost tracks are kept.
        """
        if config is None:
            config = TrackerConfig()
        if not isinstance(config, TrackerConfig):
            raise TypeError(f"Tracker: expected a TrackerConfig, got {type(config).__name__}")
        if isinstance(frame_rate, bool) or not isinstance(frame_rate, (int, float)) \
                or not math.isfinite(frame_rate) or frame_rate <= 0:
            raise ValueError(f"Tracker: expected a finite frame_rate > 0, got {frame_rate!r}")
        self._config = config
        self._frame_rate = float(frame_rate)
        self._max_lost_frames = int(self._frame_rate / 30.0 * config.track_buffer)
        self._frame_id = 0
        self._next_id = 1
        self._tracks: list[Track] = []  # live tracks (never REMOVED after update returns), ids ascending

    # ------------------------------------------------------------------ properties
    @property
    def config(self) -> TrackerConfig:
        return self._config

    @property
    def frame_rate(self) -> float:
        return self._frame_rate

    @property
    def frame_id(self) -> int:
        """Number of frames processed so far (the latest frame's 1-based index; 0 before any)."""
        return self._frame_id

    @property
    def max_lost_frames(self) -> int:
        """Frames a lost track is kept: ``int(frame_rate / 30 * config.track_buffer)``."""
        return self._max_lost_frames

    @property
    def next_track_id(self) -> int:
        """The id the next new track will get."""
        return self._next_id

    @property
    def num_tracks(self) -> int:
        """Number of tracks held in memory (tentative + tracked + lost)."""
        return len(self._tracks)

    @property
    def track_ids(self) -> frozenset[int]:
        """Ids of the tracks held in memory (tentative + tracked + lost)."""
        return frozenset(t.track_id for t in self._tracks)

    @property
    def state_counts(self) -> dict[TrackState, int]:
        """Tracks held per state (REMOVED is always 0: removed tracks are forgotten)."""
        counts = {state: 0 for state in TrackState}
        for t in self._tracks:
            counts[t.state] += 1
        return counts

    # ------------------------------------------------------------------ per frame
    def update(self, boxes: np.ndarray, scores: np.ndarray, embeddings: np.ndarray) -> list[TrackOutput]:
        """Associate one frame's detections and advance the tracks.

        Args:
            boxes: ``[N, 4] float32`` x1, y1, x2, y2 in original image pixels.
            scores: ``[N] float32`` detection scores in [0, 1].
            embeddings: ``[N, D] float32`` identity embeddings (re-normalised here to unit L2 norm).

        Returns:
            The confirmed tracks matched in this frame, in id order, without boxes of area
            ``<= min_box_area`` or with ``w / h > max_aspect_ratio`` (that filter affects output only).
        """
        boxes, scores, embeddings = self._validate(boxes, scores, embeddings)
        cfg = self._config
        self._frame_id += 1
        frame = self._frame_id

        w = boxes[:, 2] - boxes[:, 0]
        h = boxes[:, 3] - boxes[:, 1]
        keep = (scores > cfg.det_thresh) & (w > 0) & (h > 0)
        boxes, scores, embeddings = boxes[keep], scores[keep], normalise(embeddings[keep])
        if cfg.part_height_ratio > 0.0 and boxes.shape[0] > 1:
            whole = ~part_boxes(boxes, scores, embeddings, cfg.part_containment, cfg.part_height_ratio,
                                cfg.part_similarity)
            boxes, scores, embeddings = boxes[whole], scores[whole], embeddings[whole]
        det_xyah = xyxy_to_xyah(boxes)
        indices = np.arange(boxes.shape[0], dtype=np.int64)
        high = scores >= cfg.high_thresh
        remaining, low = indices[high], indices[~high]

        self._predict_all()

        # Stage 1: appearance + motion gate, confirmed tracks (tracked and lost), high detections.
        pool = [t for t in self._tracks if t.state in (TrackState.TRACKED, TrackState.LOST)]
        if pool and remaining.size:
            cost = embedding_distance(np.array([t.embedding for t in pool]), embeddings[remaining])
            cost = fuse_motion(cost, np.array([t.mean for t in pool]), np.array([t.covariance for t in pool]),
                               det_xyah[remaining], cfg.gating_threshold, cfg.embedding_weight)
            first = linear_assignment(cost, cfg.embedding_thresh)
            self._apply_matches([pool[i] for i in first.matches[:, 0]], remaining[first.matches[:, 1]],
                                det_xyah, embeddings, scores)
            unmatched_pool = [pool[i] for i in first.unmatched_rows]
            remaining = remaining[first.unmatched_cols]
        else:
            unmatched_pool = pool

        # Stage 2: IoU, tracked (not lost) tracks left over from stage 1, high detections.
        r_tracked = [t for t in unmatched_pool if t.state is TrackState.TRACKED]
        remaining, r_tracked = self._iou_stage(r_tracked, remaining, cfg.iou_thresh, boxes, det_xyah, embeddings,
                                               scores)
        # Stage 2b: IoU, tracked tracks still unmatched, low detections (they continue tracks, nothing else).
        _, r_tracked = self._iou_stage(r_tracked, low, cfg.iou_thresh, boxes, det_xyah, embeddings, scores,
                                       keep_embedding=True)
        for t in r_tracked:
            t.mark_lost()

        # Stage 3: IoU, tentative tracks (one hit so far), high detections; unmatched ones are removed.
        tentative = [t for t in self._tracks if t.state is TrackState.TENTATIVE]
        remaining, unconfirmed = self._iou_stage(tentative, remaining, cfg.tentative_iou_thresh, boxes, det_xyah,
                                                 embeddings, scores)
        for t in unconfirmed:
            t.mark_removed()

        # Stage 4: new tracks, from high detections only.
        self._start_tracks(remaining[scores[remaining] >= cfg.new_track_thresh], det_xyah, embeddings, scores)

        # Stage 5: expire lost tracks, remove duplicates, forget removed tracks.
        for t in self._tracks:
            if t.state is TrackState.LOST and frame - t.end_frame > self._max_lost_frames:
                t.mark_removed()
        self._remove_duplicates()
        self._tracks = [t for t in self._tracks if t.state is not TrackState.REMOVED]
        return self._outputs()

    def node_tracks(self) -> tuple[np.ndarray, np.ndarray]:
        """Tracks matched or started in the latest frame (TRACKED or TENTATIVE), in id order.

        These are the graph's tracklet nodes for the next frame.

        Returns:
            ids ``[T] int64`` and boxes ``[T, 4] float32`` x1, y1, x2, y2 in original image pixels (Kalman
            state after this frame's correction).
        """
        chosen = [t for t in self._tracks
                  if t.state in (TrackState.TRACKED, TrackState.TENTATIVE) and t.end_frame == self._frame_id]
        ids = np.array([t.track_id for t in chosen], dtype=np.int64)
        return ids, self._boxes(chosen).astype(np.float32)

    def apply_camera_motion(self, affine: np.ndarray) -> None:
        """The camera moved between the previous frame and the next one: ``affine [2, 3]`` maps the previous
        frame's pixels to the next's (a similarity; ``gsdt_core.camera_motion``). Every track's Kalman state moves
        with it (:func:`kalman.warp`), before the next :meth:`update` predicts and matches, so that a panning or
        shaking camera does not carry its motion into the tracks'."""
        if self._tracks:
            self._set_states(*kalman.warp(*self._states(), affine))

    def clear(self) -> None:
        """Forget every track. The frame count goes on and ids are never reused: a track after this gets an id
        no track before it had."""
        self._tracks = []

    def reconfigure(self, config: TrackerConfig) -> None:
        """Track with ``config`` from the next frame on (thresholds, how long a lost track is kept); the tracks,
        their ids and the frame count are kept. A lost track already older than the new limit ends next frame."""
        if not isinstance(config, TrackerConfig):
            raise TypeError(f"Tracker.reconfigure: expected a TrackerConfig, got {type(config).__name__}")
        self._config = config
        self._max_lost_frames = int(self._frame_rate / 30.0 * config.track_buffer)

    def continue_numbering(self, other: Tracker) -> None:
        """Take over ``other``'s frame count and id counter (this tracker must be new: no frame, no track), so
        that its frames count on from ``other``'s and its tracks get ids that no track of ``other`` had."""
        if self._frame_id or self._tracks or self._next_id != 1:
            raise ValueError("continue_numbering: this tracker has run already")
        self._frame_id, self._next_id = other._frame_id, other._next_id

    # ------------------------------------------------------------------ serialisation
    def to_bytes(self) -> bytes:
        """msgpack bytes of the complete state; :meth:`from_bytes` restores it bit-exactly."""
        state: dict[str, Any] = {
            "config": self._config.to_dict(),
            "frame_rate": self._frame_rate,
            "frame_id": self._frame_id,
            "next_id": self._next_id,
            "tracks": [t.to_dict() for t in self._tracks],
        }
        return state_codec.dumps(state)

    @classmethod
    def from_bytes(cls, data: bytes) -> Tracker:
        """Restore a tracker written by :meth:`to_bytes`; raises ``ValueError`` on malformed input."""
        state = state_codec.loads(data)
        expected = {"config", "frame_rate", "frame_id", "next_id", "tracks"}
        if set(state) != expected:
            raise ValueError(f"tracker state: expected keys {sorted(expected)}, got {sorted(state)}")
        if not isinstance(state["config"], dict):
            raise ValueError(f"tracker state: expected config as a map, got {type(state['config']).__name__}")
        tracker = cls(TrackerConfig.from_dict(state["config"]), frame_rate=state["frame_rate"])
        frame_id, next_id, tracks = state["frame_id"], state["next_id"], state["tracks"]
        if not isinstance(frame_id, int) or frame_id < 0:
            raise ValueError(f"tracker state: expected frame_id as an int >= 0, got {frame_id!r}")
        if not isinstance(next_id, int) or next_id < 1:
            raise ValueError(f"tracker state: expected next_id as an int >= 1, got {next_id!r}")
        if not isinstance(tracks, list):
            raise ValueError(f"tracker state: expected tracks as a list, got {type(tracks).__name__}")
        restored = [Track.from_dict(t) for t in tracks]
        ids = [t.track_id for t in restored]
        if ids != sorted(set(ids)) or (ids and ids[-1] >= next_id):
            raise ValueError(f"tracker state: expected unique ascending track ids below next_id {next_id}, got {ids}")
        dims = {t.embedding.shape[0] for t in restored}
        if len(dims) > 1:
            raise ValueError(f"tracker state: expected one embedding size for all tracks, got {sorted(dims)}")
        tracker._frame_id = frame_id
        tracker._next_id = next_id
        tracker._tracks = restored
        return tracker

    # ------------------------------------------------------------------ helpers
    def _validate(self, boxes: np.ndarray, scores: np.ndarray,
                  embeddings: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        boxes = np.asarray(boxes, dtype=np.float64)
        scores = np.asarray(scores, dtype=np.float64)
        embeddings = np.asarray(embeddings, dtype=np.float32)
        if boxes.size == 0 and boxes.ndim <= 2:
            boxes = boxes.reshape(0, 4)
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise ValueError(f"Tracker.update: expected boxes of shape [N, 4] (x1, y1, x2, y2), "
                             f"got {list(boxes.shape)}")
        n = boxes.shape[0]
        if scores.shape != (n,):
            raise ValueError(f"Tracker.update: expected scores of shape [{n}], got {list(scores.shape)}")
        if n == 0 and embeddings.size == 0:
            dim = self._tracks[0].embedding.shape[0] if self._tracks else 0
            embeddings = embeddings.reshape(0, embeddings.shape[-1] if embeddings.ndim == 2 else dim)
        if embeddings.ndim != 2 or embeddings.shape[0] != n:
            raise ValueError(f"Tracker.update: expected embeddings of shape [{n}, D], got {list(embeddings.shape)}")
        if self._tracks and n and embeddings.shape[1] != self._tracks[0].embedding.shape[0]:
            raise ValueError(f"Tracker.update: expected embeddings of size D={self._tracks[0].embedding.shape[0]} "
                             f"(as this stream's tracks), got D={embeddings.shape[1]}")
        for name, arr in (("boxes", boxes), ("scores", scores), ("embeddings", embeddings)):
            if not np.isfinite(arr).all():
                raise ValueError(f"Tracker.update: expected finite {name}, got NaN or inf")
        return boxes, scores, embeddings

    @staticmethod
    def _boxes(tracks: list[Track]) -> np.ndarray:
        """``[T, 4] float64`` x1, y1, x2, y2 of the tracks' Kalman states."""
        if not tracks:
            return np.zeros((0, 4))
        return xyah_to_xyxy(np.array([t.mean[:4] for t in tracks]))

    def _predict_all(self) -> None:
        if not self._tracks:
            return
        mean, cov = self._states()
        lost = np.array([t.state is TrackState.LOST for t in self._tracks])
        mean[lost, 7] = 0.0  # a lost track keeps its height (FairMOT multi_predict)
        self._set_states(*kalman.predict(mean, cov))

    def _states(self) -> tuple[np.ndarray, np.ndarray]:
        """Every track's Kalman mean ``[T, 8]`` and covariance ``[T, 8, 8]`` (new arrays)."""
        return np.array([t.mean for t in self._tracks]), np.array([t.covariance for t in self._tracks])

    def _set_states(self, mean: np.ndarray, cov: np.ndarray) -> None:
        for i, t in enumerate(self._tracks):
            t.set_prediction(mean[i], cov[i])

    def _iou_stage(self, tracks: list[Track], remaining: np.ndarray, thresh: float, boxes: np.ndarray,
                   det_xyah: np.ndarray, embeddings: np.ndarray, scores: np.ndarray,
                   keep_embedding: bool = False) -> tuple[np.ndarray, list[Track]]:
        """Match ``tracks`` to detections ``remaining`` (indices) by ``1 - IoU <= thresh`` and apply the matches
        (``keep_embedding``: the tracks' embeddings are not moved towards the detections').

        Returns:
            the detections left (indices) and the tracks left unmatched (in their order).
        """
        if not tracks or not remaining.size:
            return remaining, tracks
        result = linear_assignment(iou_distance(self._boxes(tracks), boxes[remaining]), thresh)
        self._apply_matches([tracks[i] for i in result.matches[:, 0]], remaining[result.matches[:, 1]],
                            det_xyah, embeddings, scores, keep_embedding)
        return remaining[result.unmatched_cols], [tracks[i] for i in result.unmatched_rows]

    def _apply_matches(self, tracks: list[Track], det_idx: np.ndarray, det_xyah: np.ndarray,
                       embeddings: np.ndarray, scores: np.ndarray, keep_embedding: bool = False) -> None:
        if not tracks:
            return
        mean, cov = kalman.update(np.array([t.mean for t in tracks]), np.array([t.covariance for t in tracks]),
                                  det_xyah[det_idx])
        previous = np.array([t.embedding for t in tracks])
        smoothed = previous if keep_embedding else smooth_embeddings(previous, embeddings[det_idx],
                                                                     self._config.embedding_momentum)
        for i, (t, d) in enumerate(zip(tracks, det_idx, strict=True)):
            t.mark_matched(mean[i], cov[i], smoothed[i], float(scores[d]), self._frame_id)

    def _start_tracks(self, det_idx: np.ndarray, det_xyah: np.ndarray, embeddings: np.ndarray,
                      scores: np.ndarray) -> None:
        if det_idx.size == 0:
            return
        mean, cov = kalman.initiate(det_xyah[det_idx])
        confirmed = self._frame_id == 1
        for i, d in enumerate(det_idx):
            self._tracks.append(Track.start(self._next_id, mean[i], cov[i], embeddings[d], float(scores[d]),
                                            self._frame_id, confirmed))
            self._next_id += 1

    def _remove_duplicates(self) -> None:
        active = [t for t in self._tracks if t.state in (TrackState.TRACKED, TrackState.TENTATIVE)]
        lost = [t for t in self._tracks if t.state is TrackState.LOST]
        if not active or not lost:
            return
        rows, cols = np.nonzero(iou_distance(self._boxes(active), self._boxes(lost))
                                < self._config.duplicate_iou_dist)
        doomed: dict[int, Track] = {}  # by track id: a track can lose several pairs
        for p, q in zip(rows, cols, strict=True):
            a, b = active[p], lost[q]
            loser = b if a.history_length > b.history_length else a
            doomed[loser.track_id] = loser
        for t in doomed.values():
            t.mark_removed()

    def _outputs(self) -> list[TrackOutput]:
        cfg = self._config
        chosen = [t for t in self._tracks if t.state is TrackState.TRACKED and t.end_frame == self._frame_id]
        boxes = self._boxes(chosen)
        w = boxes[:, 2] - boxes[:, 0]
        h = boxes[:, 3] - boxes[:, 1]
        ratio = np.divide(w, h, out=np.full_like(w, np.inf), where=h > 0)
        show = (w * h > cfg.min_box_area) & (ratio <= cfg.max_aspect_ratio)
        return [TrackOutput(t.track_id, (float(b[0]), float(b[1]), float(b[2]), float(b[3])), t.score, t.state)
                for t, b, s in zip(chosen, boxes, show, strict=True) if s]
