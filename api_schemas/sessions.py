"""Session creation options and session descriptions."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field


class SessionOptions(BaseModel):
    """Optional body of ``POST /v1/sessions``: the stream's frame rate, model layer and thresholds."""

    model_config = ConfigDict(extra="forbid")

    fps: float = Field(default=30.0, gt=0.0, le=240.0, description="frame rate of the stream")
    layer: int | None = Field(
        default=None,
        ge=0,
        description="GNN layer whose heads are used (0: before the GNN); null: the last layer",
    )
    det_thresh: float | None = Field(
        default=None, gt=0.0, lt=1.0, description="detection score threshold; null: the model's own (0.4 in the paper)"
    )
    embedding_thresh: float = Field(
        default=0.7, gt=0.0, le=1.0, description="embedding association threshold"
    )
    iou_thresh: float = Field(default=0.5, gt=0.0, le=1.0, description="IoU association threshold")
    max_lost_seconds: float | None = Field(
        default=None, gt=0.0, le=600.0, description="how long a lost track is kept; null: the default"
    )


class SessionInfo(BaseModel):
    """One live session."""

    session_id: str
    options: SessionOptions
    created_at: datetime
    last_activity: datetime
    frames_processed: int = Field(description="frames the tracker has processed")
    last_frame_index: int = Field(description="index of the last frame accepted (0 before the first)")
    live_tracks: int = Field(description="tracks the session's tracker holds now")
    streaming: bool = Field(description="whether a WebSocket stream is attached")
    idle_ttl_s: float = Field(description="idle seconds after which the session is evicted")


class SessionList(BaseModel):
    """``GET /v1/sessions``."""

    sessions: list[SessionInfo] = Field(description="the caller's live sessions (with API keys: its key's)")
    max_sessions: int = Field(description="live sessions the server holds at most, all keys together")
    max_sessions_per_key: int | None = Field(
        default=None, description="live sessions one API key may hold; null: only max_sessions"
    )
