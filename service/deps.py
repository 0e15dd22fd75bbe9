"""FastAPI dependencies, as ``Annotated`` aliases.

All ``async def``: they only read the app state, the headers and the session table, and FastAPI runs a plain
``def`` dependency on its thread pool -- a thread hop each, ~8 per frame request, on a loaded 2-core machine.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated

from fastapi import Depends, Header, Request
from starlette.requests import HTTPConnection

from api_schemas import ModelInfo, ResultFormat
from api_schemas.codec import JSON_MEDIA_TYPE, MSGPACK_MEDIA_TYPES, media_type
from service.auth import authorization_error, presented_key, tenant_of
from service.metrics import ServiceMetrics
from service.processing import FrameProcessor
from service.sessions import Session, SessionManager
from service.settings import Settings
from service.streaming import StreamConnection

if TYPE_CHECKING:
    from gsdt_core.pipeline import Engine


@dataclass
class Runtime:
    """What the lifespan builds once and every request uses."""

    settings: Settings
    engine: Engine
    sessions: SessionManager
    processor: FrameProcessor
    metrics: ServiceMetrics
    model: ModelInfo  # what this replica runs (GET /v1/model), read once at start-up
    # the WebSocket streams attached now (service.draining ends them before the server stops), and whether the
    # server is stopping (readiness 503, new streams refused)
    streams: set[StreamConnection] = field(default_factory=set)
    draining: bool = False


async def get_runtime(conn: HTTPConnection) -> Runtime:
    runtime: Runtime | None = getattr(conn.app.state, "runtime", None)
    if runtime is None:
        raise RuntimeError("the service runtime is not started (lifespan not run)")
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


async def get_settings(conn: HTTPConnection) -> Settings:
    return conn.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


async def require_api_key(request: Request, settings: SettingsDep) -> None:
    error = authorization_error(request, settings.api_keys)
    if error is not None:
        raise error


Authorized = Depends(require_api_key)


async def get_tenant(request: Request, settings: SettingsDep) -> str:
    """Who owns what this request makes or sees: an opaque id of its (valid) API key; one anonymous tenant
    without ``GSDT_API_KEYS``. Checks the key itself, so it never runs before authentication."""
    await require_api_key(request, settings)
    return tenant_of(presented_key(request), settings.api_keys)


TenantDep = Annotated[str, Depends(get_tenant)]


async def get_sessions(runtime: RuntimeDep) -> SessionManager:
    return runtime.sessions


SessionsDep = Annotated[SessionManager, Depends(get_sessions)]


async def get_session(session_id: str, sessions: SessionsDep, tenant: TenantDep) -> Session:
    """The tenant's open session (with a store: loaded from it when another replica had it); another tenant's is
    404, with the body of an unknown id."""
    return await sessions.fetch(session_id, tenant)


SessionDep = Annotated[Session, Depends(get_session)]


async def get_processor(runtime: RuntimeDep) -> FrameProcessor:
    return runtime.processor


ProcessorDep = Annotated[FrameProcessor, Depends(get_processor)]


async def get_metrics(runtime: RuntimeDep) -> ServiceMetrics:
    return runtime.metrics


MetricsDep = Annotated[ServiceMetrics, Depends(get_metrics)]


def _quality(entry: str) -> float:
    """An Accept entry's ``q`` (RFC 9110 12.4.2): ``'application/msgpack;q=0.5'`` -> 0.5; none, or one that is not
    a number, -> 1."""
    for param in entry.split(";")[1:]:
        name, _, value = param.partition("=")
        if name.strip().lower() == "q":
            try:
                q = float(value.strip())
            except ValueError:
                return 1.0
            return min(max(q, 0.0), 1.0) if q == q else 1.0
    return 1.0


def wants_msgpack(accept: str | None) -> bool:
    """Whether an ``Accept`` header asks for msgpack rather than JSON, by its q-values: a msgpack type named with
    ``q`` > 0 and at least JSON's (``application/json``, else ``application/*``, else ``*/*``; a tie goes to
    msgpack, which is named explicitly). ``'application/msgpack;q=0, application/json'`` -> False;
    ``'application/json;q=0.5, application/msgpack'`` -> True; no header, or none naming msgpack -> False."""
    if not accept:
        return False
    msgpack_q: float | None = None
    json_q: dict[str, float] = {}
    for entry in accept.split(","):
        mtype = media_type(entry)
        q = _quality(entry)
        if mtype in MSGPACK_MEDIA_TYPES:
            msgpack_q = max(q, msgpack_q or 0.0)
        elif mtype in (JSON_MEDIA_TYPE, "application/*", "*/*"):
            json_q[mtype] = max(q, json_q.get(mtype, 0.0))
    if not msgpack_q:
        return False
    for mtype in (JSON_MEDIA_TYPE, "application/*", "*/*"):
        if mtype in json_q:
            return msgpack_q >= json_q[mtype]
    return True


async def get_result_format(accept: Annotated[str | None, Header()] = None) -> ResultFormat:
    return ResultFormat.MSGPACK if wants_msgpack(accept) else ResultFormat.JSON


ResultFormatDep = Annotated[ResultFormat, Depends(get_result_format)]
