"""Counting lines and zones of a session (SessionOptions.counters) through a live server running the bundled
model on the bundled clip (39 frames of people walking): each frame's result carries the counters' totals and the
tracks counted in it, as the engine counts in process, over REST (JSON and msgpack) and the WebSocket;
GET /v1/sessions/{id} gives the totals; bad counters are refused 422 saying which, and nothing is created."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from api_schemas import FrameResponse, SessionInfo, SessionOptions, StreamEnd
from gsdt_core.pipeline import Engine, FrameResult, StreamOptions
from gsdt_core.python_api import load_engine
from gsdt_core.training.subsequence import make_camera_view
from service.client import parse_stream_message
from service.counts import counter_specs
from service.settings import Settings

from service_helpers import LiveServer, assert_same_run, decode_images, run_in_process

CLIP = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1"


@pytest.fixture(scope="module")
def bundled() -> Engine:
    return load_engine(input_size="512x384")  # the bundled model; a fixed size: the same forward for every run


@pytest.fixture(scope="module")
def clip_jpegs() -> list[bytes]:
    return [p.read_bytes() for p in sorted(CLIP.glob("*.jpg"))]


@pytest.fixture(scope="module")
def clip_images(clip_jpegs: list[bytes]) -> list[np.ndarray]:
    return decode_images(clip_jpegs)


@pytest.fixture(scope="module")
def counting_server(bundled: Engine) -> Iterator[LiveServer]:
    with LiveServer(Settings(), bundled) as live:
        yield live


def _counters(engine: Engine, images: list[np.ndarray]) -> list[dict]:
    """Lines at the octiles of the tracks' feet x in a plain in-process run, and a zone over the right of the
    frame from halfway along the track that walks farthest to the left: where the model's tracks go is its own,
    so the counters are put where they cross (and that track leaves the zone)."""
    path: dict[int, list[float]] = {}  # each track's feet x, frame by frame
    for r in run_in_process(engine, images, StreamOptions(fps=25)):
        for t in r.tracks:
            path.setdefault(t.track_id, []).append((t.box[0] + t.box[2]) / 2)
    xs = sorted(x for p in path.values() for x in p)
    lines = [{"name": f"x{q}", "kind": "line", "points": [[xs[len(xs) * q // 8], -10], [xs[len(xs) * q // 8], 600]],
              "margin": 0.5} for q in range(1, 8)]
    first, last = min(((p[0], p[-1]) for p in path.values()), key=lambda ends: ends[1] - ends[0])
    x = (first + last) / 2
    zone = {"name": "right", "kind": "zone", "points": [[x, -10], [700, -10], [700, 600], [x, 600]],
            "anchor": "center"}
    return [*lines, zone]


def _expected(engine: Engine, images: list[np.ndarray], counters: list[dict]) -> list[FrameResult]:
    specs = counter_specs(SessionOptions.model_validate({"counters": counters}).counters)  # as the server does
    expected = run_in_process(engine, images, StreamOptions(fps=25, counters=specs))
    assert sum(len(r.crossings) for r in expected) >= 3, "the run counted nothing: the test would be void"
    assert any(c.dwell_s is not None for r in expected for c in r.crossings), "no zone exit: its dwell untested"
    return expected


def _same_counts(got: list[FrameResponse], expected: list[FrameResult]) -> None:
    assert_same_run(got, expected)
    for g, e in zip(got, expected, strict=True):
        assert [(c.counter, c.track_id, c.event.value, c.dwell_s) for c in g.count_events] == \
            [(c.counter, c.track_id, c.event.value, c.dwell_s) for c in e.crossings]
        assert [(c.name, c.kind.value, c.entered, c.exited, c.inside) for c in g.counts] == \
            [(c.name, c.kind.value, c.entered, c.exited, c.inside) for c in e.counts]


@pytest.mark.parametrize("fmt", ["json", "msgpack"])
def test_rest_results_carry_the_counts(counting_server: LiveServer, bundled: Engine, clip_jpegs: list[bytes],
                                       clip_images: list[np.ndarray], fmt: str) -> None:
    server = counting_server
    counters = _counters(bundled, clip_images)
    expected = _expected(bundled, clip_images, counters)
    accept = {"Accept": "application/msgpack"} if fmt == "msgpack" else {}
    with httpx.Client(base_url=server.url, timeout=60) as http:
        created = http.post("/v1/sessions", json={"fps": 25, "counters": counters})
        assert created.status_code == 201, created.text
        sid = created.json()["session_id"]
        assert [c["name"] for c in created.json()["options"]["counters"]] == [c["name"] for c in counters]
        assert created.json()["counts"] == [{"name": c["name"], "kind": c["kind"], "entered": 0, "exited": 0,
                                             "inside": 0 if c["kind"] == "zone" else None, "points": None}
                                            for c in counters]
        got = []
        for jpeg in clip_jpegs:
            r = http.post(f"/v1/sessions/{sid}/frames", content=jpeg,
                          headers={"Content-Type": "image/jpeg", **accept})
            assert r.status_code == 200, r.text
            body = msgpack.unpackb(r.content) if fmt == "msgpack" else r.json()
            got.append(FrameResponse.model_validate(body))
        _same_counts(got, expected)
        info = SessionInfo.model_validate(http.get(f"/v1/sessions/{sid}").json())
        assert info.counts == got[-1].counts
        http.delete(f"/v1/sessions/{sid}")


def test_websocket_results_carry_the_counts(counting_server: LiveServer, bundled: Engine, clip_jpegs: list[bytes],
                                            clip_images: list[np.ndarray]) -> None:
    server = counting_server
    counters = _counters(bundled, clip_images)
    expected = _expected(bundled, clip_images, counters)
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sid = http.post("/v1/sessions", json={"fps": 25, "counters": counters}).json()["session_id"]
    got: list[FrameResponse] = []
    with connect(f"{server.ws_url}/v1/sessions/{sid}/stream?on_full=wait") as ws:
        for jpeg in clip_jpegs:
            ws.send(jpeg)
        ws.send(json.dumps({"type": "end"}))
        while not isinstance(message := parse_stream_message(ws.recv(timeout=60)), StreamEnd):
            got.append(message)  # type: ignore[arg-type]
    _same_counts(got, expected)


def test_on_a_moving_camera_results_say_where_the_lines_now_stand(counting_server: LiveServer, bundled: Engine,
                                                                   tmp_path: Path) -> None:
    """A session with ``camera_motion`` on a view panning over the clip: its counts and the lines' places in each
    frame (``points``, moving with the street) are the engine's in process, over REST."""
    view = make_camera_view(CLIP.parent, 1, 16, tmp_path, "pan")
    jpegs = [p.read_bytes() for p in sorted((view / "img1").glob("*.jpg"))]
    counters = [{"name": f"x{x}", "kind": "line", "points": [[x, -10], [x, 400]]} for x in (180, 240, 300)]
    specs = counter_specs(SessionOptions.model_validate({"counters": counters}).counters)
    expected = run_in_process(bundled, decode_images(jpegs), StreamOptions(fps=25, camera_motion=True, counters=specs))
    with httpx.Client(base_url=counting_server.url, timeout=60) as http:
        sid = http.post("/v1/sessions", json={"fps": 25, "camera_motion": True, "counters": counters}).json()[
            "session_id"]
        got = [FrameResponse.model_validate(http.post(f"/v1/sessions/{sid}/frames", content=j,
                                                      headers={"Content-Type": "image/jpeg"}).json()) for j in jpegs]
        http.delete(f"/v1/sessions/{sid}")
    assert_same_run(got, expected)
    assert [[c.model_dump(mode="json") for c in g.counts] for g in got] == \
        [[c.to_dict() for c in e.counts] for e in expected]
    assert all(c.points is not None for c in got[-1].counts)  # the pan moved them


