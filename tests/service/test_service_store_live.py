"""Two live servers (two replicas, each with its own engine of the same weights) on one real redis-server: a session
moves between them by its snapshot, a stale copy is noticed before a frame, and a store that does not answer gives
clear errors (REST 503, WebSocket 1013) without losing what a replica holds."""

from __future__ import annotations

import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect as ws_connect

from gsdt_core.pipeline import Engine
from service.settings import Settings

from cluster_helpers import RedisServer
from service_helpers import (
    LiveServer,
    assert_same_tracks,
    detecting_engine,
    metric_values,
    run_in_process,
)

JPEG = {"Content-Type": "image/jpeg"}


@pytest.fixture
def redis_server() -> Iterator[RedisServer]:
    with RedisServer() as server:
        yield server


def test_a_session_moves_between_replicas_with_its_ids(
    redis_server: RedisServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    settings = Settings(redis_url=redis_server.url, redis_retry_s=0.2)
    expected = run_in_process(engine, tud_images[:8])
    with LiveServer(settings, engine) as a, LiveServer(settings, detecting_engine()) as b:
        with httpx.Client(timeout=60) as http:
            session_id = http.post(f"{a.url}/v1/sessions").json()["session_id"]
            assert http.get(f"{a.url}/v1/sessions").json()["sessions"] == []  # in Redis, held by nobody yet
            order = [b, b, b, a, a, b, a, b]  # every move loads the other replica's latest snapshot
            got = []
            for index, server in enumerate(order, start=1):
                response = http.post(f"{server.url}/v1/sessions/{session_id}/frames",
                                     params={"frame_index": index}, content=tud_jpegs[index - 1], headers=JPEG)
                assert response.status_code == 200, response.text
                body = response.json()
                assert body["frame_index"] == index and "store" in body["timings_ms"]
                assert body["model_changed"] is None  # the same weights on both replicas
                got.append(body)
            for result, reference in zip(got, expected, strict=True):
                assert_same_tracks(
                    [type("T", (), t | {"box": tuple(t["box"])})() for t in result["tracks"]],
                    reference.tracks,
                )
            # a repeat of the last index on the other replica: the cached result, from the snapshot
            again = http.post(f"{a.url}/v1/sessions/{session_id}/frames", params={"frame_index": 8},
                              content=tud_jpegs[7], headers=JPEG)
            assert again.status_code == 200 and again.json()["replayed"] is True
            info = http.get(f"{b.url}/v1/sessions/{session_id}").json()
            assert info["frames_processed"] == 8 and info["last_frame_index"] == 8
            loads = metric_values(http.get(f"{a.url}/metrics").text)["gsdt_store_loads_total"]
            assert loads >= 2
            assert metric_values(http.get(f"{b.url}/metrics").text)["gsdt_store_snapshot_bytes"] > 1000
            # DELETE on one replica: the other does not bring it back
            assert http.delete(f"{a.url}/v1/sessions/{session_id}").status_code == 204
            gone = http.post(f"{b.url}/v1/sessions/{session_id}/frames", content=tud_jpegs[0], headers=JPEG)
            assert gone.status_code == 404 and gone.json()["error"] == "session_not_found"


def retrained(engine: Engine) -> Engine:
    """``engine``'s network with its identity heads changed: another model (another fingerprint) that finds the
    same people, as a replica of a newer checkpoint in a rolling upgrade would."""
    other = detecting_engine()
    other.model.load_state_dict(engine.model.state_dict())
    with torch.no_grad():
        for heads in other.model.heads:
            heads.id[2].weight.mul_(-1.0)
    other.refresh()
    assert other.model_fingerprint != engine.model_fingerprint
    return other


def test_a_session_moving_to_a_replica_of_other_weights_starts_its_tracks_again(
    redis_server: RedisServer, engine: Engine, tud_jpegs: list[bytes]
) -> None:
    settings = Settings(redis_url=redis_server.url, redis_retry_s=0.2)
    newer = retrained(engine)
    with LiveServer(settings, engine) as old, LiveServer(settings, newer) as new, \
            httpx.Client(timeout=60) as http:
        session_id = http.post(f"{old.url}/v1/sessions").json()["session_id"]

        def send(server: LiveServer, index: int) -> dict:
            response = http.post(f"{server.url}/v1/sessions/{session_id}/frames", params={"frame_index": index},
                                 content=tud_jpegs[index - 1], headers=JPEG)
            assert response.status_code == 200, response.text
            return response.json()

        before = [send(old, i) for i in range(1, 5)]
        ids_before = {t["track_id"] for body in before for t in body["tracks"]}
        assert ids_before and all(body["model_changed"] is None for body in before)
        moved = send(new, 5)
        assert moved["model_changed"] == {"previous": engine.model_fingerprint, "current": newer.model_fingerprint,
                                          "tracks_reset": True}
        assert moved["frame_index"] == 5 and not {t["track_id"] for t in moved["tracks"]} & ids_before
        after = [send(new, i) for i in (6, 7)]
        assert all(body["model_changed"] is None for body in after)  # the new model's tracks from here on
        ids_after = {t["track_id"] for body in after for t in body["tracks"]}
        assert ids_after and min(ids_after) > max(ids_before)  # no id is reused
        info = http.get(f"{new.url}/v1/sessions/{session_id}").json()
        assert info["frames_processed"] == 7 and info["last_frame_index"] == 7
        assert info["model"] == newer.model_fingerprint  # its tracks are the new weights' now
        back = send(old, 8)  # and back again (a rollback): reset once more, ids still going on
        assert back["model_changed"] == {"previous": newer.model_fingerprint, "current": engine.model_fingerprint,
                                         "tracks_reset": True}
        assert not {t["track_id"] for t in back["tracks"]} & (ids_before | ids_after)
        assert http.get(f"{new.url}/v1/model").json()["fingerprint"] == newer.model_fingerprint
        for server, weights in ((old, engine), (new, newer)):
            text = http.get(f"{server.url}/metrics").text
            assert f'gsdt_model_info{{config="service-test",fingerprint="{weights.model_fingerprint}"' in text
            assert metric_values(text)["gsdt_sessions_model_changed_total"] == 1  # one move in, each


def test_store_down_gives_clear_errors_and_keeps_what_is_held(
    redis_server: RedisServer, engine: Engine, tud_jpegs: list[bytes]
) -> None:
    settings = Settings(redis_url=redis_server.url, redis_retry_s=0.2)
    with LiveServer(settings, engine) as live, httpx.Client(base_url=live.url, timeout=60) as http:
        session_id = http.post("/v1/sessions").json()["session_id"]
        assert http.post(f"/v1/sessions/{session_id}/frames", content=tud_jpegs[0], headers=JPEG).status_code == 200
        redis_server.kill()
        held = http.post(f"/v1/sessions/{session_id}/frames", content=tud_jpegs[1], headers=JPEG)
        assert held.status_code == 200 and held.json()["frame_index"] == 2
        unknown = "f" * 32
        response = http.get(f"/v1/sessions/{unknown}")
        assert response.status_code == 503 and response.headers["retry-after"] == "1"
        body = response.json()
        assert body["error"] == "store_unavailable" and body["received"] == "store down"
        with ws_connect(f"{live.ws_url}/v1/sessions/{unknown}/stream") as ws, pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1013
        assert "store_unavailable" in closed.value.rcvd.reason
        # a new session is still created (kept here until the store is back)
        assert http.post("/v1/sessions").status_code == 201
        ready = http.get("/readyz")
        assert ready.status_code == 200 and ready.json()["degraded"] is True
        counts = metric_values(http.get("/metrics").text)
        assert counts["gsdt_store_up"] == 0


def test_redis_url_is_checked() -> None:
    with pytest.raises(ValueError, match="expected redis://"):
        Settings(redis_url="http://127.0.0.1:6379")
    assert Settings(redis_url="").redis_url is None


def test_a_replica_starts_and_serves_while_redis_is_not_there_yet(
    engine: Engine, tud_jpegs: list[bytes]
) -> None:
    redis_server = RedisServer()  # its port, nothing listening yet
    settings = Settings(redis_url=redis_server.url, redis_retry_s=0.2)
    with LiveServer(settings, engine) as live, httpx.Client(base_url=live.url, timeout=60) as http:
        ready = http.get("/readyz").json()
        assert ready["ready"] is True and ready["degraded"] is True and ready["store"] == "down"
        session_id = http.post("/v1/sessions").json()["session_id"]  # kept here meanwhile
        for index in (1, 2):
            response = http.post(f"/v1/sessions/{session_id}/frames", params={"frame_index": index},
                                 content=tud_jpegs[index - 1], headers=JPEG)
            assert response.status_code == 200 and "store" not in response.json()["timings_ms"]
        with redis_server:  # Redis comes up: the watcher sees it and writes the session that waited
            deadline = 100
            while http.get("/readyz").json()["degraded"] and deadline:
                deadline -= 1
                time.sleep(0.1)
            assert deadline, "the replica did not see Redis come up"
            for _ in range(50):
                if redis_server.client().exists(f"gsdt:session:{session_id}"):
                    break
                time.sleep(0.1)
            assert redis_server.client().hget(f"gsdt:session:{session_id}", "version") == b"1"
            third = http.post(f"/v1/sessions/{session_id}/frames", params={"frame_index": 3}, content=tud_jpegs[2],
                              headers=JPEG)
            assert third.status_code == 200 and "store" in third.json()["timings_ms"]
