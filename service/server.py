"""Running the app under uvicorn with the limits the settings imply."""

from __future__ import annotations

from typing import Any

import uvicorn
from fastapi import FastAPI

from service.logs import log_config
from service.settings import Settings


def uvicorn_config(app: FastAPI, settings: Settings, **overrides: object) -> uvicorn.Config:
    """One process, one event loop. WebSocket messages up to 2x the frame limit reach the app, which closes
    over-limit ones with 1009 and a JSON reason; larger ones are refused by the protocol layer (also 1009).

    No permessage-deflate on WebSockets: frames are JPEG/PNG (compressed already) and results are a few hundred
    bytes, so deflating them only costs CPU -- measured on 2 cores, one stream of 95 KB JPEG frames: 8.0-9.4 ms a
    round trip beyond the step with it, 1.9-2.6 ms without (REST: 6.5-7.7)."""
    log_level = str(overrides.get("log_level", settings.log_level))
    options: dict[str, Any] = {  # uvicorn.Config's keyword arguments
        "host": settings.host,
        "port": settings.port,
        "workers": 1,
        "log_level": settings.log_level,
        "ws_max_size": settings.max_message_bytes * 2,
        "ws_ping_interval": 20.0,
        "ws_ping_timeout": 20.0,
        "ws_per_message_deflate": False,
        "timeout_graceful_shutdown": 10,
        "proxy_headers": True,
        "log_config": log_config(log_level, settings.log_format),
    }
    options.update(overrides)
    return uvicorn.Config(app, **options)
