"""Request ids: every response and WebSocket handshake carries ``X-Request-ID``, the client's (where usable) or a
new one, errors included."""

from __future__ import annotations

import json
import re

import httpx
import pytest
from websockets.sync.client import connect

from gsdt_core.pipeline import Engine
from service.settings import Settings

from service_helpers import LiveServer


def test_each_response_has_an_id_the_clients_when_usable(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    with httpx.Client(base_url=server.url) as http:
        first, second = http.get("/healthz"), http.get("/healthz")
        assert re.fullmatch(r"[0-9a-f]{32}", first.headers["x-request-id"])
        assert first.headers["x-request-id"] != second.headers["x-request-id"]
        assert http.get("/v1/sessions", headers={"X-Request-ID": "trace-42:a.b_c"}).headers["x-request-id"] \
            == "trace-42:a.b_c"
        for unusable in ("x" * 129, "two words", "a;b"):  # too long, other characters: replaced, not logged
            got = http.get("/healthz", headers={"X-Request-ID": unusable}).headers["x-request-id"]
            assert re.fullmatch(r"[0-9a-f]{32}", got), (unusable, got)
        sid = http.post("/v1/sessions").json()["session_id"]
        refused = http.post(f"/v1/sessions/{sid}/frames", content=b"not an image",
                            headers={"Content-Type": "image/jpeg", "X-Request-ID": "bad-frame-1"})
        assert refused.status_code == 400 and refused.headers["x-request-id"] == "bad-frame-1"
        assert http.get("/nowhere", headers={"X-Request-ID": "lost"}).headers["x-request-id"] == "lost"
    with connect(f"{server.ws_url}/v1/sessions/{sid}/stream", additional_headers={"X-Request-ID": "ws-7"}) as ws:
        assert ws.response is not None and ws.response.headers["x-request-id"] == "ws-7"
        ws.send(tud_jpegs[0])
        assert '"frame_index":1' in str(ws.recv(timeout=60)).replace(" ", "")


def test_an_unexpected_error_carries_the_id_and_the_cors_headers(engine: Engine,
                                                                  capfd: pytest.CaptureFixture[str]) -> None:
    live = LiveServer(Settings(cors_origins="http://app.example", log_format="json"), engine)

    def boom() -> None:
        raise RuntimeError("a bug")

    live.app.add_api_route("/boom", boom)  # a route with a bug, to reach Starlette's outermost error handler
    with live, httpx.Client(base_url=live.url) as http:
        response = http.get("/boom", headers={"X-Request-ID": "bug-1", "Origin": "http://app.example"})
        assert response.status_code == 500 and response.json()["error"] == "internal"
        assert response.headers["x-request-id"] == "bug-1"
        assert response.headers["access-control-allow-origin"] == "http://app.example"
        assert http.get("/healthz").status_code == 200  # the server carries on, on the same connection
    logged = [json.loads(line) for line in capfd.readouterr().err.splitlines() if line.startswith("{")]
    errors = [line for line in logged if line["level"] == "error"]
    assert len(errors) == 1 and errors[0]["request_id"] == "bug-1", logged
    assert "GET /boom" in errors[0]["message"] and "RuntimeError: a bug" in errors[0]["exception"]
