"""PATCH /v1/sessions/{id}: a live session's thresholds and counters changed between frames, over HTTP against
a live server; its tracks, ids and frame count go on; a bad change is refused 422 and changes nothing."""

from __future__ import annotations

import random

import httpx
import msgpack

from api_schemas import SessionOptions, SessionUpdate
from gsdt_core.pipeline import TRACKER_KEYS
from service.client import TrackingClient

from service_helpers import LiveServer

JPEG = {"Content-Type": "image/jpeg"}


def _tracker_config(server: LiveServer, session_id: str) -> dict[str, float]:
    (session,) = [s for s in server.app.state.runtime.sessions.list() if s.session_id == session_id]
    cfg = session.state.tracker.config
    return {k: getattr(cfg, k) for k in TRACKER_KEYS}


def test_thresholds_change_from_the_next_frame_and_ids_go_on(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sid = http.post("/v1/sessions", json={"det_thresh": 0.2}).json()["session_id"]
        before = [http.post(f"/v1/sessions/{sid}/frames", content=j, headers=JPEG).json() for j in tud_jpegs[:3]]
        scores = sorted(t["score"] for t in before[-1]["tracks"])
        assert len(scores) >= 2, "too few tracks for the test"
        cut = round(scores[len(scores) // 2], 3)
        patched = http.patch(f"/v1/sessions/{sid}", json={"det_thresh": cut, "high_thresh": cut})
        assert patched.status_code == 200, patched.text
        assert (patched.json()["options"]["det_thresh"], patched.json()["frames_processed"]) == (cut, 3)
        assert _tracker_config(server, sid)["det_thresh"] == cut
        assert _tracker_config(server, sid)["new_track_thresh"] >= cut  # resolved as at creation
        after = [http.post(f"/v1/sessions/{sid}/frames", content=j, headers=JPEG).json() for j in tud_jpegs[3:]]
        assert [r["frame_index"] for r in after] == list(range(4, len(tud_jpegs) + 1))
        assert all(t["score"] > cut for r in after for t in r["tracks"])
        assert {t["track_id"] for t in before[-1]["tracks"]} & {t["track_id"] for t in after[0]["tracks"]}
        assert not any(r.get("frame_size_changed") or r.get("model_changed") for r in after)
        # null: the model's own again; msgpack as the other routes
        back = http.patch(f"/v1/sessions/{sid}", json={"det_thresh": None, "high_thresh": None},
                          headers={"Accept": "application/msgpack"})
        assert back.status_code == 200 and msgpack.unpackb(back.content)["options"]["det_thresh"] is None
        assert _tracker_config(server, sid)["det_thresh"] == 0.4  # this test model's (the paper's)
        http.delete(f"/v1/sessions/{sid}")


def test_counters_change_mid_session(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    line = {"name": "door", "kind": "line", "points": [[320, 0], [320, 480]]}
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sid = http.post("/v1/sessions", json={}).json()["session_id"]
        assert http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[0], headers=JPEG).json()["counts"] == []
        patched = http.patch(f"/v1/sessions/{sid}", json={"counters": [line]})
        assert patched.status_code == 200, patched.text
        assert patched.json()["counts"] == [{"name": "door", "kind": "line", "entered": 0, "exited": 0,
                                             "inside": None, "points": None}]
        result = http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[1], headers=JPEG).json()
        assert [c["name"] for c in result["counts"]] == ["door"] and result["frame_index"] == 2
        http.delete(f"/v1/sessions/{sid}")


def test_a_bad_change_is_refused_and_changes_nothing(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    cases = {
        "body: Value error, fps: fixed for the session's life, set when it was opened": {"fps": 10},
        "body: Value error, layer and input_size: fixed for the session's life": {"layer": 0,
                                                                                 "input_size": [512, 384]},
        "body.unknown: Extra inputs are not permitted": {"unknown": 1},
        "body.det_thresh: Input should be less than 1": {"det_thresh": 1.5},
        # against the session's own high_thresh 0.5: out of order once merged
        "do not fit together: Value error, det_thresh (0.6) is above high_thresh (0.5)": {"det_thresh": 0.6},
        "line 'a': its two points are the same": {"counters": [{"name": "a", "kind": "line",
                                                                "points": [[1, 1], [1, 1]]}]},
    }
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sid = http.post("/v1/sessions", json={"det_thresh": 0.3, "high_thresh": 0.5}).json()["session_id"]
        http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[0], headers=JPEG)
        before = http.get(f"/v1/sessions/{sid}").json()
        config = _tracker_config(server, sid)
        for detail, body in cases.items():
            refused = http.patch(f"/v1/sessions/{sid}", json=body)
            assert refused.status_code == 422, (body, refused.text)
            assert refused.json()["error"] == "invalid_request"
            assert detail in refused.json()["detail"], refused.json()
        after = http.get(f"/v1/sessions/{sid}").json()
        assert after["options"] == before["options"] and _tracker_config(server, sid) == config
        frame = http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[1], headers=JPEG)
        assert frame.status_code == 200 and frame.json()["frame_index"] == 2  # the session goes on
        missing = http.patch("/v1/sessions/nope", json={"det_thresh": 0.5})
        assert missing.status_code == 404 and missing.json()["error"] == "session_not_found"
        http.delete(f"/v1/sessions/{sid}")


def test_camera_motion_is_a_session_option_that_a_patch_turns_on_and_off(server: LiveServer,
                                                                         tud_jpegs: list[bytes]) -> None:
    def camera(sid: str) -> object:
        (session,) = [s for s in server.app.state.runtime.sessions.list() if s.session_id == sid]
        return session.state.camera

    with httpx.Client(base_url=server.url, timeout=60) as http:
        refused = http.post("/v1/sessions", json={"camera_motion": "sometimes"})
        assert refused.status_code == 422 and "camera_motion" in refused.json()["detail"], refused.text
        sid = http.post("/v1/sessions", json={"camera_motion": True}).json()["session_id"]
        assert http.get(f"/v1/sessions/{sid}").json()["options"]["camera_motion"] is True
        assert camera(sid) is not None
        frames = [http.post(f"/v1/sessions/{sid}/frames", content=j, headers=JPEG) for j in tud_jpegs[:2]]
        assert [f.status_code for f in frames] == [200, 200] and frames[1].json()["frame_index"] == 2
        off = http.patch(f"/v1/sessions/{sid}", json={"camera_motion": False})
        assert off.status_code == 200 and off.json()["options"]["camera_motion"] is False and camera(sid) is None
        on = http.patch(f"/v1/sessions/{sid}", json={"camera_motion": True})
        assert on.status_code == 200 and camera(sid) is not None
        frame = http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[2], headers=JPEG)
        assert frame.status_code == 200 and frame.json()["frame_index"] == 3
        http.delete(f"/v1/sessions/{sid}")


