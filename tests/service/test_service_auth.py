"""Optional API keys: off by default; when configured, 401 on every route but the health probes."""

from __future__ import annotations

import base64
import json

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from service.auth import WS_KEY_PREFIX, WS_SUBPROTOCOL
from service.client import ServiceError, TrackingClient

from service_helpers import LiveServer

KEYS = "k-one,k-two"
PROTECTED = [
    ("POST", "/v1/sessions"),
    ("GET", "/v1/sessions"),
    ("GET", "/v1/sessions/x"),
    ("DELETE", "/v1/sessions/x"),
    ("POST", "/v1/sessions/x/frames"),
    ("GET", "/metrics"),
    ("GET", "/docs"),
    ("GET", "/openapi.json"),
    ("GET", "/docs/assets/swagger-ui-bundle.js"),
]


def test_without_keys_everything_is_open(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url) as http:
        assert http.get("/v1/sessions").status_code == 200
        assert http.get("/metrics").status_code == 200
        assert http.get("/docs").status_code == 200
        schema = http.get("/openapi.json").json()
        assert "/v1/sessions/{session_id}/frames" in schema["paths"]
        assert "image/jpeg" in schema["paths"]["/v1/sessions/{session_id}/frames"]["post"]["requestBody"]["content"]


def test_with_keys_every_route_but_health_needs_one(make_server: object, tud_jpegs: list[bytes]) -> None:
    live: LiveServer = make_server(api_keys=KEYS)  # type: ignore[operator]
    with httpx.Client(base_url=live.url) as http:
        assert http.get("/healthz").status_code == 200
        assert http.get("/readyz").status_code == 200
        for method, path in PROTECTED:
            wrong = ({}, {"Authorization": "Bearer wrong"}, {"X-API-Key": "k-three"}, {"Authorization": "k-one"})
            for headers in wrong:
                response = http.request(method, path, headers=headers)
                assert response.status_code == 401, (method, path, headers)
                assert response.json()["error"] == "unauthorized"
                assert response.headers["www-authenticate"].startswith("Bearer")
        for headers in ({"Authorization": "Bearer k-one"}, {"X-API-Key": "k-two"}, {"authorization": "bearer k-two"}):
            assert http.get("/v1/sessions", headers=headers).status_code == 200
            assert http.get("/metrics", headers=headers).status_code == 200
        created = http.post("/v1/sessions", headers={"X-API-Key": "k-one"})
        assert created.status_code == 201
        sid = created.json()["session_id"]
        frame = http.post(
            f"/v1/sessions/{sid}/frames",
            content=tud_jpegs[0],
            headers={"Content-Type": "image/jpeg", "Authorization": "Bearer k-one"},
        )
        assert frame.status_code == 200
        # a valid key that did not create the session finds nothing (test_service_tenancy has the rest)
        assert http.get(f"/v1/sessions/{sid}", headers={"Authorization": "Bearer k-two"}).status_code == 404

    with connect(f"{live.ws_url}/v1/sessions/{sid}/stream") as ws:
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 4401
    assert json.loads(closed.value.rcvd.reason)["error"] == "unauthorized"
    with connect(f"{live.ws_url}/v1/sessions/{sid}/stream", additional_headers={"X-API-Key": "k-one"}) as ws:
        ws.send(tud_jpegs[1])
        assert json.loads(ws.recv(timeout=60))["frame_index"] == 2

    with TrackingClient(live.url, api_key="k-one") as client:
        assert client.get_session(sid).frames_processed == 2
    with TrackingClient(live.url) as client, pytest.raises(ServiceError) as refused:
        client.list_sessions()
    assert refused.value.status == 401 and refused.value.body is not None


def key_protocol(key: str) -> str:
    return WS_KEY_PREFIX + base64.urlsafe_b64encode(key.encode()).decode().rstrip("=")


def test_websocket_key_subprotocol(make_server: object, tud_jpegs: list[bytes]) -> None:
    """What the viewer does (a browser sets no headers on a WebSocket): it offers gsdt.v1 and
    gsdt.key.<base64url key>; the server echoes gsdt.v1 only, never the key."""
    live: LiveServer = make_server(api_keys=("k-one", "ключ"))  # type: ignore[operator]
    with httpx.Client(base_url=live.url, timeout=30) as http:
        sid = http.post("/v1/sessions", headers={"X-API-Key": "k-one"}).json()["session_id"]
    url = f"{live.ws_url}/v1/sessions/{sid}/stream"
    with connect(url, subprotocols=[WS_SUBPROTOCOL, key_protocol("k-one")]) as ws:  # type: ignore[list-item]
        assert ws.subprotocol == WS_SUBPROTOCOL
        ws.send(tud_jpegs[0])
        message = json.loads(ws.recv(timeout=60))
        assert message["type"] == "result", message
    # any text: base64url carries UTF-8 in subprotocol token characters. The key is valid (not 4401), but
    # it did not create the session (HTTP headers cannot carry it), so it finds none: 4404.
    with connect(url, subprotocols=[WS_SUBPROTOCOL, key_protocol("ключ")]) as ws:  # type: ignore[list-item]
        assert ws.subprotocol == WS_SUBPROTOCOL
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 4404
    refused = [
        [WS_SUBPROTOCOL, key_protocol("k-three")],  # an unknown key
        [WS_SUBPROTOCOL, WS_KEY_PREFIX + "k-one"],  # not base64url of the key ("k-one" does not decode)
        [WS_SUBPROTOCOL, WS_KEY_PREFIX + "!!!"],  # not base64 at all
        [WS_SUBPROTOCOL],  # no key
    ]
    for protocols in refused:
        with connect(url, subprotocols=protocols) as ws:  # type: ignore[arg-type]
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=30)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 4401, protocols
        assert json.loads(closed.value.rcvd.reason)["error"] == "unauthorized"


def test_without_a_subprotocol_offered_none_is_echoed(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
    with connect(f"{server.ws_url}/v1/sessions/{sid}/stream") as ws:
        assert ws.subprotocol is None
        ws.send(tud_jpegs[0])
        assert json.loads(ws.recv(timeout=60))["type"] == "result"
