"""The full per-stream step (letterbox -> backbone -> graph -> GNN -> heads -> decode -> associate -> cache) on
real frames, with a small randomly initialised network (a low detection threshold gives it detections)."""

from __future__ import annotations

from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest
import torch
from engine_helpers import detecting_engine

from gsdt_core.pipeline import Engine, StreamOptions, StreamState

FRAMES = sorted((Path(__file__).resolve().parents[1] / "data" / "MOT17-05-FRCNN" / "img1").glob("*.jpg"))


@pytest.fixture(scope="module")
def engine() -> Engine:
    return detecting_engine(seed=3)


@pytest.fixture(scope="module")
def images() -> list[np.ndarray]:
    assert len(FRAMES) >= 5
    return [cv2.imread(str(p)) for p in FRAMES[:5]]


def _options() -> StreamOptions:
    return StreamOptions(fps=14.0, det_thresh=0.1)


def _run(engine: Engine, state: StreamState, images: list[np.ndarray]) -> list[list[tuple]]:
    out = []
    for img in images:
        r = engine.step(state, img)
        out.append([(t.track_id, t.state, tuple(round(v, 3) for v in t.box)) for t in r.tracks])
    return out


def _assert_same_tracks(got: list[list[tuple]], want: list[list[tuple]]) -> None:
    """Same ids and states frame by frame, boxes equal to 0.01 px (batching changes float rounding only)."""
    assert len(got) == len(want)
    for frame, (g, w) in enumerate(zip(got, want, strict=True)):
        assert [t[:2] for t in g] == [t[:2] for t in w], f"frame {frame}: different tracks"
        np.testing.assert_allclose(np.array([t[2] for t in g]).reshape(-1, 4),
                                   np.array([t[2] for t in w]).reshape(-1, 4), atol=0.01)


def test_step_runs_end_to_end_and_caches_tracklet_nodes(engine: Engine, images: list[np.ndarray]) -> None:
    state = engine.new_stream(_options())
    assert state.frame_index == 0 and len(state.node_ids) == 0
    first = engine.step(state, images[0])
    assert first.frame_index == 1
    assert first.tracks, "the first frame starts tracks from detections alone"
    h, w = images[0].shape[:2]
    for t in first.tracks:
        x1, y1, x2, y2 = t.box
        assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h and t.state == "tracked"
    # The matched tracks become next frame's graph nodes: one C-dim RoIAlign crop each.
    assert len(state.node_ids) > 0
    assert state.node_features.shape == (len(state.node_ids), engine.model.channels)
    assert torch.isfinite(state.node_features).all() and state.node_features.abs().sum() > 0
    second = engine.step(state, images[1])
    assert second.frame_index == 2
    assert {"backbone", "gnn_heads", "decode", "association", "total"} <= set(second.timings_ms)
    ids = [t.track_id for t in second.tracks]
    assert len(ids) == len(set(ids))


def test_tracklet_nodes_change_the_network_output(engine: Engine, images: list[np.ndarray]) -> None:
    # Frame 2 with frame 1's tracklets vs frame 2 as a first frame: the GNN layers see different graphs.
    a = engine.new_stream(_options())
    engine.step(a, images[0])
    with_nodes = engine.step(a, images[1])
    b = engine.new_stream(_options())
    alone = engine.step(b, images[1])
    boxes_a = sorted(t.box for t in with_nodes.tracks)
    boxes_b = sorted(t.box for t in alone.tracks)
    assert boxes_a != boxes_b


def test_batched_streams_equal_sequential_and_state_round_trips(engine: Engine, images: list[np.ndarray]) -> None:
    seq = _run(engine, engine.new_stream(_options()), images)
    rev = _run(engine, engine.new_stream(_options()), images[::-1])
    s1, s2 = engine.new_stream(_options()), engine.new_stream(_options())
    batched1, batched2 = [], []
    for fa, fb in zip(images, images[::-1], strict=True):
        r1, r2 = engine.step_batch([s1, s2], [fa, fb])
        batched1.append([(t.track_id, t.state, tuple(round(v, 3) for v in t.box)) for t in r1.tracks])
        batched2.append([(t.track_id, t.state, tuple(round(v, 3) for v in t.box)) for t in r2.tracks])
    _assert_same_tracks(batched1, seq)
    _assert_same_tracks(batched2, rev)
    # Serialise mid-stream, restore, continue: identical outputs.
    s = engine.new_stream(_options())
    _run(engine, s, images[:2])
    restored = StreamState.from_bytes(s.to_bytes())
    assert _run(engine, restored, images[2:]) == _run(engine, s, images[2:])