BAD = {
    "a line of 3 points": ({"name": "a", "kind": "line", "points": [[0, 0], [1, 1], [2, 0]]},
                           "line 'a': expected 2 points"),
    "a line of one point twice": ({"name": "a", "kind": "line", "points": [[5, 5], [5, 5]]},
                                  "its two points are the same"),
    "a zone of no area": ({"name": "z", "kind": "zone", "points": [[0, 0], [1, 1], [2, 2]]}, "enclose no area"),
    "a zone of 2 points": ({"name": "z", "kind": "zone", "points": [[0, 0], [1, 1]]},
                           "expected 3 to 64 points, got 2"),
    "a point of 3 numbers": ({"name": "a", "kind": "line", "points": [[0, 0, 0], [1, 1]]},
                             "body.counters.0.points.0"),
    "one point": ({"name": "a", "kind": "line", "points": [[0, 0]]}, "body.counters.0.points: List should have"),
    "an unknown kind": ({"name": "a", "kind": "circle", "points": [[0, 0], [1, 1]]}, "body.counters.0.kind"),
    "a name with a space": ({"name": "front door", "kind": "line", "points": [[0, 0], [1, 1]]},
                            "body.counters.0.name: String should match pattern"),
    "an unknown field": ({"name": "a", "kind": "line", "points": [[0, 0], [1, 1]], "colour": "red"},
                         "body.counters.0.colour: Extra inputs are not permitted"),
    "a negative margin": ({"name": "a", "kind": "line", "points": [[0, 0], [1, 1]], "margin": -1},
                          "body.counters.0.margin"),
    "a far point": ({"name": "a", "kind": "line", "points": [[0, 0], [1e7, 1]]},
                    "expected finite numbers within +-100000 pixels"),
}


def test_bad_counters_are_refused_with_a_clear_422(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url, timeout=60) as http:
        before = len(http.get("/v1/sessions").json()["sessions"])
        for what, (counter, detail) in BAD.items():
            refused = http.post("/v1/sessions", json={"counters": [counter]})
            assert refused.status_code == 422, what
            assert refused.json()["error"] == "invalid_request", refused.text
            assert detail in refused.json()["detail"], (what, refused.json())
        line = {"kind": "line", "points": [[0, 0], [1, 1]]}
        twice = http.post("/v1/sessions", json={"counters": [{"name": "d", **line}, {"name": "d", **line}]})
        assert twice.status_code == 422 and "unique in a session: ['d']" in twice.json()["detail"], twice.text
        many = http.post("/v1/sessions", json={"counters": [{"name": f"l{i}", **line} for i in range(17)]})
        assert many.status_code == 422 and "at most 16" in many.json()["detail"], many.text
        assert len(http.get("/v1/sessions").json()["sessions"]) == before  # nothing was created
