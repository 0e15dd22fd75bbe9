"""A stream's own network input size (``SessionOptions.input_size``) through a live server: the session tracks
exactly as an engine built at that size, over REST and WebSocket, with and without the decode thread's resize,
beside sessions at the server's size; sizes the network cannot take are refused with 422 saying what fits."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from gsdt_core.pipeline import Engine, StreamOptions

from service_helpers import LiveServer, detecting_engine

SMALL = (160, 128)  # the test engine's own input is larger (its config); both multiples of 32


def _expected(engine: Engine, images: list[np.ndarray], size: tuple[int, int] | str | None) -> list[list]:
    state = engine.new_stream(StreamOptions(fps=30.0, input_size=size))
    return [[(t.track_id, [round(v, 2) for v in t.box]) for t in engine.step(state, im).tracks] for im in images]


def _got(frames: list[dict]) -> list[list]:
    return [[(t["track_id"], [round(v, 2) for v in t["box"]]) for t in f["tracks"]] for f in frames]


def _rest(http: httpx.Client, sid: str, jpegs: list[bytes]) -> list[dict]:
    out = []
    for data in jpegs:
        r = http.post(f"/v1/sessions/{sid}/frames", content=data, headers={"Content-Type": "image/jpeg"})
        assert r.status_code == 200, r.text
        out.append(r.json())
    return out


@pytest.mark.parametrize("resize_in_decoder", [False, True], ids=["resize-in-step", "resize-in-decoder"])
def test_a_session_tracks_at_its_own_input_size(make_server, engine: Engine, tud_jpegs: list[bytes],
                                                tud_images: list[np.ndarray], resize_in_decoder: bool) -> None:
    live: LiveServer = make_server(resize_in_decoder=resize_in_decoder)
    own = (engine.config.input_width, engine.config.input_height)
    assert own != SMALL
    jpegs, images = tud_jpegs[:5], tud_images[:5]
    with httpx.Client(base_url=live.url, timeout=60) as http:
        small = http.post("/v1/sessions", json={"input_size": list(SMALL)})
        assert small.status_code == 201, small.text
        assert small.json()["options"]["input_size"] == list(SMALL)
        default = http.post("/v1/sessions", json={}).json()
        assert default["options"]["input_size"] is None
        got_small, got_default = [], []
        for data in jpegs:  # interleaved: the worker may batch the two sizes together
            got_small += _rest(http, small.json()["session_id"], [data])
            got_default += _rest(http, default["session_id"], [data])
        assert _got(got_small) == _expected(engine, images, SMALL)
        assert _got(got_default) == _expected(engine, images, None)
        assert _got(got_small) != _got(got_default)  # the size changes what the network sees

        ws_sid = http.post("/v1/sessions", json={"input_size": list(SMALL)}).json()["session_id"]
        ws_url = live.url.replace("http://", "ws://") + f"/v1/sessions/{ws_sid}/stream"
        with connect(ws_url) as ws:
            frames = []
            for data in jpegs:
                ws.send(data)
                frames.append(json.loads(ws.recv()))
        assert _got(frames) == _expected(engine, images, SMALL)


def test_sizes_the_network_cannot_take_are_refused_with_a_clear_422(server: LiveServer) -> None:
    cases = {
        "expected [width, height], each a multiple of 32 in 64..1920": [500, 384],
        "each a multiple of 32 in 64..1920": [2048, 1536],
        "body.input_size": [640],
        "body.input_size.tuple[int, int].0": ["wide", 480],
        "body.input_size.literal['auto']: Input should be 'auto'": "big",
    }
    with httpx.Client(base_url=server.url, timeout=60) as http:
        before = len(http.get("/v1/sessions").json()["sessions"])
        for detail, size in cases.items():
            refused = http.post("/v1/sessions", json={"input_size": size})
            assert refused.status_code == 422, size
            assert refused.json()["error"] == "invalid_request", refused.text
            assert detail in refused.json()["detail"], refused.json()
        assert len(http.get("/v1/sessions").json()["sessions"]) == before


@pytest.mark.parametrize("resize_in_decoder", [False, True], ids=["resize-in-step", "resize-in-decoder"])
def test_an_auto_session_tracks_as_an_auto_stream_of_the_engine(make_server, tud_jpegs: list[bytes],
                                                                tud_images: list[np.ndarray],
                                                                resize_in_decoder: bool) -> None:
    # the decode thread resizes for the size the stream has when the frame arrives; a frame resized for a size
    # the stream has just left is prepared again from the frame itself, so the rows are the engine's. A model
    # "trained on" people of 10-30 px makes the test model's ~56 px boxes too tall: its streams move to 128x96.
    engine = detecting_engine()
    engine.model.config = engine.model.config.replace(extras={**engine.config.extras, "person_height": [10, 30]})
    straight = engine.new_stream(StreamOptions(fps=30.0, input_size="auto"))
    for im in tud_images:
        engine.step(straight, im)
    assert straight.input_size == (128, 96)
    live: LiveServer = make_server(engine_override=engine, resize_in_decoder=resize_in_decoder)
    with httpx.Client(base_url=live.url, timeout=60) as http:
        created = http.post("/v1/sessions", json={"input_size": "auto"})
        assert created.status_code == 201, created.text
        assert created.json()["options"]["input_size"] == "auto"
        assert created.json()["input_size"] == list(engine.config.input_size)  # where it starts
        got = _rest(http, created.json()["session_id"], tud_jpegs)
        assert http.get(f"/v1/sessions/{created.json()['session_id']}").json()["input_size"] == [128, 96]
    assert _got(got) == _expected(engine, tud_images, "auto")
    # the sizer's probe (the frame again at the smallest size) runs while the size is undecided, not after
    assert got[0]["timings_ms"]["size_probe"] > 0 and "size_probe" not in got[-1]["timings_ms"]
