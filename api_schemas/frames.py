"""Frame envelopes (requests) and frame results (responses)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, StrictInt, model_validator

from api_schemas.counters import CounterCounts, CountEventOut
from api_schemas.enums import ChannelOrder, StreamMessageType, TrackState

Box = tuple[float, float, float, float]


class TrackOut(BaseModel):
    """One tracked object in one frame."""

    track_id: int
    box: Box = Field(description="x1, y1, x2, y2 in original image pixels")
    score: float
    state: TrackState


class FrameSizeChange(BaseModel):
    """This frame's size differs from the session's previous frame's.

    The session's tracks are reset (``tracks_reset``): their boxes, their motion (Kalman) states and the GNN's
    tracklet nodes are in the previous frames' pixel coordinates, which in a frame of another size (another
    resolution, or another camera) point at other places, so matching against them would link unrelated objects.
    The frame index and the id counter go on: tracks after the change get ids that no earlier track had.
    """

    previous: tuple[int, int] = Field(description="width, height of the session's previous frame")
    current: tuple[int, int] = Field(description="width, height of this frame")
    tracks_reset: bool = Field(default=True, description="the tracks before this frame were ended")


class ModelChange(BaseModel):
    """This frame ran on another model than the session's previous frame: the session moved (from the session
    store) to a replica whose weights differ, in a rolling upgrade, say.

    The session's tracks are reset (``tracks_reset``): their appearance embeddings and the GNN's tracklet features
    are the other network's, which this one's cannot be compared with. The frame index and the id counter go on:
    tracks after the change get ids that no earlier track had. The same weights at another precision or on another
    device are the same model.
    """

    previous: str = Field(description="SHA-256 of the weights that ran the session's previous frame")
    current: str = Field(description="SHA-256 of the weights that ran this frame (GET /v1/model)")
    tracks_reset: bool = Field(default=True, description="the tracks before this frame were ended")


class FrameResponse(BaseModel):
    """The tracker's output for one frame."""

    type: StreamMessageType = StreamMessageType.RESULT
    session_id: str
    frame_index: int = Field(description="1-based index of this frame in the session")
    tracks: list[TrackOut]
    timings_ms: dict[str, float] = Field(description="per-stage latency in milliseconds")
    batch_size: int = Field(description="frames (of distinct sessions) that shared this forward pass")
    replayed: bool = Field(default=False, description="true when this is the cached result of a repeat")
    dropped_frames: list[int] = Field(
        default_factory=list,
        description="WebSocket only: indices dropped (oldest first) since the previous result "
        "because the session's queue was full",
    )
    timestamp: float | None = Field(default=None, description="the timestamp sent with the frame, echoed")
    frame_size_changed: FrameSizeChange | None = Field(
        default=None,
        description="set when this frame's width x height differs from the session's previous frame's (the "
        "tracks were reset); null otherwise",
    )
    model_changed: ModelChange | None = Field(
        default=None,
        description="set when this frame ran on other weights than the session's previous frame (it moved to a "
        "replica with another model; the tracks were reset); null otherwise",
    )
    counts: list[CounterCounts] = Field(
        default_factory=list,
        description="each of the session's counters' totals after this frame (empty without counters)",
    )
    count_events: list[CountEventOut] = Field(
        default_factory=list, description="the tracks counted in this frame: which counter, which way"
    )


class FrameEnvelope(BaseModel):
    """A msgpack frame: encoded image bytes, or a raw uint8 array with its shape.

    Sent as a msgpack map, e.g. ``{"image": <jpeg bytes>, "frame_index": 3}`` or
    ``{"array": <bytes>, "shape": [480, 640, 3], "channel_order": "bgr"}``.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # NaN and infinities refused as such

    image: bytes | None = Field(default=None, description="an encoded JPEG, PNG or WebP image")
    array: bytes | None = Field(default=None, description="raw uint8 pixels, C-contiguous")
    shape: list[StrictInt] | None = Field(
        default=None, min_length=2, max_length=3, description="[H, W] or [H, W, C] with C in 1, 3, 4"
    )
    dtype: str = Field(default="uint8", description="only uint8 is accepted")
    channel_order: ChannelOrder = ChannelOrder.BGR
    frame_index: int | None = Field(default=None, strict=True, ge=1)
    timestamp: float | None = Field(default=None, strict=True)

    @model_validator(mode="after")
    def _one_payload(self) -> "FrameEnvelope":
        if (self.image is None) == (self.array is None):
            raise ValueError("expected exactly one of 'image' (encoded bytes) or 'array' (raw pixels)")
        if self.array is not None:
            if self.shape is None:
                raise ValueError("'array' needs 'shape' ([H, W] or [H, W, C])")
            if self.dtype != "uint8":
                raise ValueError(f"expected dtype 'uint8', got {self.dtype!r}")
            if any(d <= 0 for d in self.shape):
                raise ValueError(f"shape dimensions must be positive, got {self.shape}")
            if len(self.shape) == 3 and self.shape[2] not in (1, 3, 4):
                raise ValueError(f"expected 1, 3 or 4 channels, got shape {self.shape}")
            expected = 1
            for d in self.shape:
                expected *= d
            if len(self.array) != expected:
                raise ValueError(
                    f"'array' has {len(self.array)} bytes but shape {self.shape} needs {expected}"
                )
        return self
