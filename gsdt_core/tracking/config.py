"""Settings of the online tracker (defaults: the released FairMOT/GSDT inference code)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

# 0.95 quantile of the chi-square distribution with 4 degrees of freedom (x, y, aspect, height).
CHI2_95_4DOF = 9.4877


@dataclass(frozen=True)
class TrackerConfig:
    """Thresholds and weights of the three association stages and of the track lifecycle.

    Detections come in two bands (ByteTrack, Zhang et al. ECCV 2022): *high* ones (``score >= high_thresh``) take
    part in every stage and may start tracks; *low* ones (``det_thresh < score < high_thresh``) may only continue
    a track that was TRACKED in the previous frame, by IoU, after the high ones had their turn (stage 2b); they
    never start a track nor re-find a lost one. With ``high_thresh == det_thresh`` there are no low detections
    and the tracker is FairMOT's/GSDT's.

    Attributes:
        det_thresh: the low threshold: detections with ``score <= det_thresh`` are discarded before association
            (FairMOT ``conf_thres``; GSDT tunes it per sequence).
        high_thresh: detections with ``score >= high_thresh`` are high (stage 1, 2, 3, new tracks); those between
            ``det_thresh`` and it are low (stage 2b only). ``det_thresh <= high_thresh``.
        new_track_thresh: an unmatched high detection starts a track when ``score >= new_track_thresh``
            (``>= high_thresh``: only high detections start tracks).
        part_height_ratio: part-box suppression (before association): a detection lying mostly inside a
            higher-scoring one (``part_containment``) whose height is at most this fraction of that one's is a
            part of the same person (a head or legs box inside a body box) and is dropped. 0 turns it off.
        part_containment: the fraction of a part's own area that must lie inside its container (in (0, 1]).
        part_similarity: and the cosine similarity of the two embeddings must be at least this
            (in [-1, 1]; -1: any similarity).
        embedding_thresh: stage 1 (tracked + lost tracks vs high detections) accepts a pair whose fused
            cost ``embedding_weight * cosine_distance + (1 - embedding_weight) * mahalanobis²`` is at most
            this (GSDT: 0.7, FairMOT: 0.4).
        embedding_weight: weight of the embedding cosine distance in the fused stage-1 cost.
        gating_threshold: squared Mahalanobis distance beyond which a stage-1 pair is impossible.
        iou_thresh: stage 2 (remaining tracked tracks vs high detections) and stage 2b (tracked tracks still
            unmatched vs low detections) accept a pair with ``1 - IoU`` at most this.
        tentative_iou_thresh: stage 3 (tentative tracks) accepts a pair with ``1 - IoU`` at most this.
        duplicate_iou_dist: a tracked/tentative track and a lost track with ``1 - IoU`` below this are
            duplicates; the one with the shorter history is removed.
        track_buffer: frames a lost track is kept at 30 fps; the tracker scales it by its frame rate
            (``int(frame_rate / 30 * track_buffer)``).
        embedding_momentum: alpha of the embedding moving average
            ``e = alpha * e + (1 - alpha) * e_detection`` (then re-normalised).
        min_box_area: output only boxes with ``w * h > min_box_area`` (pixels²); tracking is unaffected.
        max_aspect_ratio: output only boxes with ``w / h <= max_aspect_ratio``; tracking is unaffected.
    """

    det_thresh: float = 0.4
    high_thresh: float = 0.4
    new_track_thresh: float = 0.4
    part_height_ratio: float = 0.0
    part_containment: float = 0.9
    part_similarity: float = -1.0
    embedding_thresh: float = 0.7
    embedding_weight: float = 0.98
    gating_threshold: float = CHI2_95_4DOF
    iou_thresh: float = 0.5
    tentative_iou_thresh: float = 0.7
    duplicate_iou_dist: float = 0.15
    track_buffer: int = 30
    embedding_momentum: float = 0.9
    min_box_area: float = 200.0
    max_aspect_ratio: float = 1.6

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("int", int):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise TypeError(f"TrackerConfig.{f.name}: expected an int, got {value!r}")
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise TypeError(f"TrackerConfig.{f.name}: expected a float, got {value!r}")
                value = float(value)
                if not math.isfinite(value):
                    raise ValueError(f"TrackerConfig.{f.name}: expected a finite number, got {value!r}")
                object.__setattr__(self, f.name, value)
        for name in ("det_thresh", "high_thresh", "new_track_thresh", "embedding_weight", "embedding_momentum",
                     "part_height_ratio"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"TrackerConfig.{name}: expected a value in [0, 1], got {value}")
        if not 0.0 < self.part_containment <= 1.0:
            raise ValueError(f"TrackerConfig.part_containment: expected a value in (0, 1], got {self.part_containment}")
        if not -1.0 <= self.part_similarity <= 1.0:
            raise ValueError(f"TrackerConfig.part_similarity: expected a value in [-1, 1], got {self.part_similarity}")
        if not self.det_thresh <= self.high_thresh <= self.new_track_thresh:
            raise ValueError("TrackerConfig: expected det_thresh <= high_thresh <= new_track_thresh, got "
                             f"{self.det_thresh} / {self.high_thresh} / {self.new_track_thresh}")
        for name in ("embedding_thresh", "gating_threshold", "iou_thresh", "tentative_iou_thresh",
                     "duplicate_iou_dist", "min_box_area", "max_aspect_ratio"):
            value = getattr(self, name)
            if value < 0.0:
                raise ValueError(f"TrackerConfig.{name}: expected a value >= 0, got {value}")
        if self.track_buffer < 0:
            raise ValueError(f"TrackerConfig.track_buffer: expected >= 0 frames, got {self.track_buffer}")

    def to_dict(self) -> dict[str, Any]:
        """Plain ``{name: float | int}`` mapping, the inverse of :meth:`from_dict`."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrackerConfig:
        """Rebuild from :meth:`to_dict` output; unknown names are an error, missing ones take defaults.

        A mapping written before the two bands existed (no ``high_thresh``) meant every kept detection was
        high: ``high_thresh`` takes its ``det_thresh`` then (and part suppression stays off, its default).
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"TrackerConfig: unknown settings {unknown}; expected a subset of {sorted(known)}")
        values = dict(values)
        if "high_thresh" not in values:
            values["high_thresh"] = values.get("det_thresh", cls.det_thresh)
        return cls(**values)
