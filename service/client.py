"""A small typed client of the tracking service, for other Python applications and ``gsdt stream``.

REST::

    with TrackingClient("http://127.0.0.1:8000") as client:
        session = client.create_session(SessionOptions(fps=25))
        result = client.track(session.session_id, jpeg_bytes, frame_index=1)

WebSocket::

    with StreamClient.connect("http://127.0.0.1:8000", session.session_id) as stream:
        stream.send(jpeg_bytes)
        result = stream.recv()
"""

from __future__ import annotations

import json
import threading
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx
import numpy as np
from pydantic import BaseModel, ValidationError
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.protocol import State
from websockets.sync.client import ClientConnection
from websockets.sync.client import connect as ws_connect

from api_schemas import (
    MSGPACK_MEDIA_TYPE,
    ErrorBody,
    ErrorKind,
    FrameResponse,
    Health,
    OnFull,
    Readiness,
    ResultFormat,
    SessionInfo,
    SessionList,
    SessionOptions,
    StreamEnd,
    StreamError,
    StreamMessageType,
    pack,
    unpack,
)

Frame = bytes | np.ndarray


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


def frame_payload(
    frame: Frame, frame_index: int | None = None, timestamp: float | None = None
) -> tuple[bytes, str]:
    """Body and Content-Type for one frame: encoded bytes as they are (JPEG/PNG sniffed), or a msgpack
    envelope for an array (BGR uint8 ``[H, W]``/``[H, W, C]``) or when an index or timestamp is given."""
    if isinstance(frame, np.ndarray):
        if frame.dtype != np.uint8:
            raise ValueError(f"expected a uint8 image array, got {frame.dtype}")
        envelope: dict[str, Any] = {"array": np.ascontiguousarray(frame).tobytes(), "shape": list(frame.shape)}
    else:
        if frame_index is None and timestamp is None:
            if frame.startswith(b"\x89PNG"):
                return frame, "image/png"
            return frame, "image/jpeg"
        envelope = {"image": bytes(frame)}
    if frame_index is not None:
        envelope["frame_index"] = int(frame_index)
    if timestamp is not None:
        envelope["timestamp"] = float(timestamp)
    return pack(envelope), MSGPACK_MEDIA_TYPE


def _error_from_response(response: httpx.Response) -> ServiceError:
    body: ErrorBody | None = None
    try:
        body = ErrorBody.model_validate(response.json())
        message = f"{response.status_code} {body.error.value}: {body.detail}"
    except (ValueError, ValidationError):
        message = f"{response.status_code}: {response.text[:200]}"
    return ServiceError(message, status=response.status_code, body=body)


