"""Tenancy with GSDT_API_KEYS: a session belongs to the key that made it; other keys get 404 (the body of an
unknown id) on every route and the WebSocket, list only their own, and one key has a session quota."""

from __future__ import annotations

import base64
import json
import uuid

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from service.auth import ANONYMOUS_TENANT, WS_KEY_PREFIX, WS_SUBPROTOCOL, key_is_valid, tenant_of
from service.settings import Settings

from service_helpers import LiveServer, metrics

KEYS = "k-one,k-two"
ONE = {"Authorization": "Bearer k-one"}
TWO = {"X-API-Key": "k-two"}


def _body(response: httpx.Response, session_id: str) -> object:
    """The JSON body with the session id written as ID, to compare the bodies of two ids."""
    return json.loads(response.text.replace(session_id, "ID"))


def _ws_close(url: str, **kwargs: object) -> tuple[int, str]:
    with connect(url, **kwargs) as ws:  # type: ignore[arg-type]
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
    assert closed.value.rcvd is not None
    return closed.value.rcvd.code, closed.value.rcvd.reason


def test_each_key_sees_and_touches_only_its_own_sessions(make_server: object, tud_jpegs: list[bytes]) -> None:
    live: LiveServer = make_server(api_keys=KEYS)  # type: ignore[operator]
    with httpx.Client(base_url=live.url, timeout=60) as http:
        a = http.post("/v1/sessions", headers=ONE).json()["session_id"]
        b = http.post("/v1/sessions", headers=TWO).json()["session_id"]
        a2 = http.post("/v1/sessions", headers={"X-API-Key": "k-one"}).json()["session_id"]  # same key, other header

        listed_one = http.get("/v1/sessions", headers=ONE).json()
        listed_two = http.get("/v1/sessions", headers=TWO).json()
        assert sorted(s["session_id"] for s in listed_one["sessions"]) == sorted([a, a2])
        assert [s["session_id"] for s in listed_two["sessions"]] == [b]
        assert listed_one["max_sessions"] == 64 and listed_one["max_sessions_per_key"] == 32

        unknown = uuid.uuid4().hex
        jpeg = {"Content-Type": "image/jpeg"}
        requests = [
            ("GET", "/v1/sessions/{}", {}, None),
            ("POST", "/v1/sessions/{}/frames", jpeg, tud_jpegs[0]),
            ("POST", "/v1/sessions/{}/frames?frame_index=1", jpeg, tud_jpegs[0]),
            ("DELETE", "/v1/sessions/{}", {}, None),
        ]
        for method, path, extra, content in requests:
            theirs = http.request(method, path.format(a), headers={**TWO, **extra}, content=content)
            never = http.request(method, path.format(unknown), headers={**TWO, **extra}, content=content)
            assert theirs.status_code == never.status_code == 404, (method, path, theirs.text)
            assert _body(theirs, a) == _body(never, unknown), (method, path)
            assert theirs.json()["error"] == "session_not_found"
            assert theirs.headers["content-type"] == never.headers["content-type"]

        # nothing of the other key's attempts reached session a: still open, no frame processed
        mine = http.get(f"/v1/sessions/{a}", headers=ONE)
        assert mine.status_code == 200 and mine.json()["frames_processed"] == 0
        frame = http.post(f"/v1/sessions/{a}/frames", content=tud_jpegs[0], headers={**ONE, **jpeg})
        assert frame.status_code == 200 and frame.json()["frame_index"] == 1

        # without a key: 401 as before, whoever owns the session
        assert http.get(f"/v1/sessions/{a}").status_code == 401
        assert http.get("/v1/sessions").status_code == 401

    # the WebSocket: another key's session closes 4404 with the reason of an unknown session
    theirs_close = _ws_close(f"{live.ws_url}/v1/sessions/{a}/stream", additional_headers=TWO)
    never_close = _ws_close(f"{live.ws_url}/v1/sessions/{unknown}/stream", additional_headers=TWO)
    assert theirs_close == never_close and theirs_close[0] == 4404
    assert json.loads(theirs_close[1])["error"] == "session_not_found"
    # the owner's key offered as the browser's subprotocol is the same tenant
    protocol = WS_KEY_PREFIX + base64.urlsafe_b64encode(b"k-one").decode().rstrip("=")
    with connect(f"{live.ws_url}/v1/sessions/{a}/stream", subprotocols=[WS_SUBPROTOCOL, protocol]) as ws:  # type: ignore[list-item]
        ws.send(tud_jpegs[1])
        assert json.loads(ws.recv(timeout=60))["frame_index"] == 2
    with connect(f"{live.ws_url}/v1/sessions/{b}/stream", additional_headers=TWO) as ws:
        ws.send(tud_jpegs[0])
        assert json.loads(ws.recv(timeout=60))["frame_index"] == 1

    with httpx.Client(base_url=live.url, timeout=60) as http:
        assert http.delete(f"/v1/sessions/{a}", headers=ONE).status_code == 204
        assert http.get(f"/v1/sessions/{a}", headers=ONE).status_code == 404
        assert [s["session_id"] for s in http.get("/v1/sessions", headers=ONE).json()["sessions"]] == [a2]
        assert http.get(f"/v1/sessions/{b}", headers=TWO).json()["frames_processed"] == 1
        # the metrics carry no per-key series (neither the key nor its tenant id)
        text = http.get("/metrics", headers=ONE).text
    assert "k-one" not in text and tenant_of("k-one", ("k-one", "k-two")) not in text


