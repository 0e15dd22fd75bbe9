"""msgpack and JSON encoding of the API models."""

from __future__ import annotations

import json
from typing import Any

import msgpack
from pydantic import BaseModel

JSON_MEDIA_TYPE = "application/json"
MSGPACK_MEDIA_TYPE = "application/msgpack"
MSGPACK_MEDIA_TYPES = frozenset({"application/msgpack", "application/x-msgpack", "application/vnd.msgpack"})


def media_type(content_type: str | None) -> str:
    """A Content-Type's (or one Accept entry's) media type: ``'Image/JPEG; q=1'`` -> ``'image/jpeg'``; missing ->
    ``''``."""
    return (content_type or "").split(";", 1)[0].strip().lower()


class MsgpackDecodeError(ValueError):
    """The bytes are not one well-formed msgpack object."""


def to_msgpack(model: BaseModel) -> bytes:
    """Encode a response model (JSON-compatible values) as msgpack."""
    return msgpack.packb(model.model_dump(mode="json"), use_bin_type=True)


def to_json(model: BaseModel) -> bytes:
    return model.model_dump_json().encode()


def pack(data: Any) -> bytes:
    """Encode plain data (bytes stay binary) as msgpack."""
    return msgpack.packb(data, use_bin_type=True)


def unpack(data: bytes, max_bytes: int | None = None) -> Any:
    """Decode exactly one msgpack object, raising :class:`MsgpackDecodeError` with the reason."""
    limit = max_bytes if max_bytes is not None else len(data)
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_bin_len=limit,
            max_str_len=limit,
            max_array_len=limit,
            max_map_len=limit,
        )
    except msgpack.ExtraData as exc:
        raise MsgpackDecodeError("expected one msgpack object, found trailing bytes") from exc
    except msgpack.FormatError as exc:  # raised without a message
        raise MsgpackDecodeError("not valid msgpack: a byte that msgpack never uses (e.g. 0xc1)") from exc
    except msgpack.StackError as exc:  # raised without a message
        raise MsgpackDecodeError("not valid msgpack: nested too deeply") from exc
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise MsgpackDecodeError(f"not valid msgpack: {exc or type(exc).__name__}") from exc


def parse_json(data: bytes | str) -> Any:
    return json.loads(data)
