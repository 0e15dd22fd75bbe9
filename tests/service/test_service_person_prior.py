"""The person prior through the HTTP API of a live server running the bundled model (which carries one): a
session's threshold reaches its stream, drops the detections the prior does not support, and goes back to the
model's when set to null."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import httpx
import pytest

from gsdt_core.pipeline import Engine

from service_helpers import LiveServer


@pytest.fixture(scope="module")
def bundled() -> Engine:
    return Engine.load(None, precision="fp32", input_size=(512, 384))


@pytest.fixture
def server(make_server: Callable[..., LiveServer], bundled: Engine) -> Iterator[LiveServer]:
    yield make_server(bundled)


def test_a_sessions_prior_threshold_reaches_its_stream_and_drops_boxes(
    server: LiveServer, bundled: Engine, tud_jpegs: list[bytes]
) -> None:
    with httpx.Client(base_url=server.url, timeout=60) as http:
        model = http.get("/v1/model").json()
        assert model["tracker_defaults"]["prior_thresh"] == bundled.prior_default > 0
        default = http.post("/v1/sessions", json={}).json()
        assert default["options"]["prior_thresh"] is None  # as given; the stream runs the model's
        off = http.post("/v1/sessions", json={"prior_thresh": 0.0}).json()["session_id"]
        strict = http.post("/v1/sessions", json={"prior_thresh": 1.0}).json()["session_id"]
        runtime = server.app.state.runtime
        states = {s.session_id: s.state for s in runtime.sessions.list()}
        assert states[default["session_id"]].options.prior_thresh == bundled.prior_default
        assert states[off].options.prior_thresh == 0.0 and states[strict].options.prior_thresh == 1.0
        counts = {off: 0, strict: 0}
        for jpeg in tud_jpegs:
            for sid in counts:
                frame = http.post(f"/v1/sessions/{sid}/frames", content=jpeg, headers={"Content-Type": "image/jpeg"})
                assert frame.status_code == 200, frame.text
                counts[sid] += len(frame.json()["tracks"])
        assert 0 <= counts[strict] < counts[off]
        # null: the model's own again, from the next frame on
        patched = http.patch(f"/v1/sessions/{strict}", json={"prior_thresh": None})
        assert patched.status_code == 200, patched.text
        states = {s.session_id: s.state for s in runtime.sessions.list()}
        assert states[strict].options.prior_thresh == bundled.prior_default
