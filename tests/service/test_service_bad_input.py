"""Bad input over REST: each gets a clear 4xx, the server keeps serving, the session's state is unchanged."""

from __future__ import annotations

import socket

import cv2
import httpx
import numpy as np
import pytest

from api_schemas import FrameResponse, pack
from gsdt_core.pipeline import Engine

from service_helpers import LARGE_JPEG, LiveServer, assert_same_run, metrics, run_in_process, wait_for

MAX_BYTES = 300_000
MAX_PIXELS = 640 * 480
MSGPACK = "application/msgpack"


@pytest.fixture(scope="module")
def limited(engine: Engine) -> object:
    from service.settings import Settings

    with LiveServer(Settings(max_image_bytes=MAX_BYTES, max_image_pixels=MAX_PIXELS), engine) as live:
        yield live


def _bad_inputs(jpeg: bytes, image: np.ndarray) -> list[tuple[str, bytes, str | None, int, str]]:
    """(case, body, content type, status, error kind)."""
    png = cv2.imencode(".png", image[:150, :200])[1].tobytes()
    webp = cv2.imencode(".webp", image[:150, :200])[1].tobytes()
    large_webp = cv2.imencode(".webp", cv2.resize(image, (1280, 720)), [cv2.IMWRITE_WEBP_QUALITY, 30])[1].tobytes()
    big_array = np.zeros((481, 640, 3), dtype=np.uint8)
    return [
        ("not an image", b"GIF89a definitely not a frame", "image/jpeg", 400, "invalid_image"),
        ("truncated JPEG", jpeg[: len(jpeg) // 2], "image/jpeg", 400, "truncated_image"),
        ("JPEG header only", jpeg[:200], "image/jpeg", 400, "truncated_image"),
        ("truncated PNG", png[: len(png) - 20], "image/png", 400, "truncated_image"),
        ("empty body", b"", "image/jpeg", 400, "empty_body"),
        ("wrong content type", jpeg, "text/plain", 415, "unsupported_media_type"),
        ("no content type", jpeg, None, 415, "unsupported_media_type"),
        ("JSON body", b'{"image": "x"}', "application/json", 415, "unsupported_media_type"),
        ("PNG sent as JPEG", png, "image/jpeg", 415, "unsupported_media_type"),
        ("WebP sent as JPEG", webp, "image/jpeg", 415, "unsupported_media_type"),
        ("truncated WebP", webp[: len(webp) // 2], "image/webp", 400, "truncated_image"),
        ("WebP header only", webp[:20], "image/webp", 400, "truncated_image"),
        ("WebP with an unknown first chunk", webp[:12] + b"ABCD" + webp[16:], "image/webp", 400, "invalid_image"),
        ("WebP with too many pixels", large_webp, "image/webp", 413, "image_too_large"),
        ("too many bytes", b"\xff\xd8\xff" + bytes(MAX_BYTES + 8192), "image/jpeg", 413, "image_too_large"),
        ("too many pixels", LARGE_JPEG.read_bytes(), "image/jpeg", 413, "image_too_large"),
        (
            "raw array with too many pixels",
            pack({"array": big_array.tobytes(), "shape": list(big_array.shape)}),
            MSGPACK,
            413,
            "image_too_large",
        ),
        ("malformed msgpack", b"\xc1\x00\x01", MSGPACK, 400, "malformed_msgpack"),
        ("truncated msgpack", pack({"image": jpeg})[:1000], MSGPACK, 400, "malformed_msgpack"),
        ("msgpack not a map", pack([1, 2, 3]), MSGPACK, 400, "invalid_envelope"),
        ("envelope without image", pack({"frame_index": 1}), MSGPACK, 400, "invalid_envelope"),
        ("envelope with unknown key", pack({"image": jpeg, "colour": "red"}), MSGPACK, 400, "invalid_envelope"),
        ("array without shape", pack({"array": b"\x00" * 12}), MSGPACK, 400, "invalid_envelope"),
        ("array of the wrong size", pack({"array": b"\x00" * 11, "shape": [2, 2, 3]}), MSGPACK, 400,
         "invalid_envelope"),
        ("array with 2 channels", pack({"array": b"\x00" * 8, "shape": [2, 2, 2]}), MSGPACK, 400, "invalid_envelope"),
        ("float array", pack({"array": b"\x00" * 16, "shape": [2, 2], "dtype": "float32"}), MSGPACK, 400,
         "invalid_envelope"),
        ("envelope image not an image", pack({"image": b"hello"}), MSGPACK, 400, "invalid_image"),
        ("envelope frame_index 0", pack({"image": jpeg, "frame_index": 0}), MSGPACK, 400, "invalid_envelope"),
        # as the form's timestamp field: a NaN or infinite timestamp is refused, not echoed
        ("envelope NaN timestamp", pack({"image": jpeg, "timestamp": float("nan")}), MSGPACK, 400, "invalid_envelope"),
        ("envelope infinite timestamp", pack({"image": jpeg, "timestamp": float("inf")}), MSGPACK, 400,
         "invalid_envelope"),
    ]


def test_each_bad_frame_is_refused_clearly_and_changes_nothing(
    limited: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    expected = run_in_process(engine, tud_images[:3])
    with httpx.Client(base_url=limited.url) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
        url = f"/v1/sessions/{sid}/frames"
        first = http.post(url, content=tud_jpegs[0], headers={"Content-Type": "image/jpeg"})
        assert first.status_code == 200
        got = [FrameResponse.model_validate_json(first.content)]
        before = http.get(f"/v1/sessions/{sid}").json()
        kinds_seen: dict[str, int] = {}
        for case, body, ctype, status, kind in _bad_inputs(tud_jpegs[1], tud_images[1]):
            headers = {"Content-Type": ctype} if ctype else {}
            response = http.post(url, content=body, headers=headers)
            assert response.status_code == status, (case, response.text)
            assert response.headers["content-type"] == "application/json", case
            error = response.json()
            assert error["error"] == kind, (case, error)
            assert error["detail"], case
            kinds_seen[kind] = kinds_seen.get(kind, 0) + 1
            after = http.get(f"/v1/sessions/{sid}").json()
            assert after["frames_processed"] == before["frames_processed"], case
            assert after["last_frame_index"] == before["last_frame_index"], case
            assert after["live_tracks"] == before["live_tracks"], case
        for index in (2, 3):  # the session goes on exactly as if nothing had happened
            response = http.post(url, content=tud_jpegs[index - 1], headers={"Content-Type": "image/jpeg"})
            assert response.status_code == 200
            result = FrameResponse.model_validate_json(response.content)
            assert result.frame_index == index
            got.append(result)
    assert_same_run(got, expected)
    counts = metrics(limited.url)
    for kind, n in kinds_seen.items():
        assert counts[f'gsdt_errors_total{{kind="{kind}"}}'] == n, kind


def test_specific_error_bodies(limited: LiveServer, tud_jpegs: list[bytes]) -> None:
    with httpx.Client(base_url=limited.url) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
        wrong = http.post(f"/v1/sessions/{sid}/frames", content=b"x", headers={"Content-Type": "text/plain"}).json()
        assert wrong["expected"] == ["image/jpeg", "image/png", "image/webp", "application/msgpack",
                                     "multipart/form-data"]
        assert wrong["received"] == "text/plain"
        pixels = http.post(
            f"/v1/sessions/{sid}/frames", content=LARGE_JPEG.read_bytes(), headers={"Content-Type": "image/jpeg"}
        ).json()
        assert pixels["received"] == "1920x1080" and str(MAX_PIXELS) in pixels["expected"]
        unknown = http.post("/v1/sessions/does-not-exist/frames", content=tud_jpegs[0],
                            headers={"Content-Type": "image/jpeg"})
        assert unknown.status_code == 404 and unknown.json()["error"] == "session_not_found"
        assert unknown.json()["received"] == "does-not-exist"
        assert http.get("/v1/nothing-here").json()["error"] == "not_found"
        negative = http.post(f"/v1/sessions/{sid}/frames", params={"frame_index": 0}, content=tud_jpegs[0],
                             headers={"Content-Type": "image/jpeg"})
        assert negative.status_code == 422 and "frame_index" in negative.json()["detail"]
        mismatch = http.post(
            f"/v1/sessions/{sid}/frames",
            params={"frame_index": 1},
            content=pack({"image": tud_jpegs[0], "frame_index": 2}),
            headers={"Content-Type": MSGPACK},
        )
        assert mismatch.status_code == 400 and mismatch.json()["error"] == "invalid_envelope"
        assert http.get(f"/v1/sessions/{sid}").json()["frames_processed"] == 0


def test_client_that_disconnects_mid_frame(limited: LiveServer, tud_jpegs: list[bytes]) -> None:
    with httpx.Client(base_url=limited.url) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
    jpeg = tud_jpegs[0]
    with socket.create_connection(("127.0.0.1", limited.port), timeout=30) as raw:
        head = (
            f"POST /v1/sessions/{sid}/frames HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: image/jpeg\r\n"
            f"Content-Length: {len(jpeg)}\r\n\r\n"
        ).encode()
        raw.sendall(head + jpeg[: len(jpeg) // 3])
    wait_for(
        lambda: metrics(limited.url)['gsdt_errors_total{kind="client_disconnected"}'] >= 1,
        "the server to notice the disconnect",
    )
    with httpx.Client(base_url=limited.url) as http:
        assert http.get(f"/v1/sessions/{sid}").json()["frames_processed"] == 0
        done = http.post(f"/v1/sessions/{sid}/frames", content=jpeg, headers={"Content-Type": "image/jpeg"})
        assert done.status_code == 200 and done.json()["frame_index"] == 1


def test_ws_client_that_disconnects_mid_message(limited: LiveServer, tud_jpegs: list[bytes]) -> None:
    """A WebSocket frame header announcing 100 kB, a third of it, then the socket closes."""
    with httpx.Client(base_url=limited.url) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
    with socket.create_connection(("127.0.0.1", limited.port), timeout=30) as raw:
        raw.sendall(
            (
                f"GET /v1/sessions/{sid}/stream HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        answer = raw.recv(4096)
        assert answer.startswith(b"HTTP/1.1 101"), answer
        with httpx.Client(base_url=limited.url) as http:
            wait_for(lambda: http.get(f"/v1/sessions/{sid}").json()["streaming"], "the stream to attach")
        payload = tud_jpegs[0][:100_000]
        header = bytes([0x82, 0x80 | 127]) + len(payload).to_bytes(8, "big") + b"\x01\x02\x03\x04"
        raw.sendall(header + payload[: len(payload) // 3])
    with httpx.Client(base_url=limited.url) as http:
        wait_for(lambda: not http.get(f"/v1/sessions/{sid}").json()["streaming"], "the stream to detach")
        info = http.get(f"/v1/sessions/{sid}").json()
        assert info["frames_processed"] == 0
        done = http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[0], headers={"Content-Type": "image/jpeg"})
        assert done.status_code == 200 and done.json()["frame_index"] == 1
        assert http.get("/healthz").status_code == 200
