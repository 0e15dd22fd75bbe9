"""``/v1/sessions``: create, list, describe, delete."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Response

from api_schemas import ErrorBody, SessionInfo, SessionList, SessionOptions
from service.deps import Authorized, MetricsDep, ResultFormatDep, RuntimeDep, SessionDep, SessionsDep
from service.responses import MSGPACK_RESPONSE_DOC, encode

router = APIRouter(prefix="/v1/sessions", tags=["sessions"], dependencies=[Authorized])

ERRORS: dict[int | str, dict[str, Any]] = {  # FastAPI's `responses`
    401: {"model": ErrorBody, "description": "missing or invalid API key"},
    404: {"model": ErrorBody, "description": "unknown session"},
}


@router.post(
    "",
    status_code=201,
    response_model=SessionInfo,
    summary="Open a tracking session",
    responses={200: MSGPACK_RESPONSE_DOC, 429: {"model": ErrorBody, "description": "too many sessions"}, **ERRORS},
)
async def create_session(
    runtime: RuntimeDep,
    metrics: MetricsDep,
    fmt: ResultFormatDep,
    options: Annotated[SessionOptions | None, Body()] = None,
) -> Response:
    session = runtime.sessions.create(options or SessionOptions())
    metrics.sessions_created.inc()
    return encode(session.info(runtime.sessions.ttl_s), fmt, status_code=201)


@router.get("", response_model=SessionList, summary="List live sessions", responses=ERRORS)
async def list_sessions(sessions: SessionsDep, fmt: ResultFormatDep) -> Response:
    body = SessionList(
        sessions=[s.info(sessions.ttl_s) for s in sessions.list()],
        max_sessions=sessions.max_sessions,
    )
    return encode(body, fmt)


@router.get("/{session_id}", response_model=SessionInfo, summary="Describe a session", responses=ERRORS)
async def get_session(session: SessionDep, sessions: SessionsDep, fmt: ResultFormatDep) -> Response:
    return encode(session.info(sessions.ttl_s), fmt)


@router.delete("/{session_id}", status_code=204, summary="Close a session", responses=ERRORS)
async def delete_session(session_id: str, sessions: SessionsDep) -> Response:
    sessions.delete(session_id)
    return Response(status_code=204)
