"""Reads the constant tensors of a frozen TensorFlow graph (``GraphDef`` protobuf) without TensorFlow.

A frozen graph stores every weight as a ``Const`` node whose ``value`` attribute is a ``TensorProto``. This module
decodes just that much of the protobuf wire format (varints, length-delimited fields, fixed 32/64-bit fields) for
the messages involved: ``GraphDef.node`` -> ``NodeDef`` (name, op, inputs, attributes) -> ``AttrValue`` (tensor,
float, string) -> ``TensorProto`` (dtype, shape, ``tensor_content`` or the typed ``*_val`` lists). Field numbers
are those of TensorFlow's ``graph.proto``, ``node_def.proto``, ``attr_value.proto``, ``tensor.proto`` and
``tensor_shape.proto``. Only float32 and int32 tensors are decoded (what a detector's weights are).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# TensorFlow DataType enum values (types.proto) that weights use.
DT_FLOAT = 1
DT_INT32 = 3
_NUMPY_DTYPES: dict[int, np.dtype] = {DT_FLOAT: np.dtype("<f4"), DT_INT32: np.dtype("<i4")}

# Protobuf wire types.
_VARINT, _FIXED64, _BYTES, _FIXED32 = 0, 1, 2, 5


class GraphDefError(ValueError):
    """The bytes are not a GraphDef this reader understands (truncated, or not a protobuf at all)."""


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = 0
    shift = 0
    while True:
        if pos >= len(buf):
            raise GraphDefError(f"truncated varint at byte {pos} of {len(buf)}")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise GraphDefError(f"varint longer than 10 bytes at byte {pos}")


def _fields(buf: bytes) -> Iterator[tuple[int, int, int | bytes]]:
    """``(field number, wire type, value)`` of each field of one message: an int for varints, bytes otherwise."""
    pos = 0
    end = len(buf)
    while pos < end:
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        value: int | bytes
        if wire == _VARINT:
            value, pos = _varint(buf, pos)
        elif wire == _FIXED64:
            value, pos = buf[pos : pos + 8], pos + 8
        elif wire == _BYTES:
            length, pos = _varint(buf, pos)
            if pos + length > end:
                raise GraphDefError(f"field {number}: {length} bytes announced at byte {pos}, {end - pos} left")
            value, pos = buf[pos : pos + length], pos + length
        elif wire == _FIXED32:
            value, pos = buf[pos : pos + 4], pos + 4
        else:
            raise GraphDefError(f"field {number}: wire type {wire} is not one of 0, 1, 2, 5 (groups are not used)")
        if pos > end:
            raise GraphDefError(f"field {number} runs past the end of its message")
        yield number, wire, value


def _as_bytes(value: int | bytes, what: str) -> bytes:
    if not isinstance(value, bytes):
        raise GraphDefError(f"{what}: expected a length-delimited field, got a varint")
    return value


@dataclass(frozen=True)
class Node:
    """One ``NodeDef``: ``attrs`` maps an attribute name to its raw ``AttrValue`` bytes."""

    name: str
    op: str
    inputs: tuple[str, ...]
    attrs: dict[str, bytes] = field(repr=False)

    def attr_float(self, name: str) -> float | None:
        """The attribute's ``f`` (float) value, or None if it has none."""
        raw = self.attrs.get(name)
        if raw is None:
            return None
        for number, wire, value in _fields(raw):
            if number == 4 and wire == _FIXED32:
                return float(struct.unpack("<f", _as_bytes(value, "AttrValue.f"))[0])
        return None

    def attr_string(self, name: str) -> str | None:
        """The attribute's ``s`` (string) value, or None if it has none."""
        raw = self.attrs.get(name)
        if raw is None:
            return None
        for number, wire, value in _fields(raw):
            if number == 2 and wire == _BYTES:
                return _as_bytes(value, "AttrValue.s").decode("utf-8")
        return None


def _node(buf: bytes) -> Node:
    name = op = ""
    inputs: list[str] = []
    attrs: dict[str, bytes] = {}
    for number, _, value in _fields(buf):
        if number == 1:
            name = _as_bytes(value, "NodeDef.name").decode("utf-8")
        elif number == 2:
            op = _as_bytes(value, "NodeDef.op").decode("utf-8")
        elif number == 3:
            inputs.append(_as_bytes(value, "NodeDef.input").decode("utf-8"))
        elif number == 5:  # map<string, AttrValue> entry: key = 1, value = 2
            key = ""
            attr = b""
            for n2, _, v2 in _fields(_as_bytes(value, "NodeDef.attr")):
                if n2 == 1:
                    key = _as_bytes(v2, "attr key").decode("utf-8")
                elif n2 == 2:
                    attr = _as_bytes(v2, "attr value")
            attrs[key] = attr
    return Node(name, op, tuple(inputs), attrs)


