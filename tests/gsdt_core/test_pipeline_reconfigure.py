"""Engine.reconfigure: a live stream's thresholds and counters changed between frames, its tracks, ids and frame
count going on; what a stream keeps for its life (fps, layer, input size) is refused, the stream unchanged."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from engine_helpers import detecting_engine

from gsdt_core.counting import CounterKind, CounterSpec
from gsdt_core.pipeline import Engine, StreamOptions, StreamState

FRAMES = sorted((Path(__file__).resolve().parents[1] / "data" / "MOT17-05-FRCNN" / "img1").glob("*.jpg"))


@pytest.fixture(scope="module")
def engine() -> Engine:
    return detecting_engine(3, name="test-reconfigure")


@pytest.fixture(scope="module")
def images() -> list[np.ndarray]:
    return [cv2.imread(str(p)) for p in FRAMES]


def test_new_thresholds_apply_from_the_next_frame_and_ids_go_on(engine: Engine, images: list[np.ndarray]) -> None:
    state = engine.new_stream(StreamOptions(fps=14.0, det_thresh=0.1))
    before = [engine.step(state, im) for im in images[:2]]
    scores = sorted(t.score for t in before[-1].tracks)
    assert len(scores) >= 4, "too few tracks for the test"
    cut = scores[len(scores) // 2]  # half of the tracks score below it
    engine.reconfigure(state, StreamOptions(fps=14.0, det_thresh=cut, high_thresh=cut, new_track_thresh=cut))
    assert (state.tracker.config.det_thresh, state.options.det_thresh) == (cut, cut)
    after = [engine.step(state, im) for im in images[2:]]
    assert [r.frame_index for r in after] == list(range(3, len(images) + 1))  # the frame count goes on
    assert all(t.score > cut for r in after for t in r.tracks)  # detections at or below it are dropped now
    kept = {t.track_id for t in before[-1].tracks} & {t.track_id for t in after[0].tracks}
    assert kept, "no track went on across the change"
    # unset thresholds are the model's again, as at creation
    engine.reconfigure(state, StreamOptions(fps=14.0))
    assert state.options.det_thresh == engine.tracker_defaults["det_thresh"]


def test_counters_changed_mid_stream(engine: Engine, images: list[np.ndarray]) -> None:
    keep = CounterSpec("keep", CounterKind.LINE, ((0.0, 240.0), (640.0, 240.0)), margin=0.0)
    moved = CounterSpec("moved", CounterKind.ZONE, ((0.0, 0.0), (320.0, 0.0), (320.0, 480.0), (0.0, 480.0)))
    state = engine.new_stream(StreamOptions(fps=14.0, det_thresh=0.1, counters=(keep, moved)))
    for im in images[:4]:
        engine.step(state, im)
    totals = {t.name: t for t in state.counters.totals()}
    elsewhere = CounterSpec("moved", CounterKind.ZONE, ((320.0, 0.0), (640.0, 0.0), (640.0, 480.0), (320.0, 480.0)))
    engine.reconfigure(state, StreamOptions(fps=14.0, det_thresh=0.1, counters=(keep, elsewhere)))
    now = {t.name: t for t in state.counters.totals()}
    assert (now["keep"].entered, now["keep"].exited) == (totals["keep"].entered, totals["keep"].exited)
    assert (now["moved"].entered, now["moved"].exited) == (0, 0)
    restored = StreamState.from_bytes(state.to_bytes())  # a snapshot after the change holds the new counters
    assert restored.options.counters == (keep, elsewhere)
    engine.reconfigure(state, StreamOptions(fps=14.0, det_thresh=0.1))
    assert len(state.counters) == 0 and engine.step(state, images[4]).counts == []


@pytest.mark.parametrize(("change", "message"), [
    ({"fps": 30.0}, "fps cannot change during a stream"),
    ({"layer": 1}, "layer cannot change during a stream"),
    ({"input_size": (320, 256)}, "input_size cannot change during a stream"),
    ({"top_k": 16}, "top_k cannot change during a stream"),
])
def test_what_a_stream_keeps_for_its_life_is_refused(engine: Engine, images: list[np.ndarray], change: dict,
                                                     message: str) -> None:
    state = engine.new_stream(StreamOptions(fps=14.0, det_thresh=0.1))
    engine.step(state, images[0])
    blob = state.to_bytes()
    with pytest.raises(ValueError, match=message):
        engine.reconfigure(state, StreamOptions(**{"fps": 14.0, "det_thresh": 0.5, **change}))
    assert state.to_bytes() == blob  # unchanged: not even the threshold