def test_the_client_sends_only_what_it_sets(server: LiveServer) -> None:
    with TrackingClient(server.url, timeout_s=60) as client:
        info = client.create_session(SessionOptions(det_thresh=0.2, high_thresh=0.5, iou_thresh=0.3))
        updated = client.update_session(info.session_id, SessionUpdate(high_thresh=0.6))
        assert (updated.options.det_thresh, updated.options.high_thresh, updated.options.iou_thresh) == \
            (0.2, 0.6, 0.3)  # the others as they were
        client.delete_session(info.session_id)


def _mutations(rng: random.Random, n: int) -> list[object]:
    """Bodies near a valid update: fields of the wrong type or out of bounds, counters of odd shapes."""
    values: list[object] = [None, 0, -1, 0.5, 1, 1.5, 1e308, "0.5", "", [], {}, [0.1], True, "nan", 10**20]
    points: list[object] = [[], [[0, 0]], [[0, 0], [1, 1]], [[0, 0], [1, 1], [2, 0]], [[0, 0], [0, 0]],
                            [[0, 0], [5, 5], [10, 10]], [["a", 1], [2, 3]], [[0, 0, 0], [1, 1]], "0,0,1,1",
                            [[1e7, 0], [0, 1]], [[0, 0]] * 65, None]
    fields = ["det_thresh", "high_thresh", "new_track_thresh", "part_height_ratio", "part_containment",
              "part_similarity", "embedding_thresh", "iou_thresh", "max_lost_seconds", "camera_motion", "fps",
              "layer", "unknown"]
    bodies: list[object] = []
    for _ in range(n):
        body: dict[str, object] = {f: rng.choice(values) for f in rng.sample(fields, rng.randint(0, 3))}
        if rng.random() < 0.6:
            body["counters"] = [
                {k: v for k, v in {"name": rng.choice(["a", "b", "a b", "", "x" * 70, 3]),
                                   "kind": rng.choice(["line", "zone", "circle", None]),
                                   "points": rng.choice(points), "anchor": rng.choice(["bottom", "center", "top"]),
                                   "margin": rng.choice([0, 2, -1, 5000, "2"])}.items() if rng.random() < 0.9}
                for _ in range(rng.choice([0, 1, 2, 17]))]
        bodies.append(body if rng.random() < 0.95 else rng.choice([[], "x", 3, None]))
    return bodies


def test_patch_bodies_near_valid_ones_are_answered_200_or_422_and_the_session_goes_on(
    server: LiveServer, tud_jpegs: list[bytes]
) -> None:
    rng = random.Random(7)
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sid = http.post("/v1/sessions", json={}).json()["session_id"]
        frame_index = 0
        statuses: dict[int, int] = {}
        for i, body in enumerate(_mutations(rng, 400)):
            answered = http.patch(f"/v1/sessions/{sid}", json=body)
            statuses[answered.status_code] = statuses.get(answered.status_code, 0) + 1
            assert answered.status_code in (200, 422), (body, answered.text)
            if answered.status_code == 422:
                assert answered.json()["error"] == "invalid_request" and answered.json()["detail"]
            if i % 40 == 0:  # the session still tracks, with whatever options it holds now
                frame_index += 1
                tracked = http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[frame_index % len(tud_jpegs)],
                                    headers=JPEG)
                assert tracked.status_code == 200 and tracked.json()["frame_index"] == frame_index, tracked.text
        assert statuses.get(200, 0) >= 20 and statuses.get(422, 0) >= 100, statuses
        http.delete(f"/v1/sessions/{sid}")