def _shape(buf: bytes) -> tuple[int, ...]:
    dims: list[int] = []
    for number, _, value in _fields(buf):
        if number == 2:  # TensorShapeProto.dim
            size = 0
            for n2, _, v2 in _fields(_as_bytes(value, "TensorShapeProto.dim")):
                if n2 == 1 and isinstance(v2, int):
                    size = v2
            dims.append(size)
        elif number == 3 and value:  # unknown_rank
            raise GraphDefError("a constant tensor with unknown rank")
    return tuple(dims)


def _packed(values: list[int | bytes], wire_dtype: str, dtype: np.dtype) -> np.ndarray:
    """Repeated numeric field values, packed (one bytes blob) or not (one entry per element)."""
    parts: list[np.ndarray] = []
    for v in values:
        if isinstance(v, bytes):
            if wire_dtype == "varint":
                ints: list[int] = []
                pos = 0
                while pos < len(v):
                    x, pos = _varint(v, pos)
                    ints.append(x - (1 << 64) if x >= 1 << 63 else x)
                parts.append(np.asarray(ints, dtype=np.int64).astype(dtype))
            else:
                parts.append(np.frombuffer(v, dtype=dtype))
        else:
            parts.append(np.asarray([v - (1 << 64) if v >= 1 << 63 else v], dtype=np.int64).astype(dtype))
    return np.concatenate(parts) if parts else np.zeros(0, dtype)


def decode_tensor(buf: bytes, what: str = "tensor") -> np.ndarray:
    """A ``TensorProto``'s value as a numpy array of its shape (float32 or int32).

    Raises:
        GraphDefError: another dtype, or a value count that matches neither the shape nor a single splat value.
    """
    dtype_code = 0
    shape: tuple[int, ...] = ()
    content = b""
    floats: list[int | bytes] = []
    ints: list[int | bytes] = []
    for number, _, value in _fields(buf):
        if number == 1 and isinstance(value, int):
            dtype_code = value
        elif number == 2:
            shape = _shape(_as_bytes(value, "TensorProto.tensor_shape"))
        elif number == 4:
            content = _as_bytes(value, "TensorProto.tensor_content")
        elif number == 5:
            floats.append(value)
        elif number == 7:
            ints.append(value)
    if dtype_code not in _NUMPY_DTYPES:
        raise GraphDefError(f"{what}: dtype {dtype_code} is not float32 ({DT_FLOAT}) or int32 ({DT_INT32})")
    dtype = _NUMPY_DTYPES[dtype_code]
    count = int(np.prod(shape)) if shape else 1
    if content:
        flat = np.frombuffer(content, dtype=dtype)
    elif dtype_code == DT_FLOAT:
        flat = _packed(floats, "fixed32", dtype)
    else:
        flat = _packed(ints, "varint", dtype)
    if flat.size == 1 and count != 1:  # TensorFlow writes a constant fill as one value
        flat = np.full(count, flat[0], dtype=dtype)
    if flat.size != count:
        raise GraphDefError(f"{what}: shape {shape} needs {count} values, the tensor holds {flat.size}")
    return flat.reshape(shape).copy()


@dataclass(frozen=True)
class FrozenGraph:
    """The nodes of a frozen graph, by name, and its constant tensors decoded on demand."""

    nodes: dict[str, Node]

    @classmethod
    def read(cls, path: Path) -> FrozenGraph:
        """Parse ``path`` (a binary ``GraphDef``, e.g. ``frozen_inference_graph.pb``).

        Raises:
            FileNotFoundError: no such file.
            GraphDefError: not a GraphDef (no node decoded, or malformed bytes).
        """
        return cls.parse(Path(path).read_bytes(), str(path))

    @classmethod
    def parse(cls, data: bytes, what: str = "graph") -> FrozenGraph:
        """Parse the bytes of a binary ``GraphDef`` (``what`` names them in errors).

        Raises:
            GraphDefError: not a GraphDef (no node decoded, or malformed bytes).
        """
        nodes: dict[str, Node] = {}
        try:
            for number, _, value in _fields(data):
                if number == 1:
                    node = _node(_as_bytes(value, "GraphDef.node"))
                    nodes[node.name] = node
        except (GraphDefError, UnicodeDecodeError) as e:
            raise GraphDefError(f"{what}: not a TensorFlow GraphDef ({e})") from None
        if not nodes:
            raise GraphDefError(f"{what}: expected a TensorFlow GraphDef with nodes, decoded none")
        return cls(nodes)

    def constant(self, name: str) -> np.ndarray:
        """The value of the ``Const`` node ``name``.

        Raises:
            KeyError: no such node, or it is not a constant.
        """
        node = self.nodes.get(name)
        if node is None or node.op != "Const":
            raise KeyError(f"expected a Const node named {name!r} in the graph, found {node.op if node else 'none'}")
        for number, _, value in _fields(node.attrs.get("value", b"")):
            if number == 8:  # AttrValue.tensor
                return decode_tensor(_as_bytes(value, "AttrValue.tensor"), name)
        raise KeyError(f"the Const node {name!r} has no tensor value")

    def constant_names(self, prefix: str = "") -> list[str]:
        """Names of the ``Const`` nodes starting with ``prefix``, in graph order."""
        return [n for n, node in self.nodes.items() if node.op == "Const" and n.startswith(prefix)]
