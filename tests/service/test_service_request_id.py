"""Request ids: every response and WebSocket handshake carries ``X-Request-ID``, the client's (where usable) or a
new one, errors included."""

from __future__ import annotations

import re

import httpx
from websockets.sync.client import connect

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
