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

    Attributes:
        det_thresh: detections with ``score <= det_thresh`` are discarded before association
            (FairMOT ``conf_thres``; GSDT tunes it per sequence).
        new_track_thresh: an unmatched detection starts a track when ``score >= new_track_thresh``.
        embedding_thresh: stage 1 (tracked + lost tracks vs detections) accepts a pair whose fused
            cost ``embedding_weight * cosine_distance + (1 - embedding_weight) * mahalanobis²`` is at most
            this (GSDT: 0.7, FairMOT: 0.4).
        embedding_weight: weight of the embedding cosine distance in the fused stage-1 cost.
        gating_threshold: squared Mahalanobis distance beyond which a stage-1 pair is impossible.
        iou_thresh: stage 2 (remaining tracked tracks) accepts a pair with ``1 - IoU`` at most this.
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
    new_track_thresh: float = 0.4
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
        for name in ("det_thresh", "new_track_thresh", "embedding_weight", "embedding_momentum"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"TrackerConfig.{name}: expected a value in [0, 1], got {value}")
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
        """Rebuild from :meth:`to_dict` output; unknown names are an error, missing ones take defaults."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"TrackerConfig: unknown settings {unknown}; expected a subset of {sorted(known)}")
        return cls(**values)
