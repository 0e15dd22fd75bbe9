"""``GET /metrics`` of a live server: the service's series, the process's, and no ``*_created`` series."""

from __future__ import annotations

import os

import httpx

from service_helpers import LiveServer, metric_values


def test_metrics_have_process_series_and_no_created_series(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
        frame = http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[0], headers={"Content-Type": "image/jpeg"})
        assert frame.status_code == 200
        response = http.get("/metrics")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    text = response.text
    values = metric_values(text)
    names = {key.split("{", 1)[0] for key in values}
    assert not [n for n in names if n.endswith("_created")], sorted(n for n in names if n.endswith("_created"))
    assert "_created " not in text and "_created{" not in text
    # the service's own counters and histograms are there (so "no _created" is not an empty exposition)
    assert values["gsdt_sessions_created_total"] >= 1
    assert values['gsdt_frames_total{transport="rest"}'] >= 1
    assert values['gsdt_stage_latency_seconds_count{stage="total"}'] >= 1
    # the process, read from /proc of the server's process (this one: the test server runs in a thread)
    assert values["process_cpu_seconds_total"] > 0
    assert values["process_resident_memory_bytes"] > 50 * 1024 * 1024  # torch and a model are loaded
    open_fds = len(os.listdir("/proc/self/fd"))
    assert 0 < values["process_open_fds"] <= open_fds + 16
    assert values["process_max_fds"] >= values["process_open_fds"]
    assert values["process_start_time_seconds"] > 1.6e9
    assert any(key.startswith("python_info{") for key in values)
    assert any(key.startswith("python_gc_collections_total{") for key in values)
    assert "# TYPE process_cpu_seconds_total counter" in text
