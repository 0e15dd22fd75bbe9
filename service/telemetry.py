"""FastAPI's native OpenTelemetry instrumentation, on for the signals whose global provider is configured
(``telemetry_config``, given to the app by ``create_app``).

FastAPI 0.163.2 instruments every request and WebSocket (spans, duration metrics, log records of failures) when it
finds a configured provider, and tells a configured one from the API's deferred proxy by module and class name.
opentelemetry-api 1.46 moved the logs API from ``opentelemetry._logs`` to ``opentelemetry.logs``, so its proxy
logger provider no longer matches FastAPI's list: with no OpenTelemetry SDK anywhere, every request still ran the
instrumentation, with nothing to send its records to (server CPU per ``GET /healthz`` 0.58 ms against 0.47 without
it, a Zen 5 core, uvicorn on 127.0.0.1). Here each signal is on where its provider is not the API's proxy, looked
at when the app is built: after ``opentelemetry-instrument`` or an application's start-up code has set them.
"""

from __future__ import annotations

import os
from typing import Any

from fastapi.telemetry import TelemetryConfig
from opentelemetry import logs as otel_logs
from opentelemetry import metrics, trace

# The classes of the API's deferred providers (opentelemetry-api 1.46: trace, metrics._internal, logs._internal),
# what the global getters return until an SDK's provider is set.
_PROXIES = frozenset({"ProxyTracerProvider", "_ProxyMeterProvider", "ProxyLoggerProvider"})


def configured(provider: Any) -> bool:
    """Whether ``provider`` is a real one (an SDK's, a vendor's, the API's no-op), not the API's deferred proxy."""
    return type(provider).__name__ not in _PROXIES


def telemetry_config(tracer_provider: Any = None, meter_provider: Any = None,
                     logger_provider: Any = None) -> TelemetryConfig:
    """FastAPI's ``telemetry=`` settings: tracing, metrics and logs each on where its provider (the argument, else
    the global one) is configured; all off with no OpenTelemetry SDK set up, the instrumentation then skipped.

    With ``FASTAPI_OTEL_AUTO_CONFIGURE=true`` FastAPI sets the providers up itself at start-up, after this: its
    defaults then (every signal on)."""
    if os.environ.get("FASTAPI_OTEL_AUTO_CONFIGURE", "").strip().lower() == "true":
        return {}
    return {
        "tracing": configured(tracer_provider or trace.get_tracer_provider()),
        "metrics": configured(meter_provider or metrics.get_meter_provider()),
        "logs": configured(logger_provider or otel_logs.get_logger_provider()),
    }
