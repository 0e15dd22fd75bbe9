"""Counting lines and zones of a session (``SessionOptions.counters``) and what each frame reports of them."""

from __future__ import annotations

from enum import Enum

from pydantic import BaseModel, ConfigDict, Field, StrictFloat

Point = tuple[float, float]
# a point as sent: two numbers (ints or floats; not booleans or strings)
PointIn = tuple[StrictFloat, StrictFloat]

MAX_COUNTERS = 16
MAX_ZONE_POINTS = 64


class CounterKind(str, Enum):
    """line: two points, crossings counted both ways; zone: a polygon, entries, exits and who is inside."""

    LINE = "line"
    ZONE = "zone"


class Anchor(str, Enum):
    """The point of a track's box that is counted: ``bottom`` (the middle of its bottom edge: a person's feet,
    for lines and zones drawn on the floor) or ``center``."""

    BOTTOM = "bottom"
    CENTER = "center"


class CountEvent(str, Enum):
    """entered: a line crossed from its left-hand side to its right-hand side (of ``points[0] -> points[1]`` as
    seen on the image: a line drawn left to right, from above it to below it), or a zone entered from outside;
    exited: the reverse."""

    ENTERED = "entered"
    EXITED = "exited"


class CounterIn(BaseModel):
    """A line or zone to count the session's tracks on, in the pixels of the frames sent.

    A track counts where its ``anchor`` moves from one side of the line (or the zone's edge) to the other, from
    where it last stood at least ``margin`` pixels clear of it: a track standing on a line is not counted in and
    out with every jitter of its box, and a track lost while it crossed counts when it is seen again on the other
    side. A line counts only crossings between its two points. A track first seen inside a zone is inside, but
    did not enter it.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # NaN and infinities refused as such

    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$",
                      description="unique in the session: letters, digits, '_', '.', '-', 1-64 characters")
    kind: CounterKind
    points: list[PointIn] = Field(min_length=2, max_length=MAX_ZONE_POINTS,
                                description="[x, y] pixels of the frames: a line's two ends, or a zone's 3 to "
                                f"{MAX_ZONE_POINTS} corners in order")
    anchor: Anchor = Anchor.BOTTOM
    margin: float = Field(default=2.0, strict=True, ge=0.0, le=1000.0,
                          description="pixels a track must stand clear of the line (or the zone's edge) for its "
                          "side to change")


class CounterCounts(BaseModel):
    """One counter's totals after a frame."""

    name: str
    kind: CounterKind
    entered: int = Field(description="tracks that crossed the line left to right of its direction, or entered "
                         "the zone, since the session began")
    exited: int = Field(description="crossings the other way, or exits from the zone, since the session began")
    inside: int | None = Field(default=None, description="zone: tracked tracks inside it in this frame; line: null")
    points: list[Point] | None = Field(
        default=None,
        description="with camera_motion, once the camera has moved since the counter was set: its line's or "
        "zone's points in this frame's pixels, where it now stands in the image as it keeps its place in the "
        "scene; null: where it was set",
    )


class CountEventOut(BaseModel):
    """A track counted in this frame."""

    counter: str = Field(description="the counter's name")
    track_id: int
    event: CountEvent
    dwell_s: float | None = Field(
        default=None,
        description="a zone's exit: seconds the track was inside, from the frame it entered (or was first seen "
        "inside) to this one, at the session's fps; null otherwise",
    )
