"""Cross-session batching: 8 concurrent sessions share forward passes and get the sequential results."""

from __future__ import annotations

import threading

import numpy as np

from api_schemas import FrameResponse, ResultFormat, SessionOptions
from gsdt_core.pipeline import Engine, StreamOptions
from service.client import StreamClient, TrackingClient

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
