"""A stream belongs to the model that made it: its tracks' embeddings and tracklet features are that network's.
Engine.model_fingerprint names the weights, StreamState.model records it (and its snapshot carries it), a step of
another model's stream is refused, and Engine.carry_on continues such a stream with new tracks, ids going on."""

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


def _engine(seed: int, retrained: bool = False) -> Engine:
    """engine_helpers.detecting_engine; ``retrained``: its identity heads changed, so another model that finds
    the same people."""
    engine = detecting_engine(seed, name="test-identity")
    if retrained:
        with torch.no_grad():
            for heads in engine.model.heads:
                heads.id[2].weight.mul_(-1.0)
    return engine


@pytest.fixture(scope="module")
def images() -> list[np.ndarray]:
    return [cv2.imread(str(p)) for p in FRAMES[:4]]


def _options() -> StreamOptions:
    return StreamOptions(fps=14.0, det_thresh=0.1)


def test_the_fingerprint_names_the_weights_not_the_engine() -> None:
    a, same, other = _engine(3), _engine(3), _engine(3, retrained=True)
    assert len(a.model_fingerprint) == 64 and a.model_fingerprint == same.model_fingerprint
    assert other.model_fingerprint != a.model_fingerprint
    assert a.new_stream().model == a.model_fingerprint
    before = same.model_fingerprint
    with torch.no_grad():
        same.model.heads[0].hm[2].bias.add_(0.01)
    same.refresh()  # weights changed in place (as training's validation does): a new fingerprint
    assert same.model_fingerprint != before


def test_a_snapshot_keeps_its_model_and_an_old_one_has_none(images: list[np.ndarray]) -> None:
    engine = _engine(3)
    state = engine.new_stream(_options())
    engine.step(state, images[0])
    restored = StreamState.from_bytes(state.to_bytes())
    assert restored.model == engine.model_fingerprint
    blob = msgpack.unpackb(state.to_bytes(), raw=False)
    del blob["model"]  # a snapshot written before the field existed
    old = StreamState.from_bytes(msgpack.packb(blob, use_bin_type=True))
    assert old.model is None
    assert engine.step(old, images[1]).frame_index == 2  # unknown: carried on as before
    blob["model"] = 7
    with pytest.raises(ValueError, match="model fingerprint as a string, got 7"):
        StreamState.from_bytes(msgpack.packb(blob, use_bin_type=True))


def test_another_models_stream_is_refused_then_carried_on_with_new_ids(images: list[np.ndarray]) -> None:
    made_by, runs_on = _engine(3), _engine(3, retrained=True)
    state = made_by.new_stream(_options())
    for image in images[:3]:
        made_by.step(state, image)
    assert state.num_live_tracks > 0
    ids_before = {t.track_id for t in made_by.step(StreamState.from_bytes(state.to_bytes()), images[3]).tracks}
    moved = StreamState.from_bytes(state.to_bytes())
    with pytest.raises(ValueError, match=r"cannot run on model .*Engine.carry_on"):
        runs_on.step(moved, images[3])
    assert moved.frame_index == 3 and moved.num_live_tracks == state.num_live_tracks  # refused: untouched
    carried = runs_on.carry_on(moved, _options())
    assert carried.model == runs_on.model_fingerprint and carried.num_live_tracks == 0
    assert carried.frame_index == 3 and carried.options == runs_on.new_stream(_options()).options
    result = runs_on.step(carried, images[3])
    assert result.frame_index == 4
    later = runs_on.step(carried, images[3])  # a second frame confirms new tracks
    ids_after = {t.track_id for t in later.tracks}
    assert ids_after and min(ids_after) >= state.tracker.next_track_id > max(ids_before | {0})
