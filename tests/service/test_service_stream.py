"""The WebSocket stream against a live server: same results as in-process, end, drops, close codes."""

from __future__ import annotations

import json
import threading
import time

import cv2
import httpx
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from api_schemas import FrameResponse, OnFull, ResultFormat, SessionOptions, StreamEnd, StreamError, pack
from gsdt_core.pipeline import Engine, StreamOptions
from service.client import StreamClient, TrackingClient, parse_stream_message
from service.settings import Settings

from service_helpers import (
    GatedEngine,
    LiveServer,
    assert_same_run,
    decode_images,
    metrics,
    run_in_process,
    wait_for,
)


def _new_session(url: str, fps: float = 25.0) -> str:
    with TrackingClient(url) as client:
        return client.create_session(SessionOptions(fps=fps)).session_id


@pytest.mark.parametrize("fmt", [ResultFormat.JSON, ResultFormat.MSGPACK])
def test_ws_session_gives_the_same_tracks_as_in_process(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray], fmt: ResultFormat
) -> None:
    expected = run_in_process(engine, tud_images, StreamOptions(fps=25))
    sid = _new_session(server.url)
    results: list[FrameResponse] = []
    with connect(f"{server.ws_url}/v1/sessions/{sid}/stream?format={fmt.value}") as ws:
        for jpeg in tud_jpegs[:2]:  # two in flight, then one result per frame sent
            ws.send(jpeg)
        for jpeg in tud_jpegs[2:]:
            message = ws.recv(timeout=60)
            assert isinstance(message, bytes if fmt is ResultFormat.MSGPACK else str)
            results.append(parse_stream_message(message))  # type: ignore[arg-type]
            ws.send(jpeg)
        ws.send(json.dumps({"type": "end"}))
        while True:
            message = parse_stream_message(ws.recv(timeout=60))
            if isinstance(message, StreamEnd):
                break
            results.append(message)  # type: ignore[arg-type]
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=60)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1000
    assert [r.frame_index for r in results] == list(range(1, len(tud_jpegs) + 1))
    assert all(isinstance(r, FrameResponse) and not r.dropped_frames for r in results)
    assert message.frames_processed == len(tud_jpegs) and message.frames_dropped == 0
    assert message.last_frame_index == len(tud_jpegs)
    assert_same_run(results, expected)


