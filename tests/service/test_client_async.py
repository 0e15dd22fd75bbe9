"""The asyncio clients against a live server: the same tracks as in process over REST and over the WebSocket
(sender and receiver as two tasks, a bounded window), and the same errors as the synchronous clients."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import numpy as np
import pytest

from api_schemas import ErrorKind, FrameResponse, OnFull, SessionOptions, StreamEnd
from gsdt_core.pipeline import Engine, StreamOptions
from service.client import (
    AsyncStreamClient,
    AsyncTrackingClient,
    ServiceError,
    ServiceUnavailable,
    StreamClosed,
    TrackingClient,
    stream_frames_async,
    track_frames_async,
)
from service.client.aio_resume import _in_turn

from service_helpers import LiveServer, assert_same_run, run_in_process


def test_rest_then_websocket_track_as_in_process(server: LiveServer, engine: Engine, tud_jpegs: list[bytes],
                                                 tud_images: list[np.ndarray]) -> None:
    expected = run_in_process(engine, tud_images, StreamOptions(fps=25))

    async def run() -> tuple[list[FrameResponse], StreamEnd, int]:
        async with AsyncTrackingClient(server.url) as client:
            assert (await client.health()).status == "ok" and (await client.ready()).ready
            session = await client.create_session(SessionOptions(fps=25))
            sid = session.session_id
            results = [await client.track(sid, jpeg, frame_index=i) for i, jpeg in enumerate(tud_jpegs[:3], 1)]
            async with await AsyncStreamClient.connect(client.base_url, sid, on_full=OnFull.WAIT,
                                                       max_in_flight=3) as stream:
                async def send_all() -> None:
                    for jpeg in tud_jpegs[3:]:
                        await stream.send(jpeg)
                    await stream.end()

                sender = asyncio.create_task(send_all())
                while not isinstance(message := await stream.recv(timeout_s=60), StreamEnd):
                    assert isinstance(message, FrameResponse), message
                    results.append(message)
                await sender
            processed = (await client.get_session(sid)).frames_processed
            assert sid in {s.session_id for s in (await client.list_sessions()).sessions}
            await client.delete_session(sid)
            return results, message, processed

    results, end, processed = asyncio.run(run())
    assert [r.frame_index for r in results] == list(range(1, len(tud_jpegs) + 1))
    assert end.frames_processed == len(tud_jpegs) - 3 and processed == len(tud_jpegs)
    assert_same_run(results, expected)


def test_errors_are_the_sync_clients(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    with TrackingClient(server.url) as sync, pytest.raises(ServiceError) as sync_refused:
        sync.get_session("nope")

    async def run() -> None:
        async with AsyncTrackingClient(server.url) as client:
            with pytest.raises(ServiceError) as refused:
                await client.get_session("nope")
            assert refused.value.status == 404 and refused.value.body is not None
            assert refused.value.body.error is ErrorKind.SESSION_NOT_FOUND
            assert str(refused.value) == str(sync_refused.value)
            sid = (await client.create_session()).session_id
            with pytest.raises(ServiceError) as bad:
                await client.track(sid, b"not an image")
            assert bad.value.body is not None and bad.value.status == 400
            assert (await client.track(sid, tud_jpegs[0])).frame_index == 1  # the session carries on
        stream = await AsyncStreamClient.connect(server.url, "nope")
        with pytest.raises(StreamClosed) as closed:
            await stream.recv(timeout_s=30)
        assert closed.value.code == 4404
        async with AsyncTrackingClient("http://127.0.0.1:9") as nowhere:
            with pytest.raises(ServiceUnavailable, match="cannot reach the tracking service"):
                await nowhere.health()

    asyncio.run(run())


@pytest.mark.parametrize("window", [1, 3])
def test_track_frames_async_gives_the_in_process_run(server: LiveServer, engine: Engine, tud_jpegs: list[bytes],
                                                     tud_images: list[np.ndarray], window: int) -> None:
    expected = run_in_process(engine, tud_images)

    async def frames() -> AsyncIterator[tuple[int, bytes]]:  # an async source, as a camera reader would be
        for i, jpeg in enumerate(tud_jpegs, start=1):
            await asyncio.sleep(0)
            yield i, jpeg

    async def run() -> list[FrameResponse]:
        async with AsyncTrackingClient(server.url) as client:
            sid = (await client.create_session()).session_id
            got = [r async for r in track_frames_async(client, sid, frames(), window=window)]
            with pytest.raises(ValueError, match="window must be at least 1"):
                await anext(track_frames_async(client, sid, [], window=0))
            await client.delete_session(sid)
            return got

    got = asyncio.run(run())
    assert [g.frame_index for g in got] == list(range(1, len(tud_jpegs) + 1))
    assert_same_run(got, expected)


def test_stream_frames_async_gives_the_in_process_run(server: LiveServer, engine: Engine, tud_jpegs: list[bytes],
                                                       tud_images: list[np.ndarray]) -> None:
    """The frames an async generator makes, 3 unanswered at a time: every result in order, the in-process run's
    tracks, the end message last; a window below 1 is refused before anything is sent."""
    expected = run_in_process(engine, tud_images, StreamOptions(fps=25))

    async def frames() -> AsyncIterator[tuple[int, bytes]]:
        for index, jpeg in enumerate(tud_jpegs, start=1):
            yield index, jpeg

    async def run() -> list[object]:
        async with AsyncTrackingClient(server.url) as client:
            sid = (await client.create_session(SessionOptions(fps=25))).session_id
            with pytest.raises(ValueError, match="window must be at least 1"):
                await anext(stream_frames_async(server.url, sid, frames(), window=0))
            messages = [m async for m in stream_frames_async(server.url, sid, frames(), window=3)]
            assert (await client.get_session(sid)).frames_processed == len(tud_jpegs)
            return messages

    messages = asyncio.run(run())
    assert isinstance(messages[-1], StreamEnd) and messages[-1].last_frame_index == len(tud_jpegs)
    results = messages[:-1]
    assert all(isinstance(m, FrameResponse) for m in results)
    assert [m.frame_index for m in results] == list(range(1, len(tud_jpegs) + 1))  # type: ignore[union-attr]
    assert_same_run(results, expected)  # type: ignore[arg-type]


def test_an_async_frame_out_of_turn_is_sent_again_after_the_one_before(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    """Frame 2 goes out 1.5 s before frame 1 (say, frame 1 in a retry's backoff): refused 409 after 0.5 s, it is
    sent again once frame 1 is answered; without a frame before it to wait for, the refusal is the answer."""
    expected = run_in_process(engine, tud_images[:2])

    async def run() -> tuple[FrameResponse, FrameResponse, ServiceError]:
        async with AsyncTrackingClient(server.url) as client:
            sid = (await client.create_session()).session_id

            async def first_late() -> FrameResponse:
                await asyncio.sleep(1.5)
                return await client.track(sid, tud_jpegs[0], frame_index=1)

            first = asyncio.create_task(first_late())
            second = await _in_turn(client, sid, tud_jpegs[1], 2, first)
            with pytest.raises(ServiceError) as refused:
                await _in_turn(client, sid, tud_jpegs[3], 4, None)
            await client.delete_session(sid)
            return await first, second, refused.value

    first, second, refused = asyncio.run(run())
    assert_same_run([first, second], expected)
    assert refused.status == 409 and refused.body is not None and refused.body.expected_frame_index == 3
