"""The int8 backbone's input looked up from the frame's bytes (gsdt_core.fastpath.quantized_input): on real frames
the same quint8 values as the float path (scale, normalise, quantize) to the bit, at every letterbox shape; the
backbone's and the engine's outputs are unchanged; wrong buffers and foreign quantizations are refused."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gsdt_core.fastpath.build import letterbox_into
from gsdt_core.fastpath.quantized_input import QuantizedInput
from gsdt_core.letterbox import prepare_frame
from gsdt_core.pipeline import Engine, StreamOptions
from gsdt_core.quantization import Int8BackboneByShape, Int8MobileNetV2, default_calibration_path
from gsdt_core.weights import DEFAULT_WEIGHTS


@pytest.fixture(scope="module")
def int8_engine() -> Engine:
    return Engine.load(precision="int8", calibration=default_calibration_path(DEFAULT_WEIGHTS))


@pytest.fixture(scope="module")
def backbone(int8_engine: Engine) -> Int8BackboneByShape:
    net = int8_engine.network().backbone
    assert isinstance(net, Int8BackboneByShape) and net.input_quantizer is not None
    return net


def _float_input(frame: np.ndarray, width: int, height: int) -> torch.Tensor:
    host = np.empty((1, height, width, 3), dtype=np.float32)
    letterbox_into(frame, host[0])
    return torch.from_numpy(host).permute(0, 3, 1, 2)  # [1, 3, H, W] channels-last, RGB in [0, 1]


# (frame crop, input size): resized with no padding, padded above and below, padded at the sides, shrunk
# and padded, and unchanged
SHAPES = [
    ((slice(None), slice(None)), (768, 576)),
    ((slice(None), slice(None)), (640, 640)),
    ((slice(0, 480), slice(100, 400)), (512, 384)),
    ((slice(40, 330), slice(0, 640)), (384, 288)),
    ((slice(None), slice(None)), (640, 480)),
]


@pytest.mark.parametrize(("crop", "size"), SHAPES, ids=[f"{w}x{h}-{i}" for i, (_, (w, h)) in enumerate(SHAPES)])
def test_the_table_gives_the_float_paths_quantized_input_and_output(
        frames: list[np.ndarray], backbone: Int8BackboneByShape,
        crop: tuple[slice, slice], size: tuple[int, int]) -> None:
    width, height = size
    table = backbone.input_quantizer
    assert table is not None
    for frame in (np.ascontiguousarray(f[crop]) for f in frames[:3]):
        floats = _float_input(frame, width, height)
        module = backbone.copy_for(tuple(floats.shape))
        assert isinstance(module, Int8MobileNetV2)
        want = module.quantize_input(floats)  # the graph's own first step
        raw = np.full((1, height, width, 3), 7, dtype=np.uint8)
        lb = table.letterbox_into(frame, raw[0])
        assert lb == letterbox_into(frame, np.empty((height, width, 3), dtype=np.float32))
        got = table.tensor(raw)
        assert got.dtype == torch.quint8 and got.shape == want.shape
        assert got.is_contiguous(memory_format=torch.channels_last)
        assert (got.q_scale(), got.q_zero_point()) == (want.q_scale(), want.q_zero_point())
        assert torch.equal(got.int_repr(), want.int_repr())
        # resized ahead (a decode thread's PreparedFrame): the same bytes
        again = np.zeros_like(raw)
        table.letterbox_into(prepare_frame(frame, width, height), again[0])
        np.testing.assert_array_equal(again, raw)
        with torch.inference_mode():
            assert torch.equal(backbone(got), backbone(floats))


def test_the_engine_steps_the_same_with_and_without_the_table(frames: list[np.ndarray], int8_engine: Engine,
                                                              backbone: Int8BackboneByShape) -> None:
    """A stream over real frames: the same tracks, boxes and scores to the bit, the float path's or the table's."""
    table = backbone.input_quantizer
    outputs = []
    try:
        for quantizer in (None, table):
            backbone.input_quantizer = quantizer
            state = int8_engine.new_stream(StreamOptions(fps=25, input_size=(640, 480)))
            outputs.append([[(t.track_id, tuple(t.box), t.score) for t in int8_engine.step(state, f).tracks]
                            for f in frames[:6]])
    finally:
        backbone.input_quantizer = table
    assert outputs[0] == outputs[1]
    assert sum(len(tracks) for tracks in outputs[1]) > 0


def test_bad_buffers_and_foreign_quantizations_are_refused(frames: list[np.ndarray],
                                                           backbone: Int8BackboneByShape) -> None:
    table = backbone.input_quantizer
    assert table is not None
    with pytest.raises(ValueError, match=r"expected a \[th, tw, 3\] uint8 buffer, got float32"):
        table.letterbox_into(frames[0], np.empty((480, 640, 3), dtype=np.float32))
    with pytest.raises(ValueError, match=r"expected a \[B, H, W, 3\] uint8 batch, got uint8 \(480, 640, 3\)"):
        table.tensor(np.empty((480, 640, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="prepared for a 320x256 input, the network takes 640x480"):
        table.letterbox_into(dataclasses.replace(prepare_frame(frames[0], 320, 256), original=None),
                             np.empty((480, 640, 3), dtype=np.uint8))
    module = backbone.copy_for((1, 3, 480, 640))
    assert isinstance(module, Int8MobileNetV2)
    foreign = QuantizedInput(table.table, table.pad, table.scale * 2, table.zero_point)
    raw = np.empty((1, 480, 640, 3), dtype=np.uint8)
    foreign.letterbox_into(frames[0], raw[0])
    with pytest.raises(ValueError, match="expected a quint8 input at scale"):
        module(foreign.tensor(raw))
    with pytest.raises(ValueError, match="the input quantization gave scale"):
        QuantizedInput.from_float_path(module.quantize_input, table.scale * 2, table.zero_point)
