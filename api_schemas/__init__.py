"""Wire models of the GSDT tracking service (pydantic + msgpack only).

Import these from any application that talks to the service; they carry no torch, numpy or web framework.
"""

from api_schemas.codec import (
    JSON_MEDIA_TYPE,
    MSGPACK_MEDIA_TYPE,
    MsgpackDecodeError,
    pack,
    to_json,
    to_msgpack,
    unpack,
)
from api_schemas.counters import Anchor, CounterCounts, CounterIn, CounterKind, CountEvent, CountEventOut
from api_schemas.enums import ChannelOrder, ErrorKind, OnFull, ResultFormat, StreamMessageType, TrackState
from api_schemas.errors import ErrorBody
from api_schemas.frames import Box, FrameEnvelope, FrameResponse, FrameSizeChange, ModelChange, TrackOut
from api_schemas.health import Health, Readiness, StoreStatus
from api_schemas.model import ModelInfo
from api_schemas.sessions import SessionInfo, SessionList, SessionOptions, SessionUpdate
from api_schemas.stream import EndControl, StreamEnd, StreamError

__all__ = [
    "Anchor",
    "CountEvent",
    "CountEventOut",
    "CounterCounts",
    "CounterIn",
    "CounterKind",
    "JSON_MEDIA_TYPE",
    "MSGPACK_MEDIA_TYPE",
    "Box",
    "ChannelOrder",
    "EndControl",
    "ErrorBody",
    "ErrorKind",
    "FrameEnvelope",
    "FrameResponse",
    "FrameSizeChange",
    "ModelChange",
    "ModelInfo",
    "Health",
    "MsgpackDecodeError",
    "OnFull",
    "Readiness",
    "StoreStatus",
    "ResultFormat",
    "SessionInfo",
    "SessionList",
    "SessionOptions",
    "SessionUpdate",
    "StreamEnd",
    "StreamError",
    "StreamMessageType",
    "TrackOut",
    "TrackState",
    "pack",
    "to_json",
    "to_msgpack",
    "unpack",
]
