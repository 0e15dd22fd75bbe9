"""The body of every error response and WebSocket error message."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from api_schemas.enums import ErrorKind

JsonScalar = int | float | str | bool | None
ErrorValue = JsonScalar | list[JsonScalar]


class ErrorBody(BaseModel):
    """What went wrong, what the server expected and what it received."""

    model_config = ConfigDict(extra="forbid")

    error: ErrorKind = Field(description="machine-readable error code")
    detail: str = Field(description="human-readable explanation")
    expected: ErrorValue = Field(default=None, description="what the server expected, where it applies")
    received: ErrorValue = Field(default=None, description="what the server received, where it applies")
    expected_frame_index: int | None = Field(
        default=None, description="on frame_order errors: the index the session accepts next"
    )
