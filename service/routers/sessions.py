"""``/v1/sessions``: create, list, describe, change, delete."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Response

from api_schemas import SessionInfo, SessionList, SessionOptions, SessionUpdate
from service.deps import Authorized, MetricsDep, ResultFormatDep, RuntimeDep, SessionDep, SessionsDep, TenantDep
from service.responses import (
    SESSION_NOT_FOUND_DOC,
    STORE_UNAVAILABLE_DOC,
    UNAUTHORIZED_DOC,
    encode,
    error_doc,
    negotiated_doc,
)

router = APIRouter(prefix="/v1/sessions", tags=["sessions"], dependencies=[Authorized])


@router.post(
    "",
    status_code=201,
    response_model=SessionInfo,
    summary="Open a tracking session",
    responses={
        201: negotiated_doc(SessionInfo, "the new session"),
        401: UNAUTHORIZED_DOC,
        415: error_doc("a body sent under a Content-Type other than application/json (unsupported_media_type)"),
        422: error_doc("the options break a bound (see the SessionOptions schema), or name a layer the model lacks"),
        429: error_doc(
            "the server holds its maximum of live sessions, or this API key its quota (GSDT_MAX_SESSIONS_PER_KEY; "
            "error session_quota_exceeded, with the quota and the count); Retry-After says when to retry"
        ),
    },
)
async def create_session(
    runtime: RuntimeDep,
    metrics: MetricsDep,
    fmt: ResultFormatDep,
    tenant: TenantDep,
    # Not Optional: "SessionOptions | None" would document anyOf [SessionOptions, null]; no body (or an empty
    # one) still gives the defaults, and the documented schema is exactly the validated one.
    options: Annotated[SessionOptions, Body(default_factory=SessionOptions)],
) -> Response:
    session = await runtime.sessions.open(options, tenant)
    metrics.sessions_created.inc()
    return encode(session.info(runtime.sessions.ttl_s), fmt, status_code=201)


@router.get(
    "",
    response_model=SessionList,
    summary="List this API key's live sessions",
    responses={200: negotiated_doc(SessionList, "the caller's live sessions"), 401: UNAUTHORIZED_DOC},
)
async def list_sessions(sessions: SessionsDep, fmt: ResultFormatDep, tenant: TenantDep) -> Response:
    body = SessionList(
        sessions=[s.info(sessions.ttl_s) for s in sessions.list(tenant)],
        max_sessions=sessions.max_sessions,
        max_sessions_per_key=sessions.max_per_tenant,
    )
    return encode(body, fmt)


@router.get(
    "/{session_id}",
    response_model=SessionInfo,
    summary="Describe a session",
    responses={
        200: negotiated_doc(SessionInfo, "the session"),
        401: UNAUTHORIZED_DOC,
        404: SESSION_NOT_FOUND_DOC,
        503: STORE_UNAVAILABLE_DOC,
    },
)
async def get_session(session: SessionDep, sessions: SessionsDep, fmt: ResultFormatDep) -> Response:
    return encode(session.info(sessions.ttl_s), fmt)


@router.patch(
    "/{session_id}",
    response_model=SessionInfo,
    summary="Change a live session's thresholds or counters",
    responses={
        200: negotiated_doc(SessionInfo, "the session with its new options, in force from its next frame"),
        401: UNAUTHORIZED_DOC,
        404: SESSION_NOT_FOUND_DOC,
        409: error_doc("another replica wrote the session since this one read it (session_conflict): nothing was "
                       "changed here; send the update again"),
        415: error_doc("a body sent under a Content-Type other than application/json (unsupported_media_type)"),
        422: error_doc("an option breaks a bound, is not one a session may change (fps, layer, input_size), or "
                       "the session's options with it do not fit together; nothing is changed"),
        503: STORE_UNAVAILABLE_DOC,
    },
)
async def update_session(session: SessionDep, sessions: SessionsDep, fmt: ResultFormatDep,
                         update: Annotated[SessionUpdate, Body()]) -> Response:
    """Thresholds and counters of a live session, from its next frame on: the tracks, their ids and the frame
    count go on (a frame in flight finishes with the options it started with)."""
    await sessions.update(session, update)
    return encode(session.info(sessions.ttl_s), fmt)


@router.delete(
    "/{session_id}",
    status_code=204,
    summary="Close a session",
    responses={
        204: {"description": "closed (here and in the session store)"},
        401: UNAUTHORIZED_DOC,
        404: SESSION_NOT_FOUND_DOC,
        503: STORE_UNAVAILABLE_DOC,
    },
)
async def delete_session(session_id: str, sessions: SessionsDep, tenant: TenantDep) -> Response:
    await sessions.remove(session_id, tenant)  # here and in the store
    return Response(status_code=204)