def test_ws_declines_permessage_deflate(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    # The client offers deflate (websockets' default); frames are compressed images, so the server says no.
    sid = _new_session(server.url)
    with connect(f"{server.ws_url}/v1/sessions/{sid}/stream") as ws:
        assert "permessage-deflate" in (ws.request.headers.get("Sec-WebSocket-Extensions") or "")
        assert ws.response.headers.get("Sec-WebSocket-Extensions") is None
        ws.send(tud_jpegs[0])
        assert isinstance(parse_stream_message(ws.recv(timeout=60)), FrameResponse)


def test_stream_client_with_envelopes_and_rest_after_the_stream(
    server: LiveServer, engine: Engine, tud_images: list[np.ndarray], tud_jpegs: list[bytes]
) -> None:
    """Raw arrays with explicit indices; a repeat replays; after the stream ends, REST continues the session."""
    expected = run_in_process(engine, tud_images[:4], StreamOptions(fps=25))
    sid = _new_session(server.url)
    with StreamClient.connect(server.url, sid) as stream:
        stream.send(tud_images[0], frame_index=1)
        first = stream.recv(60)
        stream.send(tud_images[1], frame_index=2)
        second = stream.recv(60)
        stream.send(tud_images[1], frame_index=2)
        again = stream.recv(60)
        stream.send(tud_images[3], frame_index=7)
        refused = stream.recv(60)
        with TrackingClient(server.url) as client:  # REST is refused while a stream is attached
            with pytest.raises(Exception) as busy:
                client.track(sid, tud_jpegs[2])
        stream.end()
        end = stream.recv(60)
    assert isinstance(first, FrameResponse) and isinstance(second, FrameResponse)
    assert isinstance(again, FrameResponse) and again.replayed and again.tracks == second.tracks
    assert isinstance(refused, StreamError) and refused.error.value == "frame_order"
    assert refused.expected_frame_index == 3
    assert getattr(busy.value, "status", None) == 409
    assert isinstance(end, StreamEnd) and end.frames_processed == 2 and end.last_frame_index == 2
    with TrackingClient(server.url) as client:
        wait_for(lambda: not client.get_session(sid).streaming, "the stream to detach")
        rest = [client.track(sid, tud_images[i], frame_index=i + 1) for i in (2, 3)]
    assert_same_run([first, second, *rest], expected)


def test_full_queue_drops_the_oldest_frames_and_says_so(
    make_server: object, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    gated = GatedEngine(engine)
    live: LiveServer = make_server(gated, ws_queue_size=2)  # type: ignore[operator]
    sid = _new_session(live.url)
    gated.gate.clear()
    with StreamClient.connect(live.url, sid, fmt=ResultFormat.JSON) as stream:
        stream.send(tud_jpegs[0])
        assert gated.entered.wait(60), "frame 1 never reached the engine"
        for jpeg in tud_jpegs[1:6]:  # frames 2..6 into a queue of 2: 2, 3 and 4 are dropped
            stream.send(jpeg)
        wait_for(lambda: metrics(live.url)["gsdt_frames_dropped_total"] == 3, "three drops")
        assert metrics(live.url)["gsdt_ws_queue_depth"] == 2
        gated.gate.set()
        results = [stream.recv(60) for _ in range(3)]
        stream.end()
        end = stream.recv(60)
    assert [r.frame_index for r in results] == [1, 5, 6]  # type: ignore[union-attr]
    assert [r.dropped_frames for r in results] == [[], [2, 3, 4], []]  # type: ignore[union-attr]
    assert isinstance(end, StreamEnd) and end.frames_dropped == 3 and end.frames_processed == 3
    expected = run_in_process(engine, [tud_images[0], tud_images[4], tud_images[5]], StreamOptions(fps=25))
    assert_same_run(results, expected)  # type: ignore[arg-type]
    assert metrics(live.url)["gsdt_ws_queue_depth"] == 0


def test_ws_bad_frames_get_error_messages_and_the_stream_goes_on(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    expected = run_in_process(engine, tud_images[:2], StreamOptions(fps=25))
    sid = _new_session(server.url)
    errors = []
    results = []
    with connect(f"{server.ws_url}/v1/sessions/{sid}/stream") as ws:
        ws.send(tud_jpegs[0])
        results.append(parse_stream_message(ws.recv(timeout=60)))
        for bad in (b"\xc1\xc1 not msgpack", b"\x00\x01\x02", b"\x81\xa5image", pack({"shape": [2, 2]}),
                    tud_jpegs[1][: len(tud_jpegs[1]) // 2], b""):
            ws.send(bad)
            errors.append(parse_stream_message(ws.recv(timeout=60)))
        ws.send("hello")
        errors.append(parse_stream_message(ws.recv(timeout=60)))
        ws.send(tud_jpegs[1])
        results.append(parse_stream_message(ws.recv(timeout=60)))
    assert [e.error.value for e in errors] == [  # type: ignore[union-attr]
        "malformed_msgpack",
        "malformed_msgpack",
        "malformed_msgpack",
        "invalid_envelope",
        "truncated_image",
        "empty_body",
        "bad_control_message",
    ]
    assert all(isinstance(e, StreamError) and e.detail for e in errors)
    # bytes that are neither an image nor the start of a msgpack map say so (0x00 alone is a msgpack integer, and
    # msgpack's own error, 'trailing bytes', would point the wrong way); a map that breaks off is msgpack's error
    neither = "a binary message is one frame: a JPEG, PNG or WebP image or a msgpack map; these bytes are neither"
    assert [e.detail for e in errors[:3]] == [neither, neither, "not valid msgpack: Unpack failed: incomplete input"]
    assert [e.received for e in errors[:2]] == ["bytes starting c1c1206e6f74206d", "bytes starting 000102"]
    assert [r.frame_index for r in results] == [1, 2]  # type: ignore[union-attr]
    assert_same_run(results, expected)  # type: ignore[arg-type]


def test_ws_webp_frames_are_told_by_their_bytes(
    server: LiveServer, engine: Engine, tud_images: list[np.ndarray]
) -> None:
    webps = [cv2.imencode(".webp", image, [cv2.IMWRITE_WEBP_QUALITY, 90])[1].tobytes() for image in tud_images[:2]]
    expected = run_in_process(engine, decode_images(webps), StreamOptions(fps=25))
    sid = _new_session(server.url)
    with connect(f"{server.ws_url}/v1/sessions/{sid}/stream") as ws:
        results = []
        for webp in webps:
            ws.send(webp)
            results.append(parse_stream_message(ws.recv(timeout=60)))
        ws.send(webps[0][: len(webps[0]) // 2])
        truncated = parse_stream_message(ws.recv(timeout=60))
    assert isinstance(truncated, StreamError) and truncated.error.value == "truncated_image"
    assert_same_run(results, expected)  # type: ignore[arg-type]


def _close_of(url: str, *, send: bytes | None = None, headers: dict[str, str] | None = None) -> tuple[int, dict]:
    with connect(url, additional_headers=headers, max_size=None) as ws:
        if send is not None:
            ws.send(send)
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                ws.recv(timeout=60)
    frame = closed.value.rcvd
    assert frame is not None
    return frame.code, json.loads(frame.reason)


def test_ws_close_codes(make_server: object, tud_jpegs: list[bytes]) -> None:
    live: LiveServer = make_server(max_image_bytes=50_000)  # type: ignore[operator]
    code, reason = _close_of(f"{live.ws_url}/v1/sessions/nope/stream")
    assert code == 4404 and reason["error"] == "session_not_found"
    sid = _new_session(live.url)
    code, reason = _close_of(f"{live.ws_url}/v1/sessions/{sid}/stream?format=xml")
    assert code == 1003 and reason["error"] == "invalid_request"
    assert len(tud_jpegs[0]) > 50_000 + 4096
    code, reason = _close_of(f"{live.ws_url}/v1/sessions/{sid}/stream", send=tud_jpegs[0])
    assert code == 1009 and reason["error"] == "message_too_large" and reason["received"] == len(tud_jpegs[0])
    with connect(f"{live.ws_url}/v1/sessions/{sid}/stream") as first:
        wait_for(lambda: httpx.get(f"{live.url}/v1/sessions/{sid}").json()["streaming"], "the first stream")
        code, reason = _close_of(f"{live.ws_url}/v1/sessions/{sid}/stream")
        assert code == 4409 and reason["error"] == "session_busy"
        first.send(json.dumps({"type": "end"}))
        assert isinstance(parse_stream_message(first.recv(timeout=60)), StreamEnd)
    with TrackingClient(live.url) as client:
        info = client.get_session(sid)
    assert info.frames_processed == 0 and info.last_frame_index == 0
    counts = metrics(live.url)
    assert counts['gsdt_errors_total{kind="message_too_large"}'] == 1
    assert counts['gsdt_errors_total{kind="session_not_found"}'] == 1
    assert counts['gsdt_errors_total{kind="session_busy"}'] == 1


def test_deleting_a_session_closes_its_stream(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    sid = _new_session(server.url)
    with connect(f"{server.ws_url}/v1/sessions/{sid}/stream") as ws:
        ws.send(tud_jpegs[0])
        assert isinstance(parse_stream_message(ws.recv(timeout=60)), FrameResponse)
        with TrackingClient(server.url) as client:
            client.delete_session(sid)
        ws.send(tud_jpegs[1])
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=60)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 4404


def _burst(url: str, frames: list[bytes]) -> tuple[list[FrameResponse], StreamEnd]:
    """Send every frame at once, then end; collect the results up to the end message."""
    results: list[FrameResponse] = []
    with connect(url, compression=None) as ws:
        for jpeg in frames:
            ws.send(jpeg)
        ws.send(json.dumps({"type": "end"}))
        while True:
            message = parse_stream_message(ws.recv(timeout=120))
            if isinstance(message, StreamEnd):
                return results, message
            assert isinstance(message, FrameResponse), message
            results.append(message)


def test_on_full_wait_gives_every_frame_a_result_and_drop_reports_the_drops(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    frames = (tud_jpegs * 3)[:20]
    assert server.settings.ws_queue_size < len(frames) // 2
    sid = _new_session(server.url)
    results, end = _burst(f"{server.ws_url}/v1/sessions/{sid}/stream?on_full=wait", frames)
    assert [r.frame_index for r in results] == list(range(1, 21))
    assert all(not r.dropped_frames for r in results)
    assert end.frames_processed == 20 and end.frames_dropped == 0 and end.on_full.value == "wait"
    expected = run_in_process(engine, (tud_images * 3)[:20], StreamOptions(fps=25))
    assert_same_run(results, expected)

    for query in ("", "?on_full=drop", "?on_full=DROP&format=json"):  # the default is drop
        sid = _new_session(server.url)
        results, end = _burst(f"{server.ws_url}/v1/sessions/{sid}/stream{query}", frames)
        assert len(results) < 20 and end.frames_dropped == 20 - len(results) and end.on_full.value == "drop"
        dropped = [i for r in results for i in r.dropped_frames]
        assert end.frames_dropped == len(dropped) > 0
        assert sorted(dropped + [r.frame_index for r in results]) == list(range(1, 21))  # each index accounted for
        assert [r.frame_index for r in results] == sorted(r.frame_index for r in results)
        assert results[-1].frame_index == 20 == end.last_frame_index  # the newest frame is never the one dropped


def test_on_full_unknown_value_closes_with_1003(server: LiveServer) -> None:
    sid = _new_session(server.url)
    code, reason = _close_of(f"{server.ws_url}/v1/sessions/{sid}/stream?on_full=block")
    assert code == 1003
    assert reason == {"error": "invalid_request", "param": "on_full", "expected": "drop|wait", "received": "block"}
    code, reason = _close_of(f"{server.ws_url}/v1/sessions/{sid}/stream?format=xml&on_full=wait")
    assert code == 1003 and reason["param"] == "format" and reason["expected"] == "json|msgpack"


def test_stream_client_on_full_wait(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    sid = _new_session(server.url)
    with StreamClient.connect(server.url, sid, on_full=OnFull.WAIT) as stream:
        for jpeg in tud_jpegs:
            stream.send(jpeg)
        stream.end()
        messages = [stream.recv(120) for _ in range(len(tud_jpegs) + 1)]
    assert [m.frame_index for m in messages[:-1]] == list(range(1, len(tud_jpegs) + 1))  # type: ignore[union-attr]
    assert isinstance(messages[-1], StreamEnd) and messages[-1].frames_dropped == 0


def test_on_full_wait_stops_reading_instead_of_dropping(
    make_server: object, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    """With the worker held still, the queue fills to its size and stays there: nothing is dropped, the rest of
    the frames wait unread (in the socket) until the worker moves again."""
    gated = GatedEngine(engine)
    live: LiveServer = make_server(gated, ws_queue_size=2)  # type: ignore[operator]
    sid = _new_session(live.url)
    gated.gate.clear()
    with StreamClient.connect(live.url, sid, fmt=ResultFormat.JSON, on_full=OnFull.WAIT) as stream:
        stream.send(tud_jpegs[0])
        assert gated.entered.wait(60), "frame 1 never reached the engine"
        for jpeg in tud_jpegs[1:]:  # 7 more frames: 2 fit the queue, 5 wait unread
            stream.send(jpeg)
        wait_for(lambda: metrics(live.url)["gsdt_ws_queue_depth"] == 2, "a full queue")
        counts = metrics(live.url)
        assert counts["gsdt_ws_queue_depth"] == 2 and counts["gsdt_frames_dropped_total"] == 0
        gated.gate.set()
        results = [stream.recv(60) for _ in tud_jpegs]
        stream.end()
        end = stream.recv(60)
    assert [r.frame_index for r in results] == list(range(1, len(tud_jpegs) + 1))  # type: ignore[union-attr]
    assert all(not r.dropped_frames for r in results)  # type: ignore[union-attr]
    assert isinstance(end, StreamEnd) and end.frames_dropped == 0 and end.frames_processed == len(tud_jpegs)
    assert_same_run(results, run_in_process(engine, tud_images, StreamOptions(fps=25)))  # type: ignore[arg-type]
    assert metrics(live.url)["gsdt_frames_dropped_total"] == 0


def test_on_full_wait_with_a_bounded_window_survives_a_stall_longer_than_the_keepalive(
    engine: Engine, tud_jpegs: list[bytes]
) -> None:
    """A server that pings every 0.5 s and closes after 0.5 s without a pong; the worker stalls for 3 s. With the
    client's window at the queue size + 1 the server never stops reading, so the pongs get through, and all 40
    frames are answered once the worker moves again."""
    gated = GatedEngine(engine)
    settings = Settings(ws_queue_size=2)
    with LiveServer(settings, gated, ws_ping_interval=0.5, ws_ping_timeout=0.5) as live:
        sid = _new_session(live.url)
        gated.gate.clear()
        frames = (tud_jpegs * 5)[:40]
        with StreamClient.connect(live.url, sid, on_full=OnFull.WAIT, max_in_flight=3) as stream:
            failures: list[BaseException] = []

            def send_all() -> None:
                try:
                    for jpeg in frames:
                        stream.send(jpeg)
                    stream.end()
                except BaseException as exc:  # noqa: BLE001 -- any failure of the sender thread is re-raised by the test thread
                    failures.append(exc)

            sender = threading.Thread(target=send_all)
            sender.start()
            assert gated.entered.wait(60)
            time.sleep(3.0)  # six keepalive timeouts
            gated.gate.set()
            messages = []
            while not isinstance(message := stream.recv(60), StreamEnd):
                messages.append(message)
            sender.join(60)
    assert not failures, failures
    assert [m.frame_index for m in messages] == list(range(1, 41))  # type: ignore[union-attr]
    assert message.frames_processed == 40 and message.frames_dropped == 0


class _OneAtATime(GatedEngine):
    """The real engine; each frame waits in the worker for a permit (``permits.release(n)`` lets n through)."""

    def __init__(self, engine: Engine) -> None:
        super().__init__(engine)
        self.permits = threading.Semaphore(0)

    def step_batch(self, states: list, images: list) -> list:  # type: ignore[override]
        self.entered.set()
        assert self.permits.acquire(timeout=120), "the test never let the frame through"
        return self.engine.step_batch(states, images)


def test_on_full_wait_decodes_the_next_frame_while_one_tracks_and_keeps_the_order(
    make_server: object, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    """A wait stream takes the next frame out of its queue and decodes it while the frame before it is in the worker
    (as gsdt track reads ahead); a bad frame taken so still gets its error after the result before it and takes no
    index. A drop stream takes nothing early: a newer frame can still replace a queued one."""
    held = _OneAtATime(engine)
    live: LiveServer = make_server(held)  # type: ignore[operator]
    bad = tud_jpegs[2][: len(tud_jpegs[2]) // 2]
    sid = _new_session(live.url)
    with StreamClient.connect(live.url, sid, fmt=ResultFormat.JSON, on_full=OnFull.WAIT) as stream:
        stream.send(tud_jpegs[0])
        assert held.entered.wait(60), "frame 1 never reached the engine"
        for data in (tud_jpegs[1], bad, tud_jpegs[2]):
            stream.send(data)
        wait_for(lambda: metrics(live.url)["gsdt_ws_queue_depth"] == 3, "three frames queued behind frame 1")
        held.permits.release()  # frame 1 goes; frame 2 goes to the worker and waits there
        first = stream.recv(60)
        # frame 2 waits in the worker: the bad frame behind it was taken out of the queue to be decoded
        wait_for(lambda: metrics(live.url)["gsdt_ws_queue_depth"] == 1, "the frame after frame 2 taken early")
        held.permits.release(10)
        messages = [first] + [stream.recv(60) for _ in range(3)]
        stream.end()
        end = stream.recv(60)
    assert [type(m).__name__ for m in messages] == ["FrameResponse", "FrameResponse", "StreamError", "FrameResponse"]
    assert messages[2].error.value == "truncated_image"  # type: ignore[union-attr]
    results = [m for m in messages if isinstance(m, FrameResponse)]
    assert [r.frame_index for r in results] == [1, 2, 3] and all(not r.dropped_frames for r in results)
    assert isinstance(end, StreamEnd) and end.frames_processed == 3 and end.frames_dropped == 0
    assert_same_run(results, run_in_process(engine, tud_images[:3], StreamOptions(fps=25)))

    held.permits, held.entered = threading.Semaphore(0), threading.Event()  # the permits left over are gone
    sid = _new_session(live.url)
    with StreamClient.connect(live.url, sid, fmt=ResultFormat.JSON, on_full=OnFull.DROP) as stream:
        stream.send(tud_jpegs[0])
        assert held.entered.wait(60), "frame 1 never reached the engine"
        for data in tud_jpegs[1:3]:
            stream.send(data)
        wait_for(lambda: metrics(live.url)["gsdt_ws_queue_depth"] == 2, "two frames queued behind frame 1")
        held.permits.release()
        first = stream.recv(60)
        time.sleep(0.3)  # frame 2 in the worker: had frame 3 been taken early, the depth would be 0 by now
        assert metrics(live.url)["gsdt_ws_queue_depth"] == 1
        held.permits.release(10)
        rest = [stream.recv(60) for _ in range(2)]
        stream.end()
        stream.recv(60)
    assert [m.frame_index for m in [first, *rest]] == [1, 2, 3]  # type: ignore[union-attr]