class TrackingClient:
    """REST client; results come back as msgpack unless ``use_msgpack`` is False."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout_s: float = 60.0,
        use_msgpack: bool = True,
    ) -> None:
        headers = {"Accept": MSGPACK_MEDIA_TYPE if use_msgpack else "application/json"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self.base_url = base_url.rstrip("/")
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout_s)

    def __enter__(self) -> TrackingClient:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise ServiceUnavailable(
                f"cannot reach the tracking service at {self.base_url}: {type(exc).__name__}: {exc}"
            ) from exc
        if response.status_code >= 400:
            raise _error_from_response(response)
        return response

    @staticmethod
    def _parse(response: httpx.Response, model: type[BaseModel]) -> Any:
        if response.headers.get("content-type", "").startswith(MSGPACK_MEDIA_TYPE):
            return model.model_validate(unpack(response.content))
        return model.model_validate_json(response.content)

    def health(self) -> Health:
        return self._parse(self._request("GET", "/healthz"), Health)

    def ready(self) -> Readiness:
        try:
            response = self._http.get("/readyz")
        except httpx.TransportError as exc:
            raise ServiceUnavailable(f"cannot reach the tracking service at {self.base_url}: {exc}") from exc
        return Readiness.model_validate_json(response.content)

    def create_session(self, options: SessionOptions | None = None) -> SessionInfo:
        body = (options or SessionOptions()).model_dump(mode="json")
        return self._parse(self._request("POST", "/v1/sessions", json=body), SessionInfo)

    def list_sessions(self) -> SessionList:
        return self._parse(self._request("GET", "/v1/sessions"), SessionList)

    def get_session(self, session_id: str) -> SessionInfo:
        return self._parse(self._request("GET", f"/v1/sessions/{session_id}"), SessionInfo)

    def delete_session(self, session_id: str) -> None:
        self._request("DELETE", f"/v1/sessions/{session_id}")

    def track(
        self,
        session_id: str,
        frame: Frame,
        frame_index: int | None = None,
        timestamp: float | None = None,
    ) -> FrameResponse:
        """Send one frame. Retrying with the same ``frame_index`` after a lost response is safe: the server
        answers a repeat of the last index from its cache."""
        body, content_type = frame_payload(frame, timestamp=timestamp)
        params = {"frame_index": frame_index} if frame_index is not None else None
        response = self._request(
            "POST",
            f"/v1/sessions/{session_id}/frames",
            content=body,
            headers={"Content-Type": content_type},
            params=params,
        )
        return self._parse(response, FrameResponse)


def websocket_url(base_url: str, session_id: str, fmt: ResultFormat, on_full: OnFull = OnFull.DROP) -> str:
    parts = urlsplit(base_url.rstrip("/"))
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None:
        raise ValueError(f"expected an http(s):// or ws(s):// URL, got {base_url!r}")
    path = f"{parts.path}/v1/sessions/{session_id}/stream"
    return urlunsplit((scheme, parts.netloc, path, f"format={fmt.value}&on_full={on_full.value}", ""))


StreamMessage = FrameResponse | StreamError | StreamEnd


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


class StreamClient:
    """A WebSocket stream of one session (synchronous; send and recv may run in different threads).

    ``max_in_flight``: at most this many frames sent and not yet answered; :meth:`send` blocks until :meth:`recv`
    (in another thread) has received the answer of an earlier one -- a result, an error, or its index in a result's
    ``dropped_frames``. With ``on_full=wait`` keep it at or below the server's queue size + 1 (5 by default): a
    backlog the server does not read also holds back the keepalive pings and pongs behind it, and the server
    closes a connection whose pong is 20 s late.
    """

    def __init__(self, connection: ClientConnection, max_in_flight: int | None = None) -> None:
        if max_in_flight is not None and max_in_flight < 1:
            raise ValueError(f"max_in_flight must be at least 1, got {max_in_flight}")
        self._ws = connection
        self._credits = threading.Semaphore(max_in_flight) if max_in_flight is not None else None

    @classmethod
    def connect(
        cls,
        base_url: str,
        session_id: str,
        api_key: str | None = None,
        fmt: ResultFormat = ResultFormat.MSGPACK,
        open_timeout_s: float = 30.0,
        max_message_bytes: int = 64 * 1024 * 1024,
        on_full: OnFull = OnFull.DROP,
        max_in_flight: int | None = None,
    ) -> StreamClient:
        """Open the stream. ``on_full``: :attr:`OnFull.DROP` for a live source (a full server queue drops its
        oldest frame), :attr:`OnFull.WAIT` for a file (the server reads no faster than it tracks, every frame
        gets a result; :meth:`send` then blocks while the server is behind); ``max_in_flight``: see the class."""
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else None
        url = websocket_url(base_url, session_id, fmt, on_full)
        try:
            # compression=None: frames are compressed images already (see service.server: deflate only costs CPU)
            connection = ws_connect(
                url, additional_headers=headers, open_timeout=open_timeout_s, max_size=max_message_bytes,
                compression=None,
            )
        except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:
            raise ServiceUnavailable(f"cannot open a WebSocket to {url}: {type(exc).__name__}: {exc}") from exc
        return cls(connection.__enter__(), max_in_flight)

    def __enter__(self) -> StreamClient:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _closed(self, exc: ConnectionClosed) -> StreamClosed:
        frame = exc.rcvd
        code = frame.code if frame is not None else None
        reason = frame.reason if frame is not None else ""
        detail = reason
        try:
            detail = json.loads(reason).get("error", reason) if reason else "no reason given"
        except (ValueError, AttributeError):
            pass
        return StreamClosed(f"the server closed the stream (code {code}): {detail}", code, reason)

    def send(self, frame: Frame, frame_index: int | None = None, timestamp: float | None = None) -> None:
        body, _ = frame_payload(frame, frame_index, timestamp)
        if self._credits is not None:
            while not self._credits.acquire(timeout=0.2):  # an answer frees one (recv, in another thread)
                if self._ws.state is State.CLOSED:
                    raise StreamClosed("the stream closed while a frame waited to be sent", None, "")
        try:
            self._ws.send(body)
        except ConnectionClosed as exc:
            raise self._closed(exc) from exc

    def recv(self, timeout_s: float | None = None) -> StreamMessage:
        try:
            message = parse_stream_message(self._ws.recv(timeout=timeout_s))
        except ConnectionClosed as exc:
            raise self._closed(exc) from exc
        if self._credits is not None:
            if isinstance(message, FrameResponse):
                answered = 1 + len(message.dropped_frames)  # this frame, and those dropped before it
            elif isinstance(message, StreamError):
                answered = 0 if message.error is ErrorKind.BAD_CONTROL_MESSAGE else 1
            else:
                answered = 0
            for _ in range(answered):
                self._credits.release()
        return message

    def end(self) -> None:
        """Ask the server to finish the queued frames, send the end message and close."""
        try:
            self._ws.send(json.dumps({"type": "end"}))
        except ConnectionClosed as exc:
            raise self._closed(exc) from exc

    def close(self) -> None:
        self._ws.__exit__(None, None, None)
