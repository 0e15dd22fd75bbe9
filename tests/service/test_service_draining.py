"""Stopping a replica drains its WebSocket streams (service.draining) on a live server: readiness turns 503, new
streams are closed 1012, an attached stream answers every frame it had received and closes 1012 with the last
frame index to resume after; REST is served meanwhile."""

from __future__ import annotations

import asyncio
import json
import signal
import threading
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect as ws_connect

from api_schemas import FrameResponse
from gsdt_core.pipeline import Engine
from service.client import (
    AsyncStreamClient,
    ServiceUnavailable,
    StreamClient,
    StreamClosed,
    stream_frames,
    stream_frames_async,
)
from service.client.common import closed_error
from service.settings import Settings

from service_helpers import GatedEngine, LiveServer, metric_values, wait_for

JPEG = {"Content-Type": "image/jpeg"}


def test_a_stopping_server_answers_the_frames_it_received_then_closes_1012(
    engine: Engine, tud_jpegs: list[bytes]
) -> None:
    gated = GatedEngine(engine)
    gated.gate.clear()  # the first frame holds the worker: the next two wait in the stream's queue
    with LiveServer(Settings(ws_queue_size=4), gated) as live, httpx.Client(base_url=live.url, timeout=60) as http:
        streamed = http.post("/v1/sessions").json()["session_id"]
        other = http.post("/v1/sessions").json()["session_id"]
        with ws_connect(f"{live.ws_url}/v1/sessions/{streamed}/stream") as ws:
            for jpeg in tud_jpegs[:3]:
                ws.send(jpeg)
            assert gated.entered.wait(30)
            wait_for(lambda: metric_values(http.get("/metrics").text)["gsdt_ws_queue_depth"] == 2,
                     "two frames queued behind the one in the step")
            live.server.handle_exit(signal.SIGTERM, None)  # what SIGTERM calls (gsdt serve runs this server)
            wait_for(lambda: http.get("/readyz").status_code == 503, "readiness to turn 503")
            ready = http.get("/readyz").json()
            assert ready["ready"] is False and any("shutting down" in r for r in ready["reasons"]), ready
            with ws_connect(f"{live.ws_url}/v1/sessions/{other}/stream") as late, \
                    pytest.raises(ConnectionClosed) as refused:
                late.recv(timeout=30)
            assert refused.value.rcvd is not None and refused.value.rcvd.code == 1012
            assert json.loads(refused.value.rcvd.reason)["error"] == "shutting_down"
            gated.gate.set()
            answered = []
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    answered.append(json.loads(ws.recv(timeout=30)))
            assert [m["type"] for m in answered] == ["result"] * 3
            assert [m["frame_index"] for m in answered] == [1, 2, 3]  # every frame received was answered
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1012
            assert json.loads(closed.value.rcvd.reason) == {"error": "shutting_down", "detail": "reconnect",
                                                            "last_frame_index": 3}
        deadline = time.monotonic() + 30
        while live.running and time.monotonic() < deadline:  # then the server stopped by itself
            time.sleep(0.05)
        assert not live.running, "the server did not stop after draining"


def test_rest_is_served_while_a_server_drains(engine: Engine, tud_jpegs: list[bytes]) -> None:
    gated = GatedEngine(engine)
    gated.gate.clear()
    with LiveServer(Settings(), gated) as live, httpx.Client(base_url=live.url, timeout=60) as http:
        streamed = http.post("/v1/sessions").json()["session_id"]
        plain = http.post("/v1/sessions").json()["session_id"]
        with ws_connect(f"{live.ws_url}/v1/sessions/{streamed}/stream") as ws:
            ws.send(tud_jpegs[0])
            assert gated.entered.wait(30)
            live.server.handle_exit(signal.SIGTERM, None)
            wait_for(lambda: http.get("/readyz").status_code == 503, "readiness to turn 503")
            answers: list[httpx.Response] = []
            sender = threading.Thread(target=lambda: answers.append(http.post(
                f"/v1/sessions/{plain}/frames", content=tud_jpegs[0], headers=JPEG)))
            sender.start()
            gated.gate.set()
            sender.join(60)
            assert answers and answers[0].status_code == 200 and answers[0].json()["frame_index"] == 1
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    ws.recv(timeout=30)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1012
        sdk = closed_error(closed.value)  # what the Python client raises: where to resume
        assert isinstance(sdk, StreamClosed) and sdk.code == 1012 and sdk.resume_after == 1
        assert StreamClosed("x", 1012, "").resume_after is None
        assert StreamClosed("x", 4409, '{"error":"session_busy"}').resume_after is None


def test_a_stream_still_busy_when_the_drain_times_out_is_closed_with_what_it_answered(
    engine: Engine, tud_jpegs: list[bytes]
) -> None:
    gated = GatedEngine(engine)
    settings = Settings(drain_timeout_s=0.5)  # GSDT_DRAIN_TIMEOUT_S; the default is 3 s
    with LiveServer(settings, gated) as live, httpx.Client(base_url=live.url, timeout=60) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
        with ws_connect(f"{live.ws_url}/v1/sessions/{sid}/stream") as ws:
            ws.send(tud_jpegs[0])
            assert json.loads(ws.recv(timeout=30))["frame_index"] == 1
            gated.entered.clear()
            gated.gate.clear()  # frame 2 holds the worker past the drain's timeout
            ws.send(tud_jpegs[1])
            assert gated.entered.wait(30)
            signalled = time.monotonic()
            live.server.handle_exit(signal.SIGTERM, None)
            with pytest.raises(ConnectionClosed) as closed:  # closed while frame 2 is still held: the timeout's
                ws.recv(timeout=30)
            waited = time.monotonic() - signalled
            gated.gate.set()  # the step ends; its result has no stream to go to
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1012
        assert 0.5 <= waited < 2.5, f"closed {waited:.2f} s after the signal; the drain timeout set is 0.5 s"
        assert json.loads(closed.value.rcvd.reason)["last_frame_index"] == 1  # answered: frame 1; resend from 2


