"""Online multi-object tracker (association half of GSDT/FairMOT inference); numpy + scipy only.

Typical use, one :class:`Tracker` per stream::

    tracker = Tracker(TrackerConfig(), frame_rate=30.0)
    outputs = tracker.update(boxes, scores, embeddings)   # [N,4] x1y1x2y2 px, [N], [N,D]
    ids, node_boxes = tracker.node_tracks()               # graph nodes for the next frame
    blob = tracker.to_bytes(); tracker = Tracker.from_bytes(blob)
"""

from gsdt_core.tracking import kalman, state_codec
from gsdt_core.tracking.boxes import iou_matrix, xyah_to_xyxy, xyxy_to_xyah
from gsdt_core.tracking.config import CHI2_95_4DOF, TrackerConfig
from gsdt_core.tracking.matching import (
    Assignment,
    embedding_distance,
    fuse_motion,
    iou_distance,
    linear_assignment,
)
from gsdt_core.tracking.track import Track
from gsdt_core.tracking.track_output import TrackOutput
from gsdt_core.tracking.track_state import TrackState
from gsdt_core.tracking.tracker import Tracker

__all__ = [
    "CHI2_95_4DOF",
    "Assignment",
    "Track",
    "TrackOutput",
    "TrackState",
    "Tracker",
    "TrackerConfig",
    "embedding_distance",
    "fuse_motion",
    "iou_distance",
    "iou_matrix",
    "kalman",
    "linear_assignment",
    "state_codec",
    "xyah_to_xyxy",
    "xyxy_to_xyah",
]
