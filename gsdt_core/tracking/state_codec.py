"""msgpack encoding of tracker state: plain maps, with numpy arrays as ``{dtype, shape, data}``.

Arrays keep their exact bytes, so a round trip is bit-exact. Only numeric dtypes are accepted.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

FORMAT_NAME = "gsdt.tracker"
FORMAT_VERSION = 1
_ALLOWED_DTYPES = frozenset({"<f4", "<f8", "<i4", "<i8"})


def pack_array(array: np.ndarray) -> dict[str, Any]:
    """``ndarray`` -> ``{"dtype": "<f8", "shape": [...], "data": bytes}`` (little-endian, C order)."""
    a = np.asarray(array)
    a = a.astype(a.dtype.newbyteorder("<"), copy=False)
    dtype = a.dtype.str
    if dtype not in _ALLOWED_DTYPES:
        raise ValueError(f"pack_array: expected one of {sorted(_ALLOWED_DTYPES)}, got dtype {dtype}")
    return {"dtype": dtype, "shape": list(a.shape), "data": np.ascontiguousarray(a).tobytes()}


def unpack_array(packed: Any, name: str = "array") -> np.ndarray:
    """Inverse of :func:`pack_array`; returns a writable array. ``name`` appears in error messages."""
    if not isinstance(packed, dict) or set(packed) != {"dtype", "shape", "data"}:
        raise ValueError(f"{name}: expected a map with keys dtype, shape, data, got {type(packed).__name__}"
                         + (f" with keys {sorted(packed)}" if isinstance(packed, dict) else ""))
    dtype, shape, data = packed["dtype"], packed["shape"], packed["data"]
    if dtype not in _ALLOWED_DTYPES:
        raise ValueError(f"{name}: expected dtype in {sorted(_ALLOWED_DTYPES)}, got {dtype!r}")
    if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise ValueError(f"{name}: expected shape as a list of non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise ValueError(f"{name}: expected data as bytes, got {type(data).__name__}")
    dt = np.dtype(dtype)
    expected = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if len(data) != expected:
        raise ValueError(f"{name}: shape {shape} of {dtype} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dt).reshape(shape).astype(dt.newbyteorder("="), copy=True)


def dumps(state: dict[str, Any]) -> bytes:
    """Wrap ``state`` with the format name and version and pack it with msgpack."""
    return msgpack.packb({"format": FORMAT_NAME, "version": FORMAT_VERSION, "state": state}, use_bin_type=True)


def loads(data: bytes) -> dict[str, Any]:
    """Unpack bytes written by :func:`dumps`; raises ``ValueError`` on anything else."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError(f"tracker state: expected bytes, got {type(data).__name__}")
    try:
        envelope = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise ValueError(
            f"tracker state: expected msgpack bytes from Tracker.to_bytes, could not unpack: {exc}"
        ) from exc
    if not isinstance(envelope, dict) or envelope.get("format") != FORMAT_NAME:
        got = envelope.get("format") if isinstance(envelope, dict) else type(envelope).__name__
        raise ValueError(f"tracker state: expected format {FORMAT_NAME!r}, got {got!r}")
    if envelope.get("version") != FORMAT_VERSION:
        raise ValueError(f"tracker state: expected version {FORMAT_VERSION}, got {envelope.get('version')!r}")
    state = envelope.get("state")
    if not isinstance(state, dict):
        raise ValueError(f"tracker state: expected a map under 'state', got {type(state).__name__}")
    return state
