"""Counters on an Engine's stream: every frame's counts and crossings are the counters' on the boxes it reports,
they survive a snapshot (StreamState.to_bytes) mid-run, and a stream's tracks reset (another frame size, another
model) keeps its totals."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from engine_helpers import detecting_engine

from gsdt_core.counting import CounterKind, CounterSpec, StreamCounters
from gsdt_core.pipeline import Engine, FrameResult, StreamOptions, StreamState

FRAMES = sorted((Path(__file__).resolve().parents[1] / "data" / "MOT17-05-FRCNN" / "img1").glob("*.jpg"))


@pytest.fixture(scope="module")
def engine() -> Engine:
    return detecting_engine(3, name="test-counters")


@pytest.fixture(scope="module")
def images() -> list[np.ndarray]:
    return [cv2.imread(str(p)) for p in FRAMES]


def _events(results: list[FrameResult]) -> list[list[tuple[str, int, str]]]:
    return [[(c.counter, c.track_id, c.event.value) for c in r.crossings] for r in results]


def _counters(engine: Engine, images: list[np.ndarray]) -> tuple[CounterSpec, ...]:
    """Vertical lines and a zone at the middle of the tracks' feet in a plain run: where this random network's
    tracks go is its own, the counters are put where they cross."""
    plain = [engine.step(s, im) for s in [engine.new_stream(StreamOptions(fps=14.0))] for im in images]
    xs = sorted((t.box[0] + t.box[2]) / 2 for r in plain for t in r.tracks)
    ys = sorted(t.box[3] for r in plain for t in r.tracks)
    assert len(xs) > 20, "the network tracked almost nothing"
    lines = tuple(CounterSpec(f"x{q}", CounterKind.LINE, ((xs[len(xs) * q // 4], -10.0),
                                                          (xs[len(xs) * q // 4], 1000.0)), margin=0.5)
                  for q in (1, 2, 3))
    y = ys[len(ys) // 2]
    zone = CounterSpec("lower", CounterKind.ZONE, ((-10.0, y), (700.0, y), (700.0, 500.0), (-10.0, 500.0)), margin=0.5)
    return (*lines, zone)


def test_frame_counts_are_the_counters_on_the_reported_boxes(engine: Engine, images: list[np.ndarray]) -> None:
    specs = _counters(engine, images)
    state = engine.new_stream(StreamOptions(fps=14.0, counters=specs))
    results = [engine.step(state, im) for im in images]
    replay = StreamCounters(specs, fps=14.0)
    seen: set[int] = set()  # ended tracks never come back: keeping them (a superset of the live) changes no count
    for r in results:
        seen |= {t.track_id for t in r.tracks}
        crossings = replay.update([(t.track_id, t.box) for t in r.tracks if t.state == "tracked"], seen)
        assert r.crossings == crossings
        assert r.counts == replay.totals()
    assert sum(len(e) for e in _events(results)) >= 3, "nothing was counted: the test would be void"
    assert [t.name for t in results[-1].counts] == ["x1", "x2", "x3", "lower"]
    assert results[-1].counts[3].inside is not None


def test_counts_survive_a_snapshot(engine: Engine, images: list[np.ndarray]) -> None:
    options = StreamOptions(fps=14.0, counters=_counters(engine, images))
    whole = engine.new_stream(options)
    expected = [engine.step(whole, im) for im in images]
    first = engine.new_stream(options)
    got = [engine.step(first, im) for im in images[:4]]
    restored = StreamState.from_bytes(first.to_bytes())
    assert restored.options.counters == options.counters
    got += [engine.step(restored, im) for im in images[4:]]
    assert _events(got) == _events(expected)
    assert got[-1].counts == expected[-1].counts


def test_tracks_reset_keeps_the_totals(engine: Engine, images: list[np.ndarray]) -> None:
    options = StreamOptions(fps=14.0, counters=_counters(engine, images))
    state = engine.new_stream(options)
    results = [engine.step(state, im) for im in images]
    before = [(t.entered, t.exited) for t in results[-1].counts]
    assert any(before), "nothing counted before the reset"
    state.forget_tracks()
    after = engine.step(state, images[0])
    assert [(t.entered, t.exited) for t in after.counts] == before  # a new track does not cross on its 1st frame
    moved = engine.carry_on(state)
    assert moved.counters is state.counters
    assert [(t.entered, t.exited) for t in engine.step(moved, images[0]).counts] == before


def test_a_snapshot_without_counters_reads_as_none() -> None:
    state = StreamState.from_bytes(detecting_engine(3, name="test-counters").new_stream().to_bytes())
    assert state.options.counters == () and len(state.counters) == 0
