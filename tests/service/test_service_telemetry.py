"""FastAPI's OpenTelemetry instrumentation runs only where a provider is set up (service.telemetry): with none, a
request goes by it; with one, the signal is on."""

from __future__ import annotations

import httpx
import pytest
from fastapi.telemetry import get_telemetry_data
from opentelemetry import trace
from opentelemetry.metrics import NoOpMeterProvider

from gsdt_core.pipeline import Engine
from service.settings import Settings
from service.telemetry import configured, telemetry_config

from service_helpers import LiveServer


def test_no_provider_no_instrumentation(engine: Engine) -> None:
    """No OpenTelemetry SDK in the test environment: a request of the real server carries no telemetry data
    (FastAPI 0.163.2 alone instruments it: opentelemetry-api 1.46's logger proxy is not in its list)."""
    assert telemetry_config() == {"tracing": False, "metrics": False, "logs": False}
    live = LiveServer(Settings(), engine)

    @live.app.get("/telemetry-probe")
    def probe() -> dict[str, bool]:
        return {"instrumented": get_telemetry_data() is not None}

    with live, httpx.Client(base_url=live.url) as http:
        assert http.get("/healthz").status_code == 200
        assert http.get("/telemetry-probe").json() == {"instrumented": False}


def test_each_configured_provider_turns_its_signal_on(monkeypatch: pytest.MonkeyPatch) -> None:
    assert not configured(trace.get_tracer_provider())  # the API's proxy until an SDK's provider is set
    assert configured(trace.NoOpTracerProvider())
    assert telemetry_config(tracer_provider=trace.NoOpTracerProvider()) == {
        "tracing": True, "metrics": False, "logs": False}
    assert telemetry_config(meter_provider=NoOpMeterProvider())["metrics"]
    monkeypatch.setenv("FASTAPI_OTEL_AUTO_CONFIGURE", "true")  # FastAPI sets them up at start-up: its defaults
    assert telemetry_config() == {}
