"""Session creation options and session descriptions."""

from __future__ import annotations

import copy
import operator
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, field_validator, model_validator

from api_schemas.counters import MAX_COUNTERS, CounterCounts, CounterIn

# A stream's network input, pixels a side: the backbone's stride (32) divides it; a service caps it below the
# engine's own limit so that one stream cannot ask for a frame many times the default's cost.
MIN_INPUT_SIDE, MAX_INPUT_SIDE = 64, 1920


class SessionOptions(BaseModel):
    """Optional body of ``POST /v1/sessions``: the stream's frame rate, model layer and thresholds."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # NaN and infinities refused as such

    fps: float = Field(default=30.0, strict=True, gt=0.0, le=240.0, description="frame rate of the stream")
    layer: StrictInt | None = Field(
        default=None,
        ge=0,
        description="GNN layer whose heads are used (0: before the GNN); null: the last layer",
    )
    det_thresh: float | None = Field(
        default=None,
        strict=True,
        gt=0.0,
        lt=1.0,
        description="the low detection threshold: detections at or below it are dropped; those between it and "
        "high_thresh only continue tracks already tracked (by IoU), never start one; null: the model's own "
        "(0.4 in the paper)",
    )
    high_thresh: float | None = Field(
        default=None,
        strict=True,
        gt=0.0,
        lt=1.0,
        description="detections scoring at least this take part in the embedding + motion matching and may start "
        "tracks; at least det_thresh; null: the model's own (det_thresh when it has none)",
    )
    new_track_thresh: float | None = Field(
        default=None,
        strict=True,
        gt=0.0,
        lt=1.0,
        description="a new track needs a detection scoring at least this; at least high_thresh; null: the "
        "model's own (high_thresh when it has none)",
    )
    part_height_ratio: float | None = Field(
        default=None,
        strict=True,
        ge=0.0,
        le=1.0,
        description="part-box suppression: a detection lying mostly (part_containment) inside a higher-scoring "
        "one and at most this fraction of its height (a head or legs box inside a body box) is dropped before "
        "tracking; 0: off; null: the model's own (off when it has none)",
    )
    part_containment: float | None = Field(
        default=None,
        strict=True,
        gt=0.0,
        le=1.0,
        description="part-box suppression: the fraction of the part's own area inside the larger box; null: the "
        "model's own (0.9)",
    )
    part_similarity: float | None = Field(
        default=None,
        strict=True,
        ge=-1.0,
        le=1.0,
        description="part-box suppression: the least cosine similarity of the two boxes' identity embeddings "
        "(-1: any); null: the model's own (-1)",
    )
    prior_thresh: float | None = Field(
        default=None,
        strict=True,
        ge=0.0,
        le=1.0,
        description="person prior: a detection that the model's person prior (the person score of the SSDLite "
        "detector its encoder came from, at the box's centre) puts below this is dropped before tracking, against "
        "false positives on background; 0: off; null: the model's own (off for a model without a prior, which "
        "refuses a value above 0)",
    )
    embedding_thresh: float = Field(
        default=0.7, strict=True, gt=0.0, le=1.0, description="embedding association threshold"
    )
    iou_thresh: float = Field(default=0.5, strict=True, gt=0.0, le=1.0, description="IoU association threshold")
    max_lost_seconds: float | None = Field(
        default=None, strict=True, gt=0.0, le=600.0, description="how long a lost track is kept; null: the default"
    )
    input_size: tuple[StrictInt, StrictInt] | Literal["auto"] | None = Field(
        default=None,
        description="the network input [width, height] this stream's frames are letterboxed to, each a multiple "
        f"of 32 in {MIN_INPUT_SIDE}..{MAX_INPUT_SIDE}, or \"auto\": the model's (768x576 for the bundled one), "
        "moved once, after the first 30 tracked boxes, to the largest of x5/6, x2/3, x1/2 at which their median "
        "height is no taller than the model was trained on (150 px); null: the server's (GSDT_INPUT_SIZE, else "
        "auto). 512x384 suits near-field cameras (people taller than ~150 px) and runs ~1.5x faster; small, far "
        "people want the default (the model card's \"Input size\")",
        examples=[[512, 384], "auto"],
    )
    counters: list[CounterIn] = Field(
        default_factory=list,
        max_length=MAX_COUNTERS,
        description=f"lines and zones to count the session's tracks on (at most {MAX_COUNTERS}, names unique); "
        "each frame's result then carries every counter's totals (counts) and the tracks counted in it "
        "(count_events)",
        examples=[[{"name": "door", "kind": "line", "points": [[320, 0], [320, 480]]}]],
    )
    camera_motion: bool = Field(
        default=False,
        strict=True,
        description="follow the camera's own motion: each frame, how the whole image moved since the previous one "
        "is estimated (corners followed by optical flow, a similarity fitted with RANSAC, as BoT-SORT) and the "
        "tracks moved with it before matching; for a panning, shaking or carried camera (about 3 ms of CPU a "
        "frame; off for a fixed camera)",
    )

    @field_validator("layer", "input_size", mode="before")
    @classmethod
    def _plain_ints(cls, value: Any) -> Any:
        """An in-process caller's numpy integers (``layer=np.int64(2)``, a size computed with numpy) as ints,
        which the strict integer fields would refuse; booleans and strings are left for them to refuse."""
        def plain(v: Any) -> Any:
            if isinstance(v, (bool, int)) or not hasattr(v, "__index__"):  # floats, strings: no __index__
                return v
            return operator.index(v)

        if isinstance(value, (tuple, list)):
            return type(value)(plain(v) for v in value)
        return plain(value)

    @model_validator(mode="after")
    def _input_size_fits_the_network(self) -> SessionOptions:
        if isinstance(self.input_size, tuple) and not all(
            MIN_INPUT_SIDE <= v <= MAX_INPUT_SIDE and v % 32 == 0 for v in self.input_size
        ):
            raise ValueError(
                f"input_size {list(self.input_size)}: expected [width, height], each a multiple of 32 in "
                f"{MIN_INPUT_SIDE}..{MAX_INPUT_SIDE}"
            )
        return self

    @model_validator(mode="after")
    def _thresholds_in_order(self) -> SessionOptions:
        """Thresholds given together must keep det_thresh <= high_thresh <= new_track_thresh (one left null is
        moved by the server to fit the others)."""
        names = ("det_thresh", "high_thresh", "new_track_thresh")
        given = [(n, v) for n in names if (v := getattr(self, n)) is not None]
        for (a, va), (b, vb) in zip(given, given[1:], strict=False):
            if va > vb:
                raise ValueError(
                    f"{a} ({va}) is above {b} ({vb}): expected det_thresh <= high_thresh <= new_track_thresh"
                )
        return self

    @model_validator(mode="after")
    def _counter_names_unique(self) -> SessionOptions:
        names = [c.name for c in self.counters]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"counter names must be unique in a session: {twice} given more than once")
        return self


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
    input_size: tuple[int, int] | None = Field(
        default=None,
        description="the network input [width, height] the session's next frame is letterboxed to: its own, or "
        "with input_size \"auto\" the one chosen so far (the model's until the choice); null: the server's fixed "
        "GSDT_INPUT_SIZE",
    )
    model: str | None = Field(
        default=None,
        description="SHA-256 of the weights the session's tracks were made by (GET /v1/model's fingerprint; on "
        "another replica's weights the next frame starts them again); null: not recorded",
    )
    counts: list[CounterCounts] = Field(
        default_factory=list,
        description="each counter's totals after the session's latest frame (options.counters; empty without)",
    )


class SessionList(BaseModel):
    """``GET /v1/sessions``."""

    sessions: list[SessionInfo] = Field(description="the caller's live sessions (with API keys: its key's)")
    max_sessions: int = Field(description="live sessions the server holds at most, all keys together")
    max_sessions_per_key: int | None = Field(
        default=None, description="live sessions one API key may hold; null: only max_sessions"
    )


# options of SessionOptions that a SessionUpdate may not change
FIXED_FOR_LIFE = ("fps", "layer", "input_size")


def _option(name: str) -> Any:
    """A copy of ``SessionOptions``' field ``name`` (default, bounds, description) for another model."""
    return copy.copy(SessionOptions.model_fields[name])


