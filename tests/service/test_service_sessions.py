"""Session cap (429), idle eviction, readiness and metrics on a live server."""

from __future__ import annotations

import httpx

from service.client import TrackingClient

from service_helpers import LiveServer, metrics, wait_for


def test_full_server_answers_429_with_a_clear_body(make_server: object, tud_jpegs: list[bytes]) -> None:
    live: LiveServer = make_server(max_sessions=2)  # type: ignore[operator]
    with httpx.Client(base_url=live.url) as http:
        first = http.post("/v1/sessions").json()["session_id"]
        http.post("/v1/sessions")
        # full is not unready: a balancer must keep a replica that serves its live sessions (capacity is the 429
        # below and gsdt_sessions_free)
        ready = http.get("/readyz")
        assert ready.status_code == 200
        assert ready.json() | {"reasons": []} == {
            "ready": True, "degraded": False, "model_loaded": True, "worker_running": True, "store": "none",
            "live_sessions": 2, "max_sessions": 2, "free_sessions": 0, "reasons": [],
        }
        assert metrics(live.url)["gsdt_sessions_free"] == 0
        full = http.post("/v1/sessions")
        assert full.status_code == 429
        body = full.json()
        assert body["error"] == "too_many_sessions" and "maximum of 2" in body["detail"]
        assert body["received"] == 2 and full.headers["retry-after"]
        # the sessions that exist still work, and deleting one makes room
        ok = http.post(f"/v1/sessions/{first}/frames", content=tud_jpegs[0], headers={"Content-Type": "image/jpeg"})
        assert ok.status_code == 200
        assert http.delete(f"/v1/sessions/{first}").status_code == 204
        assert http.post("/v1/sessions").status_code == 201
        assert http.get("/readyz").status_code == 200
    counts = metrics(live.url)
    assert counts['gsdt_errors_total{kind="too_many_sessions"}'] == 1
    assert counts["gsdt_live_sessions"] == 2 and counts["gsdt_sessions_created_total"] == 3


def test_idle_sessions_are_evicted(make_server: object, tud_jpegs: list[bytes]) -> None:
    live: LiveServer = make_server(session_ttl_s=1.0, sweep_interval_s=0.1)  # type: ignore[operator]
    with TrackingClient(live.url) as client:
        session = client.create_session()
        result = client.track(session.session_id, tud_jpegs[0])
        assert result.frame_index == 1
        assert session.idle_ttl_s == 1.0
        wait_for(lambda: metrics(live.url)["gsdt_live_sessions"] == 0, "the idle session to be evicted")
    with httpx.Client(base_url=live.url) as http:
        gone = http.get(f"/v1/sessions/{session.session_id}")
        assert gone.status_code == 404 and "evicted" in gone.json()["detail"]
        frame = http.post(
            f"/v1/sessions/{session.session_id}/frames", content=tud_jpegs[1], headers={"Content-Type": "image/jpeg"}
        )
        assert frame.status_code == 404
    counts = metrics(live.url)
    assert counts["gsdt_sessions_evicted_total"] == 1 and counts["gsdt_live_tracks"] == 0


def test_metrics_count_frames_batches_stages_and_tracks(make_server: object, tud_jpegs: list[bytes]) -> None:
    live: LiveServer = make_server()  # type: ignore[operator]
    with TrackingClient(live.url) as client:
        sid = client.create_session().session_id
        results = [client.track(sid, jpeg, frame_index=i) for i, jpeg in enumerate(tud_jpegs[:3], start=1)]
        client.track(sid, tud_jpegs[2], frame_index=3)  # replay: not a new frame
        live_tracks = client.get_session(sid).live_tracks
    counts = metrics(live.url)
    assert counts['gsdt_frames_total{transport="rest"}'] == 3
    assert counts['gsdt_frames_total{transport="ws"}'] == 0
    assert counts["gsdt_frames_replayed_total"] == 1
    assert counts["gsdt_batches_total"] == 3 and counts["gsdt_batch_size_count"] == 3
    assert counts['gsdt_batch_size_bucket{le="1.0"}'] == 3
    for stage in ("image_decode", "queue", "backbone", "association", "engine", "total"):
        assert counts[f'gsdt_stage_latency_seconds_count{{stage="{stage}"}}'] == 3, stage
        assert counts[f'gsdt_stage_latency_seconds_sum{{stage="{stage}"}}'] > 0, stage
    assert counts["gsdt_live_sessions"] == 1
    assert counts["gsdt_live_tracks"] == live_tracks >= len(results[-1].tracks) > 0
    assert counts["gsdt_queue_depth"] == 0 and counts["gsdt_ws_queue_depth"] == 0
    assert counts['gsdt_errors_total{kind="invalid_image"}'] == 0