def test_a_state_that_does_not_fit_is_a_value_error_saying_what(engine: Engine, images: list[np.ndarray]) -> None:
    """A session store's snapshot may be damaged, or written by another version (a rolling upgrade or roll-back):
    restoring it says so as a ValueError, which the service answers as 'the stored session cannot be read',
    rather than a KeyError or TypeError from deep inside."""
    s = engine.new_stream(_options())
    _run(engine, s, images[:2])
    good = s.to_bytes()
    blob = msgpack.unpackb(good, raw=False)
    newer_options = {**blob, "options": {**blob["options"], "option_of_a_newer_version": 1}}
    cases = {
        "not one msgpack map": good[:-7],
        "not a serialised stream state": msgpack.packb([1, 2]),
        "no 'node_features' in it": msgpack.packb({k: v for k, v in blob.items() if k != "node_features"}),
        "TypeError: .*option_of_a_newer_version": msgpack.packb(newer_options),
        "tracker state": msgpack.packb({**blob, "tracker": b"\x80"}),
    }
    for message, data in cases.items():
        with pytest.raises(ValueError, match=message):
            StreamState.from_bytes(data)
    assert StreamState.from_bytes(good).frame_index == 2


def test_pre_gnn_layer_and_bad_inputs(engine: Engine, images: list[np.ndarray]) -> None:
    s = engine.new_stream(StreamOptions(fps=14.0, det_thresh=0.1, layer=0))
    assert engine.step(s, images[0]).frame_index == 1
    with pytest.raises(ValueError, match="layer must be in 0..2"):
        engine.new_stream(StreamOptions(layer=5))
    st = engine.new_stream(_options())
    with pytest.raises(ValueError, match="same stream"):
        engine.step_batch([st, st], [images[0], images[1]])
    with pytest.raises(ValueError, match="BGR uint8"):
        engine.step(st, images[0][:, :, 0])
    assert st.frame_index == 0  # a rejected frame leaves the stream as it was


def test_a_streams_own_input_size_tracks_as_an_engine_built_at_it(images: list[np.ndarray]) -> None:
    """``StreamOptions.input_size``: a stream at 512x384 on the bundled 768x576 engine gives the tracks of an
    engine loaded at 512x384, also when a stream at the engine's size shares its batches (one forward per size);
    the size survives a snapshot."""
    default = Engine.load(precision="fp32")
    at_512 = Engine.load(precision="fp32", input_size=(512, 384))
    small, same = default.new_stream(StreamOptions(input_size=(512, 384))), default.new_stream()
    ref_small, ref_same = at_512.new_stream(), default.new_stream()
    counted = 0
    for image in images[:6]:
        got_small, got_same = default.step_batch([small, same], [image, image])
        want_small, want_same = at_512.step(ref_small, image), default.step(ref_same, image)
        assert [(t.track_id, t.box) for t in got_small.tracks] == [(t.track_id, t.box) for t in want_small.tracks]
        assert [(t.track_id, t.box) for t in got_same.tracks] == [(t.track_id, t.box) for t in want_same.tracks]
        counted += len(got_small.tracks)
    assert counted > 0
    assert StreamState.from_bytes(small.to_bytes()).options.input_size == (512, 384)
    prepared = default.prepare(images[0], (512, 384))
    assert default.step(default.new_stream(StreamOptions(input_size=(512, 384))), prepared).frame_index == 1


@pytest.mark.parametrize("size", [(500, 384), (32, 32), (640,), (640.0, 480), (4096, 2048)])
def test_an_input_size_the_network_cannot_take_is_refused(size: tuple) -> None:
    with pytest.raises(ValueError, match="input_size must be .width, height., each a multiple of 32 in 64..2048"):
        StreamOptions(input_size=size)
