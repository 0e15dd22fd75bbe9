"""``WS /v1/sessions/{id}/stream``: frames in binary messages, one result per frame, in order."""

from __future__ import annotations

from fastapi import APIRouter, WebSocket

from api_schemas import ErrorKind, ResultFormat
from service.auth import accepted_subprotocol, authorization_error
from service.deps import RuntimeDep
from service.errors import (
    WS_CLOSE_CONFLICT,
    WS_CLOSE_NOT_FOUND,
    WS_CLOSE_UNAUTHORIZED,
    WS_CLOSE_UNSUPPORTED,
    ApiError,
)
from service.streaming import StreamConnection, close_reason

router = APIRouter(tags=["stream"])


@router.websocket("/v1/sessions/{session_id}/stream")
async def stream(websocket: WebSocket, session_id: str, runtime: RuntimeDep) -> None:
    """Binary messages: JPEG/PNG bytes or msgpack envelopes. Text: ``{"type": "end"}``.

    Query ``format=json`` (default: results as JSON text) or ``format=msgpack`` (binary results).
    A browser, which cannot set headers here, offers the API key as the subprotocol ``gsdt.key.<base64url>``
    beside ``gsdt.v1`` (see service.auth).
    Close codes: 1000 end, 1009 message too large, 4401 unauthorized, 4404 unknown session,
    4409 another stream is attached, 1003 bad query.
    """
    await websocket.accept(subprotocol=accepted_subprotocol(websocket))
    error = authorization_error(websocket, runtime.settings.api_keys)
    if error is not None:
        runtime.metrics.error(error.kind)
        await websocket.close(WS_CLOSE_UNAUTHORIZED, close_reason(error.kind))
        return
    raw_format = websocket.query_params.get("format", ResultFormat.JSON.value).lower()
    try:
        fmt = ResultFormat(raw_format)
    except ValueError:
        runtime.metrics.error(ErrorKind.INVALID_REQUEST)
        await websocket.close(
            WS_CLOSE_UNSUPPORTED, close_reason(ErrorKind.INVALID_REQUEST, expected="json|msgpack")
        )
        return
    try:
        session = runtime.sessions.get(session_id)
    except ApiError as exc:
        runtime.metrics.error(exc.kind)
        await websocket.close(WS_CLOSE_NOT_FOUND, close_reason(exc.kind))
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
        )
        await connection.run()
    finally:
        session.streaming = False
        runtime.sessions.touch(session)