def test_per_key_quota_refuses_with_429_then_has_room_after_a_delete(make_server: object) -> None:
    live: LiveServer = make_server(api_keys=KEYS, max_sessions=5, max_sessions_per_key=2)  # type: ignore[operator]
    with httpx.Client(base_url=live.url, timeout=60) as http:
        mine = [http.post("/v1/sessions", headers=ONE) for _ in range(2)]
        assert [r.status_code for r in mine] == [201, 201]
        refused = http.post("/v1/sessions", headers=ONE)
        assert refused.status_code == 429
        body = refused.json()
        assert body["error"] == "session_quota_exceeded"
        assert "GSDT_MAX_SESSIONS_PER_KEY" in body["detail"] and "quota" in body["detail"]
        assert body["received"] == 2 and "fewer than 2" in body["expected"]
        assert int(refused.headers["retry-after"]) >= 1
        # the other key is not held back by the first one's sessions
        assert [http.post("/v1/sessions", headers=TWO).status_code for _ in range(3)] == [201, 201, 429]
        assert len(http.get("/v1/sessions", headers=ONE).json()["sessions"]) == 2
        counts = metrics(live.url, ONE)
        assert counts['gsdt_errors_total{kind="session_quota_exceeded"}'] == 2
        assert counts["gsdt_live_sessions"] == 4
        # a delete gives the key its room back
        assert http.delete(f"/v1/sessions/{mine[0].json()['session_id']}", headers=ONE).status_code == 204
        assert http.post("/v1/sessions", headers=ONE).status_code == 201
        assert http.post("/v1/sessions", headers=ONE).status_code == 429
        # the global cap still holds: 4 live + 1 = 5
        listed = http.get("/v1/sessions", headers=TWO).json()
        assert listed["max_sessions"] == 5 and listed["max_sessions_per_key"] == 2


def test_without_keys_there_is_one_anonymous_tenant(server: LiveServer) -> None:
    """As before tenancy: no quota, every client sees every session (a key header, when sent, is ignored)."""
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sid = http.post("/v1/sessions", headers={"X-API-Key": "anything"}).json()["session_id"]
        assert sid in [s["session_id"] for s in http.get("/v1/sessions").json()["sessions"]]
        assert http.get(f"/v1/sessions/{sid}").status_code == 200
        assert http.get("/v1/sessions").json()["max_sessions_per_key"] is None
        assert http.delete(f"/v1/sessions/{sid}", headers={"X-API-Key": "other"}).status_code == 204


def test_tenant_ids_and_the_default_quota() -> None:
    keys = ("k-one", "k-two")
    one = tenant_of("k-one", keys)
    assert one == tenant_of("k-one", keys) != tenant_of("k-two", keys)
    assert "k-one" not in one[2:] and len(one) == 18  # an opaque id, not the key
    assert tenant_of("k-one", ()) == tenant_of(None, keys) == ANONYMOUS_TENANT
    assert key_is_valid("k-two", keys) and not key_is_valid("k-tw", keys) and not key_is_valid("", keys)
    assert not key_is_valid("k-one-longer", keys)
    assert Settings(api_keys="a,b", max_sessions=64).session_quota == 32
    assert Settings(api_keys="a,b,c", max_sessions=9).session_quota == 4
    assert Settings(api_keys="a", max_sessions=64).session_quota is None  # one client: the whole server
    assert Settings(api_keys="a", max_sessions_per_key=3).session_quota == 3
    assert Settings(max_sessions_per_key=3).session_quota is None  # no keys: one anonymous tenant
