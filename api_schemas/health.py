"""Health and readiness probe bodies."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel


class Health(BaseModel):
    """``GET /healthz``: the process is alive."""

    status: Literal["ok"] = "ok"


class Readiness(BaseModel):
    """``GET /readyz``: model loaded, worker running, capacity left."""

    ready: bool
    model_loaded: bool
    worker_running: bool
    live_sessions: int
    max_sessions: int
    reasons: list[str]