@pytest.mark.parametrize("client", ["sync", "async"])
def test_stream_frames_yields_the_results_sent_before_a_close_that_a_send_met_first(
    engine: Engine, tud_jpegs: list[bytes], client: str
) -> None:
    """``stream_frames`` with frame 2 unanswered and frame 3 the next to send when the server drains: frame 2 is
    answered, the stream closes 1012 (``last_frame_index`` 2), and the send of frame 3 meets the close before the
    result is read. That result is still yielded (it was once skipped on the close's last_frame_index alone: a
    `gsdt stream --ws` through a rolling restart lost a frame's rows)."""
    def drain(live: LiveServer) -> None:
        live.server.handle_exit(signal.SIGTERM, None)
        wait_for(lambda: not live.running, "the server to drain and stop", deadline_s=30)
        time.sleep(0.3)  # the client has read the close frame: the next send fails on it

    async def run_async(live: LiveServer, sid: str) -> list[object]:
        results = stream_frames_async(live.url, sid, enumerate(tud_jpegs[:6], start=1), window=2, max_reconnects=1)
        got: list[object] = [await anext(results)]
        await asyncio.to_thread(drain, live)
        with pytest.raises(ServiceUnavailable):
            async for message in results:
                got.append(message)
        return got

    with LiveServer(Settings(), engine) as live, httpx.Client(base_url=live.url, timeout=60) as http:
        sid = http.post("/v1/sessions").json()["session_id"]
        if client == "async":
            got = asyncio.run(run_async(live, sid))
        else:
            results = stream_frames(live.url, sid, enumerate(tud_jpegs[:6], start=1), window=2, max_reconnects=1)
            got = [next(results)]  # frame 1's result; frame 2 is sent, frame 3 waits to be sent
            drain(live)
            with pytest.raises(ServiceUnavailable):  # the reconnect finds no server
                for message in results:
                    got.append(message)
    assert [m.frame_index for m in got if isinstance(m, FrameResponse)] == [1, 2]
    assert not any(m.replayed for m in got if isinstance(m, FrameResponse))


def test_remaining_gives_the_results_sent_before_the_close(engine: Engine, tud_jpegs: list[bytes]) -> None:
    """Both clients: frames 1-3 received (one in the step, two queued) when the server drains; the client reads
    nothing until its send of frame 4 meets the close; ``remaining()`` then holds the results of frames 1-3, the
    close's ``last_frame_index``, in order."""

    def drain(live: LiveServer, gated: GatedEngine) -> None:
        assert gated.entered.wait(30)
        with httpx.Client(base_url=live.url, timeout=60) as http:
            wait_for(lambda: metric_values(http.get("/metrics").text)["gsdt_ws_queue_depth"] == 2,
                     "two frames queued behind the one in the step")
        live.server.handle_exit(signal.SIGTERM, None)
        gated.gate.set()
        wait_for(lambda: not live.running, "the server to drain and stop", deadline_s=30)
        time.sleep(0.3)  # the client has read the close frame: its next send fails on it

    def sync_run(live: LiveServer, gated: GatedEngine, sid: str) -> tuple[list[int], int | None]:
        with StreamClient.connect(live.url, sid) as stream:
            for index, jpeg in enumerate(tud_jpegs[:3], start=1):
                stream.send(jpeg, frame_index=index)
            drain(live, gated)
            with pytest.raises(StreamClosed) as closed:
                stream.send(tud_jpegs[3], frame_index=4)
            left = stream.remaining()
        return [m.frame_index for m in left if isinstance(m, FrameResponse)], closed.value.resume_after

    async def async_run(live: LiveServer, gated: GatedEngine, sid: str) -> tuple[list[int], int | None]:
        async with await AsyncStreamClient.connect(live.url, sid) as stream:
            for index, jpeg in enumerate(tud_jpegs[:3], start=1):
                await stream.send(jpeg, frame_index=index)
            await asyncio.to_thread(drain, live, gated)
            with pytest.raises(StreamClosed) as closed:
                await stream.send(tud_jpegs[3], frame_index=4)
            left = await stream.remaining()
        return [m.frame_index for m in left if isinstance(m, FrameResponse)], closed.value.resume_after

    for name in ("sync", "async"):
        gated = GatedEngine(engine)
        gated.gate.clear()
        with LiveServer(Settings(ws_queue_size=4), gated) as live, \
                httpx.Client(base_url=live.url, timeout=60) as http:
            sid = http.post("/v1/sessions").json()["session_id"]
            if name == "sync":
                indices, last = sync_run(live, gated, sid)
            else:
                indices, last = asyncio.run(async_run(live, gated, sid))
        assert (indices, last) == ([1, 2, 3], 3), name
