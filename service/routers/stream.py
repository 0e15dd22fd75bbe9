"""``WS /v1/sessions/{id}/stream``: frames in binary messages, one result per frame, in order."""

from __future__ import annotations

from enum import Enum
from typing import TypeVar

from fastapi import APIRouter, WebSocket

from api_schemas import ErrorKind, OnFull, ResultFormat
from service.auth import accepted_subprotocol, authorization_error, presented_key, tenant_of
from service.deps import RuntimeDep
from service.errors import (
    WS_CLOSE_CONFLICT,
    WS_CLOSE_NOT_FOUND,
    WS_CLOSE_SERVICE_RESTART,
    WS_CLOSE_TRY_AGAIN,
    WS_CLOSE_UNAUTHORIZED,
    WS_CLOSE_UNSUPPORTED,
    ApiError,
)
from service.streaming import StreamConnection, close_reason, shutting_down_reason

router = APIRouter(tags=["stream"])

E = TypeVar("E", bound=Enum)


class _BadQuery(ValueError):
    def __init__(self, name: str, expected: str, received: str) -> None:
        super().__init__(f"{name}: expected {expected}, got {received!r}")
        self.name = name
        self.expected = expected
        self.received = received[:24]  # the close reason has 123 bytes


def _query_choice(websocket: WebSocket, name: str, default: E) -> E:
    """The enum member a query parameter names (case-insensitive), ``default`` when it is absent."""
    choices = type(default)
    raw = websocket.query_params.get(name)
    if raw is None:
        return default
    try:
        return choices(raw.lower())
    except ValueError:
        raise _BadQuery(name, "|".join(str(c.value) for c in choices), raw) from None


@router.websocket("/v1/sessions/{session_id}/stream")
async def stream(websocket: WebSocket, session_id: str, runtime: RuntimeDep) -> None:
    """Binary messages: JPEG/PNG/WebP bytes or msgpack envelopes. Text: ``{"type": "end"}``.

    Query ``format=json`` (default: results as JSON text) or ``format=msgpack`` (binary results);
    ``on_full=drop`` (default: a full queue drops its oldest frame, reported) or ``on_full=wait`` (the server
    stops reading until there is room: every frame gets a result). The README has the whole protocol.
    A browser, which cannot set headers here, offers the API key as the subprotocol ``gsdt.key.<base64url>``
    beside ``gsdt.v1`` (see service.auth).
    Close codes: 1000 end, 1003 bad query, 1009 message too large, 1011 internal error, 4401 unauthorized,
    4404 unknown (or deleted) session, 4409 another stream is attached (or another replica advanced the
    session: reconnect), 1013 the session is not on this replica and the store is down (try again), 1012 the
    server is stopping (the frames received were answered: reconnect and resume after ``last_frame_index``).
    """
    await websocket.accept(subprotocol=accepted_subprotocol(websocket))
    if runtime.draining:
        runtime.metrics.error(ErrorKind.SHUTTING_DOWN)
        await websocket.close(WS_CLOSE_SERVICE_RESTART, shutting_down_reason())
        return
    error = authorization_error(websocket, runtime.settings.api_keys)
    if error is not None:
        runtime.metrics.error(error.kind)
        await websocket.close(WS_CLOSE_UNAUTHORIZED, close_reason(error.kind))
        return
    try:
        fmt = _query_choice(websocket, "format", ResultFormat.JSON)
        on_full = _query_choice(websocket, "on_full", OnFull.DROP)
    except _BadQuery as exc:
        runtime.metrics.error(ErrorKind.INVALID_REQUEST)
        await websocket.close(
            WS_CLOSE_UNSUPPORTED,
            close_reason(ErrorKind.INVALID_REQUEST, param=exc.name, expected=exc.expected, received=exc.received),
        )
        return
    try:
        # another key's session closes 4404 with the reason of an unknown one: its existence is not revealed
        tenant = tenant_of(presented_key(websocket), runtime.settings.api_keys)
        session = await runtime.sessions.fetch(session_id, tenant)
    except ApiError as exc:
        runtime.metrics.error(exc.kind)
        code = WS_CLOSE_TRY_AGAIN if exc.status_code == 503 else WS_CLOSE_NOT_FOUND
        await websocket.close(code, close_reason(exc.kind))
        return
    if session.streaming:
        runtime.metrics.error(ErrorKind.SESSION_BUSY)
        await websocket.close(WS_CLOSE_CONFLICT, close_reason(ErrorKind.SESSION_BUSY))
        return
    session.streaming = True
    try:
        connection = StreamConnection(
            websocket,
            session,
            runtime.processor,
            runtime.metrics,
            fmt,
            queue_size=runtime.settings.ws_queue_size,
            max_message_bytes=runtime.settings.max_message_bytes,
            on_full=on_full,
        )
        runtime.streams.add(connection)
        try:
            await connection.run()
        finally:
            runtime.streams.discard(connection)
    finally:
        session.streaming = False
        runtime.sessions.touch(session)
