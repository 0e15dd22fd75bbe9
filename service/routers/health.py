"""Health probes (never behind authentication)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from starlette.requests import Request

from api_schemas import Health, Readiness, StoreStatus

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The process is alive")
@router.head("/healthz", include_in_schema=False)  # uptime monitors and some balancers probe with HEAD
async def healthz() -> Health:
    return Health()


@router.get(
    "/readyz",
    response_model=Readiness,
    summary="Can serve frames: model loaded, worker running (a full replica, or one whose store is down, is ready)",
    responses={503: {"model": Readiness, "description": "not ready: the model is loading or the worker stopped"}},
)
@router.head("/readyz", include_in_schema=False)  # the same status, no body
async def readyz(request: Request) -> JSONResponse:
    runtime = getattr(request.app.state, "runtime", None)
    reasons: list[str] = []
    live = max_sessions = free = 0
    worker_running = False
    degraded = False
    store = StoreStatus.NONE
    if runtime is None:
        reasons.append("the model is not loaded")
    else:
        worker_running = runtime.processor.worker.running
        live = runtime.sessions.live_count()
        max_sessions = runtime.sessions.max_sessions
        free = runtime.sessions.free_count()
        if not worker_running:
            reasons.append(f"the inference worker is {runtime.processor.worker.state.value}")
        if runtime.draining:
            reasons.append("shutting down: WebSocket streams are being drained, new ones refused (1012)")
        session_store = runtime.sessions.store
        if session_store is not None:
            store = StoreStatus.UP if session_store.up else StoreStatus.DOWN
            if not session_store.up:
                degraded = True
                reasons.append(
                    f"degraded: the session store {session_store.safe_url} does not answer "
                    f"({session_store.last_error or 'not reached yet'}); frames are served from memory, snapshots "
                    "resume when it is back"
                )
    ready = runtime is not None and worker_running and not runtime.draining
    body = Readiness(
        ready=ready,
        degraded=degraded,
        model_loaded=runtime is not None,
        worker_running=worker_running,
        store=store,
        live_sessions=live,
        max_sessions=max_sessions,
        free_sessions=free,
        reasons=reasons,
    )
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if body.ready else 503)
