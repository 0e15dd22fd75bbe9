"""The inference worker on its own: distinct sessions per batch, order kept, clean stop."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from gsdt_core.pipeline import Engine, StreamOptions
from service.worker import InferenceWorker, WorkerState, WorkerStopped

from service_helpers import GatedEngine, assert_same_tracks, run_in_process


def test_never_two_frames_of_one_session_in_a_batch(engine: Engine, tud_images: list[np.ndarray]) -> None:
    gated = GatedEngine(engine)
    worker = InferenceWorker(gated, max_batch=8, max_wait_s=0.0)
    states = {name: engine.new_stream(StreamOptions()) for name in "abc"}

    async def scenario() -> dict[str, list[object]]:
        gated.gate.clear()
        worker.start()
        first = worker.submit("a", states["a"], tud_images[0])
        await asyncio.to_thread(gated.entered.wait, 60)
        queued = [
            ("a", worker.submit("a", states["a"], tud_images[1])),
            ("b", worker.submit("b", states["b"], tud_images[0])),
            ("a", worker.submit("a", states["a"], tud_images[2])),
            ("c", worker.submit("c", states["c"], tud_images[0])),
        ]
        assert worker.queue_depth() == 4
        gated.gate.set()
        out: dict[str, list[object]] = {"a": [await first], "b": [], "c": []}
        for name, future in queued:
            out[name].append(await future)
        return out

    try:
        outputs = asyncio.run(scenario())
    finally:
        worker.stop()
    assert gated.batch_sizes == [1, 3, 1]  # [a1], [a2, b1, c1], [a3]
    assert [o.batch_size for o in outputs["a"]] == [1, 3, 1]  # type: ignore[attr-defined]
    expected = run_in_process(engine, tud_images[:3])
    for got, want in zip(outputs["a"], expected, strict=True):
        assert got.result.frame_index == want.frame_index  # type: ignore[attr-defined]
        assert_same_tracks(got.result.tracks, want.tracks)  # type: ignore[attr-defined]
    assert_same_tracks(outputs["b"][0].result.tracks, expected[0].tracks)  # type: ignore[attr-defined]
    assert worker.state is WorkerState.STOPPED


def test_stop_fails_queued_frames_and_refuses_new_ones(engine: Engine, tud_images: list[np.ndarray]) -> None:
    gated = GatedEngine(engine)
    worker = InferenceWorker(gated, max_batch=1, max_wait_s=0.0)
    a, b = engine.new_stream(StreamOptions()), engine.new_stream(StreamOptions())

    async def scenario() -> None:
        gated.gate.clear()
        worker.start()
        running = worker.submit("a", a, tud_images[0])
        await asyncio.to_thread(gated.entered.wait, 60)
        waiting = worker.submit("b", b, tud_images[0])
        stopper = asyncio.create_task(asyncio.to_thread(worker.stop))
        while worker.state is not WorkerState.STOPPING:
            await asyncio.sleep(0.01)
        gated.gate.set()
        await stopper
        assert (await running).result.frame_index == 1
        with pytest.raises(WorkerStopped):
            await waiting
        with pytest.raises(WorkerStopped):
            worker.submit("a", a, tud_images[1])

    asyncio.run(scenario())
    assert b.frame_index == 0 and a.frame_index == 1
