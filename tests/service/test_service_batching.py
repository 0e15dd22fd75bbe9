"""Cross-session batching: 8 concurrent sessions share forward passes and get the sequential results; the worker
waits to fill a batch only for sessions that are sending frames, not for idle ones."""

from __future__ import annotations

import threading
import time

import numpy as np

from api_schemas import FrameResponse, ResultFormat, SessionOptions
from gsdt_core.pipeline import Engine, StreamOptions
from service.client import StreamClient, TrackingClient
from service.engine import state_factory
from service.sessions import ACTIVE_WINDOW_S, SessionManager

from service_helpers import LiveServer, assert_same_run, metrics, run_in_process


def test_eight_concurrent_sessions_are_batched_and_match_sequential_runs(
    make_server: object, engine: Engine, tud_images: list[np.ndarray], mot_images: list[np.ndarray]
) -> None:
    sequences = [
        tud_images[0:4],
        tud_images[1:5],
        tud_images[2:6],
        tud_images[4:8],
        mot_images,
        tud_images[::-1][:4],
        mot_images[::-1],
        tud_images[::2],
    ]
    fps = [25.0, 25.0, 25.0, 25.0, 14.0, 25.0, 14.0, 12.5]
    expected = [run_in_process(engine, s, StreamOptions(fps=f)) for s, f in zip(sequences, fps, strict=True)]
    live: LiveServer = make_server(max_batch=8, max_batch_wait_ms=1000)  # type: ignore[operator]
    with TrackingClient(live.url) as client:
        sids = [client.create_session(SessionOptions(fps=f)).session_id for f in fps]
    got: list[list[FrameResponse]] = [[] for _ in sequences]
    errors: list[BaseException] = []
    barrier = threading.Barrier(len(sequences))

    def over_rest(i: int) -> None:
        with TrackingClient(live.url) as c:
            barrier.wait()
            for index, image in enumerate(sequences[i], start=1):
                got[i].append(c.track(sids[i], image, frame_index=index))

    def over_ws(i: int) -> None:
        with StreamClient.connect(live.url, sids[i], fmt=ResultFormat.MSGPACK) as stream:
            barrier.wait()
            for image in sequences[i]:
                stream.send(image)
                message = stream.recv(120)
                assert isinstance(message, FrameResponse), message
                got[i].append(message)

    def run(i: int) -> None:
        try:
            (over_ws if i % 2 else over_rest)(i)
        except BaseException as exc:  # noqa: BLE001 - a thread's failure, reported below
            errors.append(exc)
            barrier.abort()

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(sequences))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    for i in range(len(sequences)):
        assert [r.frame_index for r in got[i]] == [1, 2, 3, 4]
        assert_same_run(got[i], expected[i])
    sizes = [r.batch_size for results in got for r in results]
    assert max(sizes) > 1
    counts = metrics(live.url)
    frames = len(sizes)
    assert counts['gsdt_frames_total{transport="rest"}'] + counts['gsdt_frames_total{transport="ws"}'] == frames
    assert counts["gsdt_batch_size_sum"] == frames
    assert counts["gsdt_batches_total"] < frames
    assert counts['gsdt_batch_size_bucket{le="1.0"}'] < counts["gsdt_batches_total"]


def test_an_idle_session_does_not_hold_back_the_frames_of_an_active_one(
        make_server: object, tud_images: list[np.ndarray]) -> None:
    """The worker waits (here up to a whole second) for a second frame only while another session is active: with
    three idle sessions beside one stream, every frame of that stream goes through at once, alone. Counting every
    live session as a stream made each frame wait out the whole second."""
    live: LiveServer = make_server(max_batch=2, max_batch_wait_ms=1000)  # type: ignore[operator]
    with TrackingClient(live.url) as client:
        idle = [client.create_session(SessionOptions()).session_id for _ in range(3)]
        time.sleep(ACTIVE_WINDOW_S + 0.2)  # a session is active for a while after it was made
        sid = client.create_session(SessionOptions()).session_id
        results = [client.track(sid, image, frame_index=i) for i, image in enumerate(tud_images[:3], start=1)]
        assert [r.batch_size for r in results] == [1, 1, 1]
        queued = [r.timings_ms["queue"] for r in results]
        assert max(queued) < 1000, queued  # not the batch's whole wait
        for other in idle:
            client.delete_session(other)


def test_active_sessions_are_the_ones_with_a_recent_frame_or_a_request_in_flight(engine: Engine) -> None:
    now = [100.0]
    sessions = SessionManager(8, 300.0, state_factory(engine), clock=lambda: now[0])
    a, b, c = (sessions.create(SessionOptions(), "tenant") for _ in range(3))
    assert sessions.active_count() == 3  # just made
    now[0] += ACTIVE_WINDOW_S + 0.5
    assert sessions.active_count() == 0 and sessions.live_count() == 3
    sessions.touch(a)  # a frame of a
    with b.request():  # a REST request of b in flight (uploading, decoding, waiting for its turn)
        assert sessions.active_count() == 2
    assert sessions.active_count() == 1
    now[0] += ACTIVE_WINDOW_S + 0.5
    assert sessions.active_count() == 0
    assert c.last_activity < now[0]
