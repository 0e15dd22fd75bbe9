"""The GraphDef reader decodes hand-encoded protobuf bytes exactly and refuses what is not a GraphDef."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from gsdt_core.training.tf_graphdef import DT_FLOAT, DT_INT32, FrozenGraph, GraphDefError, decode_tensor


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte = n & 0x7F
        n >>= 7
        if n:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _field(number: int, payload: bytes | int, wire: int = 2) -> bytes:
    key = _varint(number << 3 | wire)
    if wire == 0:
        assert isinstance(payload, int)
        return key + _varint(payload)
    assert isinstance(payload, bytes)
    return key + (_varint(len(payload)) + payload if wire == 2 else payload)


def _shape(dims: tuple[int, ...]) -> bytes:
    return b"".join(_field(2, _field(1, d, wire=0)) for d in dims)


def _tensor(dtype: int, dims: tuple[int, ...], content: bytes = b"", floats: list[float] | None = None) -> bytes:
    body = _field(1, dtype, wire=0) + _field(2, _shape(dims))
    if content:
        body += _field(4, content)
    if floats is not None:
        body += _field(5, struct.pack(f"<{len(floats)}f", *floats))  # packed repeated float
    return body


def _const(name: str, tensor: bytes) -> bytes:
    attr = _field(1, b"value") + _field(2, _field(8, tensor))  # map entry: key, AttrValue{tensor}
    return _field(1, name.encode()) + _field(2, b"Const") + _field(5, attr)


def test_tensors_decode_with_their_shapes_from_content_packed_values_and_splats(tmp_path: Path) -> None:
    kernel = np.arange(2 * 3 * 4 * 5, dtype=np.float32).reshape(2, 3, 4, 5) / 7
    eps = _field(1, b"epsilon") + _field(2, _field(4, struct.pack("<f", 1e-3), wire=5))
    bn = _field(1, b"bn/FusedBatchNorm") + _field(2, b"FusedBatchNorm") + _field(3, b"conv/weights") + _field(5, eps)
    graph = (
        _field(1, _const("conv/weights", _tensor(DT_FLOAT, kernel.shape, kernel.tobytes())))
        + _field(1, _const("bias", _tensor(DT_FLOAT, (3,), floats=[0.5, -1.25, 3.0])))
        + _field(1, _const("fill", _tensor(DT_FLOAT, (2, 2), floats=[0.25])))
        + _field(1, _const("ints", _tensor(DT_INT32, (2,), np.array([300, -7], "<i4").tobytes())))
        + _field(1, bn)
    )
    path = tmp_path / "g.pb"
    path.write_bytes(graph)
    g = FrozenGraph.read(path)
    assert g.constant_names() == ["conv/weights", "bias", "fill", "ints"]
    np.testing.assert_array_equal(g.constant("conv/weights"), kernel)
    np.testing.assert_array_equal(g.constant("bias"), np.array([0.5, -1.25, 3.0], np.float32))
    np.testing.assert_array_equal(g.constant("fill"), np.full((2, 2), 0.25, np.float32))
    np.testing.assert_array_equal(g.constant("ints"), np.array([300, -7], np.int32))
    node = g.nodes["bn/FusedBatchNorm"]
    assert node.inputs == ("conv/weights",)
    assert node.attr_float("epsilon") == pytest.approx(1e-3)
    with pytest.raises(KeyError, match="Const node named 'bn/FusedBatchNorm'"):
        g.constant("bn/FusedBatchNorm")


def test_what_is_not_a_graphdef_is_refused_with_the_reason(tmp_path: Path) -> None:
    jpeg = tmp_path / "image.pb"
    jpeg.write_bytes(bytes.fromhex("ffd8ffe000104a46494600010100"))
    with pytest.raises(GraphDefError, match="not a TensorFlow GraphDef"):
        FrozenGraph.read(jpeg)
    empty = tmp_path / "empty.pb"
    empty.write_bytes(b"")
    with pytest.raises(GraphDefError, match="decoded none"):
        FrozenGraph.read(empty)
    with pytest.raises(GraphDefError, match="needs 6 values, the tensor holds 2"):
        decode_tensor(_tensor(DT_FLOAT, (2, 3), floats=[1.0, 2.0]))
    with pytest.raises(GraphDefError, match="dtype 7"):
        decode_tensor(_tensor(7, (1,), b"x"))