class SessionUpdate(BaseModel):
    """Body of ``PATCH /v1/sessions/{id}``: options of a live session changed from its next frame on, its tracks,
    ids and frame count going on. A field left out keeps its value; ``null`` for a threshold is the model's own
    (as at creation). The session then has the options it would have had if created with them: thresholds are
    resolved again and must keep ``det_thresh <= high_thresh <= new_track_thresh``. ``counters`` replaces the
    list: a counter given again unchanged keeps its totals, a new or changed one starts from zero.
    ``camera_motion`` turned on takes effect from the frame after the next (the next one is its first image). ``fps``,
    ``layer`` and ``input_size`` are the stream's for its life (open a new session to change them)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # NaN and infinities refused as such

    # the fields of SessionOptions, with their bounds and descriptions
    det_thresh: float | None = _option("det_thresh")
    high_thresh: float | None = _option("high_thresh")
    new_track_thresh: float | None = _option("new_track_thresh")
    part_height_ratio: float | None = _option("part_height_ratio")
    part_containment: float | None = _option("part_containment")
    part_similarity: float | None = _option("part_similarity")
    prior_thresh: float | None = _option("prior_thresh")
    embedding_thresh: float = _option("embedding_thresh")
    iou_thresh: float = _option("iou_thresh")
    max_lost_seconds: float | None = _option("max_lost_seconds")
    counters: list[CounterIn] = _option("counters")
    camera_motion: bool = _option("camera_motion")

    @model_validator(mode="before")
    @classmethod
    def _fixed_for_life(cls, data: Any) -> Any:
        """``fps``, ``layer`` and ``input_size`` are refused by name, not as unknown fields: they are options of
        the session, set when it was opened."""
        if isinstance(data, dict):
            fixed = [name for name in FIXED_FOR_LIFE if name in data]
            if fixed:
                them = "it" if len(fixed) == 1 else "them"
                names = " and ".join([", ".join(fixed[:-1]), fixed[-1]] if len(fixed) > 1 else fixed)
                raise ValueError(
                    f"{names}: fixed for the session's life, set when it was opened (open a new "
                    f"session to change {them}); a PATCH changes thresholds, camera_motion and counters"
                )
        return data
