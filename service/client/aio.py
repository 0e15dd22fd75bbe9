"""The asyncio clients, for applications on an event loop (a FastAPI app, an aiohttp worker): the same calls,
results and errors as :mod:`service.client.sync`, awaited.

REST::

    async with AsyncTrackingClient("http://127.0.0.1:8000") as client:
        session = await client.create_session(SessionOptions(fps=25))
        result = await client.track(session.session_id, jpeg_bytes, frame_index=1)

WebSocket (send and receive from two tasks; ``max_in_flight`` bounds the frames sent and not yet answered)::

    async with await AsyncStreamClient.connect(client.base_url, session.session_id, max_in_flight=5) as stream:
        await stream.send(jpeg_bytes)
        message = await stream.recv()
"""

from __future__ import annotations

import asyncio
from types import TracebackType
from typing import Any

import httpx
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.protocol import State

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


class AsyncTrackingClient:
    """REST client on asyncio; results come back as msgpack unless ``use_msgpack`` is False."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout_s: float = 60.0,
        use_msgpack: bool = True,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self._http = httpx.AsyncClient(base_url=self.base_url, headers=client_headers(api_key, use_msgpack),
                                       timeout=timeout_s)

    async def __aenter__(self) -> AsyncTrackingClient:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _call(self, call: Call) -> Any:
        try:
            response = await self._http.request(call.method, call.path, **call.kwargs)
        except httpx.TransportError as exc:
            raise unreachable(self.base_url, exc) from exc
        if response.status_code >= 400:
            raise error_from_response(response)
        return parse_response(response, call.model)

    async def health(self) -> Health:
        return await self._call(Calls.health())

    async def ready(self) -> Readiness:
        """The readiness probe's answer, ready or not (``/readyz`` is 503 until the model is loaded)."""
        try:
            response = await self._http.get("/readyz")
        except httpx.TransportError as exc:
            raise unreachable(self.base_url, exc) from exc
        return Readiness.model_validate_json(response.content)

    async def model(self) -> ModelInfo:
        """What the replica runs: the weights' fingerprint, the network, the precision, the default thresholds."""
        return await self._call(Calls.model())

    async def create_session(self, options: SessionOptions | None = None) -> SessionInfo:
        return await self._call(Calls.create_session(options))

    async def list_sessions(self) -> SessionList:
        return await self._call(Calls.list_sessions())

    async def get_session(self, session_id: str) -> SessionInfo:
        return await self._call(Calls.get_session(session_id))

    async def update_session(self, session_id: str, update: SessionUpdate) -> SessionInfo:
        """Change a live session's thresholds or counters from its next frame on (``PATCH``): only the fields
        ``update`` sets; its tracks and ids go on."""
        return await self._call(Calls.update_session(session_id, update))

    async def delete_session(self, session_id: str) -> None:
        await self._call(Calls.delete_session(session_id))

    async def track(
        self,
        session_id: str,
        frame: Frame,
        frame_index: int | None = None,
        timestamp: float | None = None,
    ) -> FrameResponse:
        """Send one frame (see :meth:`TrackingClient.track`: a repeat of the last index is answered again)."""
        return await self._call(Calls.track(session_id, frame, frame_index, timestamp))


class AsyncStreamClient:
    """A WebSocket stream of one session on asyncio (send and recv may run in different tasks).

    ``max_in_flight``: as :class:`~service.client.sync.StreamClient`'s: :meth:`send` waits while that many
    frames are unanswered, until :meth:`recv` (in another task) receives an answer."""

    def __init__(self, connection: ClientConnection, max_in_flight: int | None = None) -> None:
        if max_in_flight is not None and max_in_flight < 1:
            raise ValueError(f"max_in_flight must be at least 1, got {max_in_flight}")
        self._ws = connection
        self._credits = asyncio.Semaphore(max_in_flight) if max_in_flight is not None else None

    @classmethod
    async def connect(
        cls,
        base_url: str,
        session_id: str,
        api_key: str | None = None,
        fmt: ResultFormat = ResultFormat.MSGPACK,
        open_timeout_s: float = 30.0,
        max_message_bytes: int = WS_MAX_MESSAGE_BYTES,
        on_full: OnFull = OnFull.DROP,
        max_in_flight: int | None = None,
    ) -> AsyncStreamClient:
        """Open the stream (``on_full`` and ``max_in_flight`` as :meth:`StreamClient.connect`)."""
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else None
        url = websocket_url(base_url, session_id, fmt, on_full)
        try:
            connection = await ws_connect(url, additional_headers=headers, open_timeout=open_timeout_s,
                                          max_size=max_message_bytes, compression=None)
        except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:
            raise ServiceUnavailable(f"cannot open a WebSocket to {url}: {type(exc).__name__}: {exc}") from exc
        return cls(connection, max_in_flight)

    async def __aenter__(self) -> AsyncStreamClient:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    async def send(self, frame: Frame, frame_index: int | None = None, timestamp: float | None = None) -> None:
        body, _ = frame_payload(frame, frame_index, timestamp)
        if self._credits is not None:
            while True:  # an answer frees one (recv, in another task)
                try:
                    await asyncio.wait_for(self._credits.acquire(), timeout=0.2)
                    break
                except TimeoutError:
                    if self._ws.state is State.CLOSED:
                        raise StreamClosed("the stream closed while a frame waited to be sent", None, "") from None
        try:
            await self._ws.send(body)
        except ConnectionClosed as exc:
            raise closed_error(exc) from exc

    async def recv(self, timeout_s: float | None = None) -> StreamMessage:
        """The next message: a :class:`FrameResponse`, a :class:`StreamError` or the :class:`StreamEnd`. Raises
        TimeoutError after ``timeout_s``, :class:`StreamClosed` when the server closed the stream."""
        try:
            data = await asyncio.wait_for(self._ws.recv(), timeout=timeout_s)
        except ConnectionClosed as exc:
            raise closed_error(exc) from exc
        message = parse_stream_message(data)
        if self._credits is not None:
            for _ in range(frames_answered(message)):
                self._credits.release()
        return message

    async def remaining(self, timeout_s: float = 5.0) -> list[StreamMessage]:
        """After a :class:`StreamClosed`: the messages the server sent before its close and not read yet, in order
        (see :meth:`StreamClient.remaining <service.client.sync.StreamClient.remaining>`)."""
        messages: list[StreamMessage] = []
        try:
            while True:
                messages.append(await self.recv(timeout_s=timeout_s))
        except (StreamClosed, TimeoutError):
            return messages

    async def end(self) -> None:
        """Ask the server to finish the queued frames, send the end message and close."""
        try:
            await self._ws.send(END_MESSAGE)
        except ConnectionClosed as exc:
            raise closed_error(exc) from exc

    async def aclose(self) -> None:
        await self._ws.close()
