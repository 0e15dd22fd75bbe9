"""What the synchronous and the asyncio clients share: errors, frame payloads, the REST calls as data, the
WebSocket URL and messages, and how many frames an answer accounts for."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx
import numpy as np
from pydantic import BaseModel, ValidationError
from websockets.exceptions import ConnectionClosed

from api_schemas import (
    MSGPACK_MEDIA_TYPE,
    ErrorBody,
    ErrorKind,
    FrameResponse,
    Health,
    ModelInfo,
    OnFull,
    ResultFormat,
    SessionInfo,
    SessionList,
    SessionOptions,
    SessionUpdate,
    StreamEnd,
    StreamError,
    StreamMessageType,
    pack,
    unpack,
)
from api_schemas.images import ImageFormat, sniff

Frame = bytes | np.ndarray
StreamMessage = FrameResponse | StreamError | StreamEnd


class ServiceError(Exception):
    """The server refused a request; ``body`` says what it expected and what it got."""

    def __init__(self, message: str, status: int | None = None, body: ErrorBody | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.body = body


class ServiceUnavailable(ServiceError):
    """The server could not be reached, or went away."""


class StreamClosed(ServiceError):
    """The server closed the WebSocket stream (``code`` and ``reason`` from the close frame)."""

    def __init__(self, message: str, code: int | None, reason: str) -> None:
        super().__init__(message)
        self.code = code
        self.reason = reason

    @property
    def resume_after(self) -> int | None:
        """The frame index to send after on a new connection, where the server said (close 1012: it was
        stopping, after answering every frame it had received); None: it did not say."""
        try:
            value = json.loads(self.reason).get("last_frame_index") if self.reason else None
        except (ValueError, AttributeError):
            return None
        return value if isinstance(value, int) and not isinstance(value, bool) else None


def frame_payload(
    frame: Frame, frame_index: int | None = None, timestamp: float | None = None
) -> tuple[bytes, str]:
    """Body and Content-Type for one frame: encoded bytes as they are (JPEG/PNG/WebP sniffed), or a msgpack
    envelope for an array (BGR uint8 ``[H, W]``/``[H, W, C]``) or when an index or timestamp is given."""
    if isinstance(frame, np.ndarray):
        if frame.dtype != np.uint8:
            raise ValueError(f"expected a uint8 image array, got {frame.dtype}")
        envelope: dict[str, Any] = {"array": np.ascontiguousarray(frame).tobytes(), "shape": list(frame.shape)}
    else:
        if frame_index is None and timestamp is None:  # unknown bytes go as JPEG: the server says what is wrong
            return frame, (sniff(frame) or ImageFormat.JPEG).value
        envelope = {"image": bytes(frame)}
    if frame_index is not None:
        envelope["frame_index"] = int(frame_index)
    if timestamp is not None:
        envelope["timestamp"] = float(timestamp)
    return pack(envelope), MSGPACK_MEDIA_TYPE


def error_from_response(response: httpx.Response) -> ServiceError:
    body: ErrorBody | None = None
    try:
        body = ErrorBody.model_validate(response.json())
        message = f"{response.status_code} {body.error.value}: {body.detail}"
    except (ValueError, ValidationError):
        message = f"{response.status_code}: {response.text[:200]}"
    return ServiceError(message, status=response.status_code, body=body)


def unreachable(base_url: str, exc: Exception) -> ServiceUnavailable:
    return ServiceUnavailable(f"cannot reach the tracking service at {base_url}: {type(exc).__name__}: {exc}")


def parse_response(response: httpx.Response, model: type[BaseModel] | None) -> Any:
    """``response``'s body as ``model`` (msgpack or JSON, as its Content-Type says); None without a model."""
    if model is None:
        return None
    if response.headers.get("content-type", "").startswith(MSGPACK_MEDIA_TYPE):
        return model.model_validate(unpack(response.content))
    return model.model_validate_json(response.content)


