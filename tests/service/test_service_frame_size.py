"""Frame sizes on a live server: too small is refused (REST 422, WebSocket error message), a size change mid-stream
is reported and resets the tracks."""

from __future__ import annotations

import json

import cv2
import httpx
import numpy as np
from websockets.sync.client import connect

from api_schemas import FrameResponse, StreamError, pack
from gsdt_core.pipeline import Engine, StreamOptions
from service.client import parse_stream_message

from service_helpers import LiveServer, assert_same_run, run_in_process

JPEG = {"Content-Type": "image/jpeg"}


def _png(width: int, height: int) -> bytes:
    return cv2.imencode(".png", np.full((height, width, 3), 128, dtype=np.uint8))[1].tobytes()


def _jpeg(image: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def test_rest_refuses_frames_below_the_minimum_side_and_keeps_the_session(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    side = server.settings.min_image_side
    assert side == 32  # the default (GSDT_MIN_IMAGE_SIDE)
    expected = run_in_process(engine, tud_images[:3], StreamOptions(fps=25))
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sid = http.post("/v1/sessions", json={"fps": 25}).json()["session_id"]
        first = http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[0], headers=JPEG)
        assert first.status_code == 200
        small = [
            ("1x1 PNG", _png(1, 1), "image/png", "1x1"),
            ("31x480 PNG", _png(31, 480), "image/png", "31x480"),
            ("640x31 JPEG", _jpeg(tud_images[1][:31]), "image/jpeg", "640x31"),
            ("1x1 raw array", pack({"array": b"\x00\x00\x00", "shape": [1, 1, 3]}), "application/msgpack", "1x1"),
            ("8x8 JPEG in an envelope", pack({"image": _jpeg(tud_images[1][:8, :8])}), "application/msgpack", "8x8"),
        ]
        for case, body, ctype, size in small:
            refused = http.post(f"/v1/sessions/{sid}/frames", content=body, headers={"Content-Type": ctype})
            assert refused.status_code == 422, (case, refused.text)
            error = refused.json()
            assert error["error"] == "image_too_small", case
            assert error["expected"] == f"width and height at least {side} pixels", case
            assert error["received"] == size, case
            assert size in error["detail"] and f"{side}x{side}" in error["detail"], case
        info = http.get(f"/v1/sessions/{sid}").json()
        assert info["frames_processed"] == 1 and info["last_frame_index"] == 1  # nothing of it recorded
        exact = http.post(f"/v1/sessions/{sid}/frames", content=_png(side, side), headers={"Content-Type": "image/png"})
        assert exact.status_code == 200  # the minimum itself is accepted
        http.delete(f"/v1/sessions/{sid}")
        # the refusals leave the tracker as it was: the same tracks as a run without them
        sid = http.post("/v1/sessions", json={"fps": 25}).json()["session_id"]
        results = []
        for jpeg in tud_jpegs[:3]:
            assert http.post(f"/v1/sessions/{sid}/frames", content=_png(1, 1),
                             headers={"Content-Type": "image/png"}).status_code == 422
            results.append(FrameResponse.model_validate_json(
                http.post(f"/v1/sessions/{sid}/frames", content=jpeg, headers=JPEG).content
            ))
    assert [r.frame_index for r in results] == [1, 2, 3]
    assert_same_run(results, expected)


def test_ws_reports_a_too_small_frame_and_goes_on(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
    with connect(f"{server.ws_url}/v1/sessions/{sid}/stream") as ws:
        ws.send(_png(1, 1))
        error = parse_stream_message(ws.recv(timeout=60))
        ws.send(tud_jpegs[0])
        result = parse_stream_message(ws.recv(timeout=60))
    assert isinstance(error, StreamError) and error.error.value == "image_too_small"
    assert error.received == "1x1" and error.expected == "width and height at least 32 pixels"
    assert isinstance(result, FrameResponse) and result.frame_index == 1 and result.frame_size_changed is None


def test_a_size_change_is_reported_and_resets_the_tracks(
    make_server: object, tud_images: list[np.ndarray]
) -> None:
    live: LiveServer = make_server(min_image_side=16)  # type: ignore[operator]
    assert live.settings.min_image_side == 16
    full = [_jpeg(image) for image in tud_images[:4]]
    half = [_jpeg(cv2.resize(image, (320, 240), interpolation=cv2.INTER_AREA)) for image in tud_images[4:8]]
    with httpx.Client(base_url=live.url, timeout=60) as http:
        sid = http.post("/v1/sessions", json={"fps": 25}).json()["session_id"]
        results = [
            FrameResponse.model_validate_json(
                http.post(f"/v1/sessions/{sid}/frames", content=jpeg, headers=JPEG).content
            )
            for jpeg in full + half + full[:1]
        ]
        info = http.get(f"/v1/sessions/{sid}").json()
    before, after, back = results[:4], results[4:8], results[8]
    assert [r.frame_index for r in results] == list(range(1, 10))  # the frame index goes on
    assert all(r.frame_size_changed is None for r in before[1:] + after[1:])
    assert before[0].frame_size_changed is None  # the first frame has nothing to differ from
    change = after[0].frame_size_changed
    assert change is not None and change.previous == (640, 480) and change.current == (320, 240)
    assert change.tracks_reset
    assert back.frame_size_changed is not None and back.frame_size_changed.previous == (320, 240)
    assert back.frame_size_changed.current == (640, 480)
    old_ids = {t.track_id for r in before for t in r.tracks}
    new_ids = {t.track_id for r in after for t in r.tracks}
    assert old_ids and new_ids, "the test would be void without tracks on both sides"
    assert min(new_ids) > max(old_ids)  # the tracks were reset, and ids are never reused
    assert all(t.box[2] <= 320 + 1 and t.box[3] <= 240 + 1 for r in after for t in r.tracks)
    assert info["frames_processed"] == 9
    wire = json.loads(after[0].model_dump_json())["frame_size_changed"]
    assert wire == {"previous": [640, 480], "current": [320, 240], "tracks_reset": True}
