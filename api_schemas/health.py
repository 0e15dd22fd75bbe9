"""Health and readiness probe bodies."""

from __future__ import annotations

from enum import Enum
from typing import Literal

from pydantic import BaseModel, Field


class Health(BaseModel):
    """``GET /healthz``: the process is alive."""

    status: Literal["ok"] = "ok"


class StoreStatus(str, Enum):
    """Where sessions are kept (``GSDT_REDIS_URL``)."""

    NONE = "none"  # no store configured: this process's memory only
    UP = "up"  # the store answers: every frame's snapshot is written
    DOWN = "down"  # the store does not answer: frames are served from memory (degraded)


class Readiness(BaseModel):
    """``GET /readyz``: the replica can serve frames (model loaded, inference worker running).

    200 while ready, 503 while not. Capacity is not readiness: a full replica still serves its live sessions (new
    ones get 429 on ``POST /v1/sessions``; ``gsdt_sessions_free`` in ``/metrics``), so a balancer keeps it. A
    session store that does not answer makes the replica ``degraded``, still ready: frames are served from memory
    and their snapshots resume when the store is back (pulling every replica because Redis blipped would stop all
    streams instead of none).
    """

    ready: bool = Field(description="model loaded and inference worker running: frames can be served")
    degraded: bool = Field(
        default=False, description="ready, but the session store does not answer (snapshots are skipped)"
    )
    model_loaded: bool
    worker_running: bool
    store: StoreStatus = Field(default=StoreStatus.NONE, description="the session store's state")
    live_sessions: int
    max_sessions: int
    free_sessions: int = Field(default=0, description="sessions that can still be created here (429 beyond)")
    reasons: list[str] = Field(description="why the replica is not ready or degraded; empty when neither")
