"""Health probes (never behind authentication)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from starlette.requests import Request

from api_schemas import Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The process is alive")
async def healthz() -> Health:
    return Health()


@router.get(
    "/readyz",
    response_model=Readiness,
    summary="Model loaded, worker running, capacity left",
    responses={503: {"model": Readiness, "description": "not ready"}},
)
async def readyz(request: Request) -> JSONResponse:
    runtime = getattr(request.app.state, "runtime", None)
    reasons: list[str] = []
    live = max_sessions = 0
    worker_running = False
    if runtime is None:
        reasons.append("the model is not loaded")
    else:
        worker_running = runtime.processor.worker.running
        live = runtime.sessions.live_count()
        max_sessions = runtime.sessions.max_sessions
        if not worker_running:
            reasons.append(f"the inference worker is {runtime.processor.worker.state.value}")
        if live >= max_sessions:
            reasons.append(f"all {max_sessions} sessions are in use")
    body = Readiness(
        ready=not reasons,
        model_loaded=runtime is not None,
        worker_running=worker_running,
        live_sessions=live,
        max_sessions=max_sessions,
        reasons=reasons,
    )
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if body.ready else 503)
