"""Request ids: every HTTP response and WebSocket handshake carries ``X-Request-ID``, the one the client sent
(1-128 characters of letters, digits and ``-_.:``) or a new one (32 hex digits), so that a client's report of a
failed request finds the server's log lines about it (``GSDT_LOG_FORMAT=json`` writes it on each).

Within a request the id is :func:`current_request_id` (a context variable: the handler, the access log line and
anything logged on the way see it) and ``request.state.request_id``.
"""

from __future__ import annotations

import logging
import re
import uuid
from contextvars import ContextVar

from starlette.types import ASGIApp, Message, Receive, Scope, Send

HEADER = "x-request-id"
_VALID = re.compile(r"[A-Za-z0-9._:-]{1,128}")
_current: ContextVar[str | None] = ContextVar("gsdt_request_id", default=None)
log = logging.getLogger(__name__)


def current_request_id() -> str | None:
    """The id of the request being served; None outside one (start-up, the sweeper)."""
    return _current.get()


def request_id_of(headers: list[tuple[bytes, bytes]]) -> str:
    """The client's ``X-Request-ID`` where it is a usable id, else a new one (a client's id that is too long or
    holds other characters is replaced, not trusted into the logs)."""
    for name, value in headers:
        if name.lower() == HEADER.encode():
            text = value.decode("latin-1")
            if _VALID.fullmatch(text):
                return text
            break
    return uuid.uuid4().hex


class RequestIdMiddleware:
    """Pure ASGI (no response buffering, WebSockets pass through): sets the id, adds it to the response.

    The outermost layer of the app (``service.app.ServiceApp``), so it also sees an unexpected exception that
    Starlette's error middleware has already answered with a 500: it logs it here, with the id, and does not
    pass it on to uvicorn, which would otherwise close the keep-alive connection under the client's next request.
    An exception before the response is complete goes on to uvicorn as before (it answers 500 or closes)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        request_id = request_id_of(scope.get("headers", []))
        scope.setdefault("state", {})["request_id"] = request_id
        header = (HEADER.encode(), request_id.encode())
        answered = False

        async def send_with_id(message: Message) -> None:
            nonlocal answered
            if message["type"] in ("http.response.start", "websocket.accept"):
                message["headers"] = [*message.get("headers", []), header]
            await send(message)
            if message["type"] == "http.response.body" and not message.get("more_body", False):
                answered = True

        token = _current.set(request_id)
        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            if not answered:
                # uvicorn logs it after this: the id stays set for that line (uvicorn runs each request in a
                # task of its own, with its own copy of the context, so it goes no further than this request)
                raise
            log.exception("unexpected error in %s %s, answered 500", scope.get("method"), scope.get("path"))
        _current.reset(token)