def client_headers(api_key: str | None, use_msgpack: bool) -> dict[str, str]:
    headers = {"Accept": MSGPACK_MEDIA_TYPE if use_msgpack else "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    return headers


@dataclass(frozen=True)
class Call:
    """One REST call: what to send (``httpx`` request keywords) and what model the answer is (None: no body)."""

    method: str
    path: str
    model: type[BaseModel] | None
    kwargs: dict[str, Any] = field(default_factory=dict)


class Calls:
    """The service's REST calls, for either client to send."""

    @staticmethod
    def health() -> Call:
        return Call("GET", "/healthz", Health)

    @staticmethod
    def model() -> Call:
        return Call("GET", "/v1/model", ModelInfo)

    @staticmethod
    def create_session(options: SessionOptions | None) -> Call:
        body = (options or SessionOptions()).model_dump(mode="json")
        return Call("POST", "/v1/sessions", SessionInfo, {"json": body})

    @staticmethod
    def list_sessions() -> Call:
        return Call("GET", "/v1/sessions", SessionList)

    @staticmethod
    def get_session(session_id: str) -> Call:
        return Call("GET", f"/v1/sessions/{session_id}", SessionInfo)

    @staticmethod
    def update_session(session_id: str, update: SessionUpdate) -> Call:
        body = update.model_dump(mode="json", exclude_unset=True)  # what is left out stays as it is
        return Call("PATCH", f"/v1/sessions/{session_id}", SessionInfo, {"json": body})

    @staticmethod
    def delete_session(session_id: str) -> Call:
        return Call("DELETE", f"/v1/sessions/{session_id}", None)

    @staticmethod
    def track(session_id: str, frame: Frame, frame_index: int | None, timestamp: float | None) -> Call:
        body, content_type = frame_payload(frame, timestamp=timestamp)
        kwargs: dict[str, Any] = {"content": body, "headers": {"Content-Type": content_type}}
        if frame_index is not None:
            kwargs["params"] = {"frame_index": frame_index}
        return Call("POST", f"/v1/sessions/{session_id}/frames", FrameResponse, kwargs)


def websocket_url(base_url: str, session_id: str, fmt: ResultFormat, on_full: OnFull = OnFull.DROP) -> str:
    parts = urlsplit(base_url.rstrip("/"))
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None:
        raise ValueError(f"expected an http(s):// or ws(s):// URL, got {base_url!r}")
    path = f"{parts.path}/v1/sessions/{session_id}/stream"
    return urlunsplit((scheme, parts.netloc, path, f"format={fmt.value}&on_full={on_full.value}", ""))


def parse_stream_message(data: bytes | str) -> StreamMessage:
    raw = unpack(data) if isinstance(data, bytes) else json.loads(data)
    kind = raw.get("type") if isinstance(raw, dict) else None
    if kind == StreamMessageType.RESULT.value:
        return FrameResponse.model_validate(raw)
    if kind == StreamMessageType.ERROR.value:
        return StreamError.model_validate(raw)
    if kind == StreamMessageType.END.value:
        return StreamEnd.model_validate(raw)
    raise ValueError(f"unexpected stream message type {kind!r}")


def closed_error(exc: ConnectionClosed) -> StreamClosed:
    """The :class:`StreamClosed` of a WebSocket the server closed (its close code, and the reason's error)."""
    frame = exc.rcvd
    code = frame.code if frame is not None else None
    reason = frame.reason if frame is not None else ""
    detail = reason
    try:
        detail = json.loads(reason).get("error", reason) if reason else "no reason given"
    except (ValueError, AttributeError):
        pass
    return StreamClosed(f"the server closed the stream (code {code}): {detail}", code, reason)


def frames_answered(message: StreamMessage) -> int:
    """How many sent frames ``message`` answers: a result its own and those dropped before it, an error about a
    frame one, anything else none (``max_in_flight``'s credits)."""
    if isinstance(message, FrameResponse):
        return 1 + len(message.dropped_frames)
    if isinstance(message, StreamError):
        return 0 if message.error is ErrorKind.BAD_CONTROL_MESSAGE else 1
    return 0


END_MESSAGE = json.dumps({"type": "end"})
WS_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
