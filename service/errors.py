"""Service errors: each carries an HTTP status and an :class:`api_schemas.ErrorBody`."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from api_schemas import JSON_MEDIA_TYPE, ErrorBody, ErrorKind
from api_schemas.errors import ErrorValue

# WebSocket close codes (4000-4999 are free for applications; 4xxx mirrors the HTTP status).
WS_CLOSE_NORMAL = 1000
WS_CLOSE_GOING_AWAY = 1001
WS_CLOSE_UNSUPPORTED = 1003
WS_CLOSE_TOO_BIG = 1009
WS_CLOSE_INTERNAL = 1011
WS_CLOSE_SERVICE_RESTART = 1012  # the replica is stopping (drained): reconnect, resume after last_frame_index
WS_CLOSE_TRY_AGAIN = 1013  # the session store is down and the session is not on this replica
WS_CLOSE_UNAUTHORIZED = 4401
WS_CLOSE_NOT_FOUND = 4404
WS_CLOSE_CONFLICT = 4409


class ApiError(Exception):
    """An error with a status code and a body that says what was expected and what came."""

    def __init__(
        self,
        status_code: int,
        kind: ErrorKind,
        detail: str,
        *,
        expected: ErrorValue = None,
        received: ErrorValue = None,
        expected_frame_index: int | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status_code = status_code
        self.body = ErrorBody(
            error=kind,
            detail=detail,
            expected=expected,
            received=received,
            expected_frame_index=expected_frame_index,
        )
        self.headers = headers or {}

    @property
    def kind(self) -> ErrorKind:
        return self.body.error

    def response(self) -> JSONResponse:
        return JSONResponse(
            status_code=self.status_code,
            content=self.body.model_dump(mode="json", exclude_none=True),
            headers=self.headers,
        )


def session_not_found(session_id: str) -> ApiError:
    return ApiError(
        404,
        ErrorKind.SESSION_NOT_FOUND,
        f"no live session {session_id!r} (never created, deleted, or evicted after being idle)",
        received=session_id,
    )


def install_error_handlers(app: FastAPI) -> None:
    """Register handlers so that every error, including validation and unknown routes, has an ErrorBody."""

    async def on_api_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, ApiError)
        metrics = getattr(request.app.state, "metrics", None)
        if metrics is not None:
            metrics.error(exc.kind)
        return exc.response()

    async def on_validation_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        errors = exc.errors()
        if any(tuple(err.get("loc", ())) == ("body",) and isinstance(err.get("input"), bytes) for err in errors):
            # FastAPI reads a body as JSON only under a JSON Content-Type; any other gives the model raw bytes
            # ("Input should be a valid dictionary"), which says nothing of the header that was wrong.
            received = request.headers.get("content-type") or "(no Content-Type)"
            error = ApiError(
                415,
                ErrorKind.UNSUPPORTED_MEDIA_TYPE,
                f"the body is a JSON object and must be sent as {JSON_MEDIA_TYPE}, not {received}",
                expected=JSON_MEDIA_TYPE,
                received=received,
            )
            return await on_api_error(request, error)
        problems = []
        for err in errors:
            loc = tuple(err.get("loc", ()))
            if err.get("type") == "json_invalid":
                # loc is ("body", character offset); msg only "JSON decode error", the reason is in ctx
                reason = (err.get("ctx") or {}).get("error", "JSON decode error")
                at = f" at character {loc[1]}" if len(loc) > 1 else ""
                problems.append(f"body: not valid JSON: {reason}{at}")
                continue
            where = ".".join(str(p) for p in loc)
            problems.append(f"{where}: {err.get('msg', 'invalid')}")
        error = ApiError(422, ErrorKind.INVALID_REQUEST, "; ".join(problems) or "invalid request")
        return await on_api_error(request, error)

    async def on_http_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        kinds = {404: ErrorKind.NOT_FOUND, 405: ErrorKind.METHOD_NOT_ALLOWED, 415: ErrorKind.UNSUPPORTED_MEDIA_TYPE}
        kind = kinds.get(exc.status_code, ErrorKind.INVALID_REQUEST)
        return ApiError(exc.status_code, kind, str(exc.detail), headers=dict(exc.headers or {})).response()

    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:
        error = ApiError(500, ErrorKind.INTERNAL, f"internal error: {type(exc).__name__}")
        return await on_api_error(request, error)

    app.add_exception_handler(Exception, on_unexpected)
    app.add_exception_handler(ApiError, on_api_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
