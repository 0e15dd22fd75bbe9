"""The synchronous clients: :class:`TrackingClient` (REST) and :class:`StreamClient` (a WebSocket stream)."""

from __future__ import annotations

import threading
from types import TracebackType
from typing import Any

import httpx
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.protocol import State
from websockets.sync.client import ClientConnection
from websockets.sync.client import connect as ws_connect

from api_schemas import (
    FrameResponse,
    Health,
    ModelInfo,
    OnFull,
    Readiness,
    ResultFormat,
    SessionInfo,
    SessionList,
    SessionOptions,
    SessionUpdate,
)
from service.client.common import (
    END_MESSAGE,
    WS_MAX_MESSAGE_BYTES,
    Call,
    Calls,
    Frame,
    ServiceUnavailable,
    StreamClosed,
    StreamMessage,
    client_headers,
    closed_error,
    error_from_response,
    frame_payload,
    frames_answered,
    parse_response,
    parse_stream_message,
    unreachable,
    websocket_url,
)


class TrackingClient:
    """REST client; results come back as msgpack unless ``use_msgpack`` is False."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout_s: float = 60.0,
        use_msgpack: bool = True,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self._http = httpx.Client(base_url=self.base_url, headers=client_headers(api_key, use_msgpack),
                                  timeout=timeout_s)

    def __enter__(self) -> TrackingClient:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _call(self, call: Call) -> Any:
        try:
            response = self._http.request(call.method, call.path, **call.kwargs)
        except httpx.TransportError as exc:
            raise unreachable(self.base_url, exc) from exc
        if response.status_code >= 400:
            raise error_from_response(response)
        return parse_response(response, call.model)

    def health(self) -> Health:
        return self._call(Calls.health())

    def ready(self) -> Readiness:
        """The readiness probe's answer, ready or not (``/readyz`` is 503 until the model is loaded)."""
        try:
            response = self._http.get("/readyz")
        except httpx.TransportError as exc:
            raise unreachable(self.base_url, exc) from exc
        return Readiness.model_validate_json(response.content)

    def model(self) -> ModelInfo:
        """What the replica runs: the weights' fingerprint, the network, the precision, the default thresholds."""
        return self._call(Calls.model())

    def create_session(self, options: SessionOptions | None = None) -> SessionInfo:
        return self._call(Calls.create_session(options))

    def list_sessions(self) -> SessionList:
        return self._call(Calls.list_sessions())

    def get_session(self, session_id: str) -> SessionInfo:
        return self._call(Calls.get_session(session_id))

    def update_session(self, session_id: str, update: SessionUpdate) -> SessionInfo:
        """Change a live session's thresholds or counters from its next frame on (``PATCH``): only the fields
        ``update`` sets; its tracks and ids go on."""
        return self._call(Calls.update_session(session_id, update))

    def delete_session(self, session_id: str) -> None:
        self._call(Calls.delete_session(session_id))

    def track(
        self,
        session_id: str,
        frame: Frame,
        frame_index: int | None = None,
        timestamp: float | None = None,
    ) -> FrameResponse:
        """Send one frame. Retrying with the same ``frame_index`` after a lost response is safe: the server
        answers a repeat of the last index from its cache."""
        return self._call(Calls.track(session_id, frame, frame_index, timestamp))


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
        max_message_bytes: int = WS_MAX_MESSAGE_BYTES,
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

    def send(self, frame: Frame, frame_index: int | None = None, timestamp: float | None = None) -> None:
        body, _ = frame_payload(frame, frame_index, timestamp)
        if self._credits is not None:
            while not self._credits.acquire(timeout=0.2):  # an answer frees one (recv, in another thread)
                if self._ws.state is State.CLOSED:
                    raise StreamClosed("the stream closed while a frame waited to be sent", None, "")
        try:
            self._ws.send(body)
        except ConnectionClosed as exc:
            raise closed_error(exc) from exc

    def recv(self, timeout_s: float | None = None) -> StreamMessage:
        try:
            message = parse_stream_message(self._ws.recv(timeout=timeout_s))
        except ConnectionClosed as exc:
            raise closed_error(exc) from exc
        if self._credits is not None:
            for _ in range(frames_answered(message)):
                self._credits.release()
        return message

    def remaining(self, timeout_s: float = 5.0) -> list[StreamMessage]:
        """After a :class:`StreamClosed`: the messages the server sent before its close and not read yet.

        A :meth:`send` can meet the close first: a server stopping (1012) answers every frame it had received and
        then closes, and those results wait here, in order; ``last_frame_index`` in the close counts them as
        answered. Reads until the close (at most ``timeout_s`` for a close still under way)."""
        messages: list[StreamMessage] = []
        try:
            while True:
                messages.append(self.recv(timeout_s=timeout_s))
        except (StreamClosed, TimeoutError):
            return messages

    def end(self) -> None:
        """Ask the server to finish the queued frames, send the end message and close."""
        try:
            self._ws.send(END_MESSAGE)
        except ConnectionClosed as exc:
            raise closed_error(exc) from exc

    def close(self) -> None:
        self._ws.__exit__(None, None, None)
