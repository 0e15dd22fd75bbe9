"""Per-stream tracker thresholds through the HTTP API of a live server: they reach the session's tracker, and
values out of bounds or out of order are refused with 422 and a body that says which."""

from __future__ import annotations

import httpx

from api_schemas import SessionOptions
from gsdt_core.pipeline import TRACKER_KEYS
from service.client import TrackingClient

from service_helpers import LiveServer


def _tracker_config(server: LiveServer, session_id: str) -> dict[str, float]:
    """The thresholds of the tracker the server holds for the session (the server runs in this process)."""
    runtime = server.app.state.runtime
    (session,) = [s for s in runtime.sessions.list() if s.session_id == session_id]
    cfg = session.state.tracker.config
    return {k: getattr(cfg, k) for k in TRACKER_KEYS}


def test_thresholds_reach_the_sessions_tracker(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    chosen = {"det_thresh": 0.15, "high_thresh": 0.45, "new_track_thresh": 0.55, "part_height_ratio": 0.6,
              "part_containment": 0.8, "part_similarity": 0.2}
    with httpx.Client(base_url=server.url, timeout=60) as http:
        created = http.post("/v1/sessions", json=chosen)
        assert created.status_code == 201, created.text
        sid = created.json()["session_id"]
        assert {k: created.json()["options"][k] for k in chosen} == chosen
        assert _tracker_config(server, sid) == chosen
        frame = http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[0], headers={"Content-Type": "image/jpeg"})
        assert frame.status_code == 200, frame.text
        assert all(t["score"] >= 0.55 for t in frame.json()["tracks"])  # first frame: only new tracks
        assert _tracker_config(server, sid) == chosen
        http.delete(f"/v1/sessions/{sid}")

        # unset: the model's (this test model's checkpoint has none: the paper's 0.4, one band, no suppression)
        sid = http.post("/v1/sessions", json={}).json()["session_id"]
        assert _tracker_config(server, sid) == {"det_thresh": 0.4, "high_thresh": 0.4, "new_track_thresh": 0.4,
                                                "part_height_ratio": 0.0, "part_containment": 0.9,
                                                "part_similarity": -1.0}
        http.delete(f"/v1/sessions/{sid}")
        # only det_thresh, above the model's high band: the unset ones follow it
        sid = http.post("/v1/sessions", json={"det_thresh": 0.7}).json()["session_id"]
        got = _tracker_config(server, sid)
        assert (got["det_thresh"], got["high_thresh"], got["new_track_thresh"]) == (0.7, 0.7, 0.7)
        http.delete(f"/v1/sessions/{sid}")
    # the Python client sends the same options
    with TrackingClient(server.url, timeout_s=60) as client:
        info = client.create_session(SessionOptions(det_thresh=0.2, high_thresh=0.5))
        got = _tracker_config(server, info.session_id)
        assert (got["det_thresh"], got["high_thresh"], got["new_track_thresh"]) == (0.2, 0.5, 0.5)
        client.delete_session(info.session_id)


def test_bad_thresholds_are_refused_with_a_clear_422(server: LiveServer) -> None:
    cases = {
        "body.high_thresh: Input should be less than 1": {"high_thresh": 1.0},
        "body.new_track_thresh: Input should be greater than 0": {"new_track_thresh": 0},
        "body.part_height_ratio: Input should be less than or equal to 1": {"part_height_ratio": 1.5},
        "body.part_containment: Input should be greater than 0": {"part_containment": 0},
        "body.part_similarity: Input should be greater than or equal to -1": {"part_similarity": -2},
        "body.high_thresh: Input should be a valid number": {"high_thresh": "high"},
        "body.prior_thresh: Input should be less than or equal to 1": {"prior_thresh": 1.5},
        "prior_thresh 0.3: this model has no person prior": {"prior_thresh": 0.3},
        "det_thresh (0.5) is above high_thresh (0.3): expected det_thresh <= high_thresh <= new_track_thresh":
            {"det_thresh": 0.5, "high_thresh": 0.3},
        "high_thresh (0.6) is above new_track_thresh (0.5)": {"high_thresh": 0.6, "new_track_thresh": 0.5},
        "det_thresh (0.6) is above new_track_thresh (0.5)": {"det_thresh": 0.6, "new_track_thresh": 0.5},
    }
    with httpx.Client(base_url=server.url, timeout=60) as http:
        before = len(http.get("/v1/sessions").json()["sessions"])
        for detail, body in cases.items():
            refused = http.post("/v1/sessions", json=body)
            assert refused.status_code == 422, body
            assert refused.json()["error"] == "invalid_request", refused.text
            assert detail in refused.json()["detail"], refused.json()
        assert len(http.get("/v1/sessions").json()["sessions"]) == before  # nothing was created
