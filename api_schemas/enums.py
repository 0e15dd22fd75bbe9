"""Enumerations shared by the service and its clients."""

from __future__ import annotations

from enum import Enum


class TrackState(str, Enum):
    """Life-cycle state of a returned track."""

    TRACKED = "tracked"
    TENTATIVE = "tentative"


class ResultFormat(str, Enum):
    """Encoding of results: JSON text or msgpack binary."""

    JSON = "json"
    MSGPACK = "msgpack"


class OnFull(str, Enum):
    """What a WebSocket stream does when a frame arrives and its queue is full (query ``on_full``)."""

    DROP = "drop"  # drop the oldest queued frame (reported in the next result's dropped_frames): live cameras
    WAIT = "wait"  # stop reading the socket until there is room (TCP back-pressure): files, every frame a result


class ChannelOrder(str, Enum):
    """Channel order of a raw 3- or 4-channel array sent in a msgpack envelope."""

    BGR = "bgr"
    RGB = "rgb"


class ErrorKind(str, Enum):
    """Machine-readable error codes carried by every error body and WebSocket error message."""

    UNAUTHORIZED = "unauthorized"
    SESSION_NOT_FOUND = "session_not_found"
    TOO_MANY_SESSIONS = "too_many_sessions"
    SESSION_QUOTA_EXCEEDED = "session_quota_exceeded"  # one API key holds its GSDT_MAX_SESSIONS_PER_KEY
    SESSION_BUSY = "session_busy"
    SESSION_CONFLICT = "session_conflict"  # another replica advanced the session: retry (it is loaded afresh)
    STORE_UNAVAILABLE = "store_unavailable"  # the session is not on this replica and the store does not answer
    FRAME_ORDER = "frame_order"
    UNSUPPORTED_MEDIA_TYPE = "unsupported_media_type"
    EMPTY_BODY = "empty_body"
    INVALID_IMAGE = "invalid_image"
    TRUNCATED_IMAGE = "truncated_image"
    IMAGE_TOO_LARGE = "image_too_large"
    IMAGE_TOO_SMALL = "image_too_small"
    MALFORMED_MSGPACK = "malformed_msgpack"
    INVALID_ENVELOPE = "invalid_envelope"
    INVALID_FORM = "invalid_form"  # a multipart/form-data frame that is malformed, has no image or other fields
    INVALID_REQUEST = "invalid_request"
    NOT_FOUND = "not_found"
    METHOD_NOT_ALLOWED = "method_not_allowed"
    CORS_REFUSED = "cors_refused"  # a browser's preflight from an origin, method or header GSDT_CORS_ORIGINS refuses
    MESSAGE_TOO_LARGE = "message_too_large"
    BAD_CONTROL_MESSAGE = "bad_control_message"
    CLIENT_DISCONNECTED = "client_disconnected"
    NOT_READY = "not_ready"
    SHUTTING_DOWN = "shutting_down"  # the replica is stopping: reconnect (elsewhere) and resume
    ENGINE_ERROR = "engine_error"
    INTERNAL = "internal"


class StreamMessageType(str, Enum):
    """The ``type`` field of WebSocket messages."""

    RESULT = "result"
    ERROR = "error"
    END = "end"
