"""WebSocket control and status messages (results are :class:`api_schemas.frames.FrameResponse`)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from api_schemas.enums import OnFull, StreamMessageType
from api_schemas.errors import ErrorBody


class EndControl(BaseModel):
    """Client -> server text message: finish the queued frames, then close."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["end"] = "end"


class StreamEnd(BaseModel):
    """Server -> client: the stream ended normally (sent after the last result, before closing)."""

    type: StreamMessageType = StreamMessageType.END
    session_id: str
    frames_processed: int = Field(description="frames processed over this connection")
    frames_dropped: int = Field(description="frames dropped over this connection (queue full, on_full=drop)")
    on_full: OnFull = Field(default=OnFull.DROP, description="the stream's policy for a full queue")
    last_frame_index: int


class StreamError(ErrorBody):
    """Server -> client: one frame or control message was refused; the stream goes on."""

    type: StreamMessageType = StreamMessageType.ERROR
