"""Turning request bodies and WebSocket messages into BGR uint8 images, within limits.

Everything here is CPU work meant for the decode thread pool, never for the event loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

import cv2
import numpy as np
from pydantic import ValidationError

from api_schemas import ChannelOrder, ErrorKind, FrameEnvelope, MsgpackDecodeError, unpack
from api_schemas.codec import MSGPACK_MEDIA_TYPES, media_type
from api_schemas.images import ImageFormat, sniff
from service.errors import ApiError
from service.forms import FORM_MEDIA_TYPE, FormFrame, form_boundary, parse_form
from service.settings import ENVELOPE_OVERHEAD

if TYPE_CHECKING:
    from gsdt_core.letterbox import PreparedFrame

PNG_IEND = b"IEND\xaeB`\x82"
JPEG_EOI = b"\xff\xd9"
# SOFn markers carry the frame size; C4 (DHT), C8 (JPG) and CC (DAC) share the range but are not SOFs.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


class BodyKind(str, Enum):
    """What a body or binary message holds."""

    ENCODED_IMAGE = "encoded_image"
    ENVELOPE = "envelope"
    FORM = "form"  # multipart/form-data: an upload of the image file (service.forms)


@dataclass(frozen=True)
class BodyType:
    """What a request's Content-Type says its body is: the kind, the image format it declares (encoded images),
    and the whole header (a form's boundary is one of its parameters)."""

    kind: BodyKind
    declared: ImageFormat | None = None
    content_type: str = ""


IMAGE_MEDIA_TYPES = [f.value for f in ImageFormat]
ACCEPTED_CONTENT_TYPES = [*IMAGE_MEDIA_TYPES, "application/msgpack", FORM_MEDIA_TYPE]
_IMAGE_TYPES = {**{f.value: f for f in ImageFormat}, "image/jpg": ImageFormat.JPEG}


@dataclass(frozen=True)
class ImageLimits:
    max_bytes: int
    max_pixels: int
    min_side: int = 1  # width and height at least this (GSDT_MIN_IMAGE_SIDE)


@dataclass(frozen=True)
class DecodedFrame:
    """A frame ready for the tracker.

    ``prepared``: the frame already resized for the network (``Engine.prepare``, on the decode thread), which the
    engine then steps on instead of ``image``; ``prepare_ms`` the time that took.
    """

    image: np.ndarray  # BGR uint8 [H, W, 3], C-contiguous
    frame_index: int | None
    timestamp: float | None
    decode_ms: float
    prepared: PreparedFrame | None = None
    prepare_ms: float = 0.0

    @property
    def network_input(self) -> np.ndarray | PreparedFrame:
        return self.image if self.prepared is None else self.prepared


def classify_content_type(content_type: str | None) -> BodyType:
    """Map a request Content-Type to what the body should hold, or raise 415."""
    mtype = media_type(content_type)
    if mtype in _IMAGE_TYPES:
        return BodyType(BodyKind.ENCODED_IMAGE, _IMAGE_TYPES[mtype])
    if mtype in MSGPACK_MEDIA_TYPES:
        return BodyType(BodyKind.ENVELOPE)
    if mtype == FORM_MEDIA_TYPE:
        form_boundary(content_type or "")  # refused here (400) when it has none
        return BodyType(BodyKind.FORM, content_type=content_type or "")
    raise ApiError(
        415,
        ErrorKind.UNSUPPORTED_MEDIA_TYPE,
        "a frame must be sent as image/jpeg, image/png, image/webp, an application/msgpack envelope or a "
        "multipart/form-data upload of the image",
        expected=[*ACCEPTED_CONTENT_TYPES],  # copied as list[JsonScalar] (list is invariant in its items)
        received=mtype or "(no Content-Type)",
    )


def _png_size(data: bytes) -> tuple[int, int]:
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise _truncated("PNG", "the IHDR header is missing")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def _webp_size(data: bytes) -> tuple[int, int]:
    """Width and height from a WebP's first chunk: ``VP8 `` (lossy: 14 bits each after the key frame's start
    code), ``VP8L`` (lossless: 14 bits each, minus one, after the 0x2f signature) or ``VP8X`` (extended: the
    canvas, 24 bits each, minus one)."""
    if len(data) < 30:
        raise _truncated("WebP", "the first chunk's header is missing")
    chunk = data[12:16]
    if chunk == b"VP8 ":
        if data[23:26] != b"\x9d\x01\x2a":
            raise ApiError(400, ErrorKind.INVALID_IMAGE, "corrupt WebP: no VP8 key frame start code", received="webp")
        return int.from_bytes(data[26:28], "little") & 0x3FFF, int.from_bytes(data[28:30], "little") & 0x3FFF
    if chunk == b"VP8L":
        if data[20] != 0x2F:
            raise ApiError(400, ErrorKind.INVALID_IMAGE, "corrupt WebP: no VP8L signature", received="webp")
        bits = int.from_bytes(data[21:25], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":
        return int.from_bytes(data[24:27], "little") + 1, int.from_bytes(data[27:30], "little") + 1
    raise ApiError(400, ErrorKind.INVALID_IMAGE, f"corrupt WebP: unknown first chunk {chunk!r}", received="webp")


def _jpeg_size(data: bytes) -> tuple[int, int]:
    pos = 2
    n = len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            raise ApiError(
                400, ErrorKind.INVALID_IMAGE, f"corrupt JPEG: expected a marker at byte {pos}", received="jpeg"
            )
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if marker in _JPEG_SOF:
            if pos + 9 > n:
                break
            height = int.from_bytes(data[pos + 5 : pos + 7], "big")
            width = int.from_bytes(data[pos + 7 : pos + 9], "big")
            return width, height
        if marker == 0xDA:  # start of scan before any SOF
            break
        pos += 2 + length
    raise _truncated("JPEG", "no frame header (SOF) before the data ends")


def _truncated(fmt: str, why: str) -> ApiError:
    return ApiError(400, ErrorKind.TRUNCATED_IMAGE, f"truncated or corrupt {fmt}: {why}", received=fmt.lower())


def _check_pixels(width: int, height: int, limits: ImageLimits) -> None:
    if width <= 0 or height <= 0:
        raise ApiError(400, ErrorKind.INVALID_IMAGE, f"image has an empty size {width}x{height}")
    if width < limits.min_side or height < limits.min_side:
        raise ApiError(
            422,
            ErrorKind.IMAGE_TOO_SMALL,
            f"image is {width}x{height}, smaller than the {limits.min_side}x{limits.min_side} the tracker needs",
            expected=f"width and height at least {limits.min_side} pixels",
            received=f"{width}x{height}",
        )
    if width * height > limits.max_pixels:
        raise ApiError(
            413,
            ErrorKind.IMAGE_TOO_LARGE,
            f"image is {width}x{height} = {width * height} pixels, over the limit",
            expected=f"at most {limits.max_pixels} pixels",
            received=f"{width}x{height}",
        )


def check_size(data: bytes, limits: ImageLimits) -> None:
    if not data:
        raise ApiError(400, ErrorKind.EMPTY_BODY, "the frame is empty", expected="image bytes", received="0 bytes")
    if len(data) > limits.max_bytes:
        raise ApiError(
            413,
            ErrorKind.IMAGE_TOO_LARGE,
            f"the frame is {len(data)} bytes, over the limit",
            expected=f"at most {limits.max_bytes} bytes",
            received=len(data),
        )


def to_bgr(image: np.ndarray, order: ChannelOrder = ChannelOrder.BGR) -> np.ndarray:
    """Grey, grey + alpha-less [H, W, 1], BGRA/RGBA and 16-bit images become BGR uint8."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ApiError(400, ErrorKind.INVALID_IMAGE, "expected 8- or 16-bit pixels", received=str(image.dtype))
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    channels = image.shape[2]
    if channels == 4:
        code = cv2.COLOR_RGBA2BGR if order is ChannelOrder.RGB else cv2.COLOR_BGRA2BGR
        return cv2.cvtColor(image, code)
    if channels == 3:
        if order is ChannelOrder.RGB:
            return cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        return np.ascontiguousarray(image)
    raise ApiError(400, ErrorKind.INVALID_IMAGE, "expected 1, 3 or 4 channels", received=channels)


def decode_encoded(data: bytes, declared: ImageFormat | None, limits: ImageLimits) -> np.ndarray:
    """Decode JPEG, PNG or WebP bytes; refuse other formats, mismatches, truncation and oversize images."""
    check_size(data, limits)
    found = sniff(data)
    if found is None:
        raise ApiError(
            400,
            ErrorKind.INVALID_IMAGE,
            "the bytes are not a JPEG, PNG or WebP image",
            expected=declared.value if declared else [*IMAGE_MEDIA_TYPES],
            received=f"bytes starting {data[:8].hex()}",
        )
    if declared is not None and found is not declared:
        raise ApiError(
            415,
            ErrorKind.UNSUPPORTED_MEDIA_TYPE,
            "the Content-Type does not match the image bytes",
            expected=declared.value,
            received=found.value,
        )
    if found is ImageFormat.JPEG:
        width, height = _jpeg_size(data)
        if not data.rstrip(b"\x00").endswith(JPEG_EOI):
            raise _truncated("JPEG", "the end-of-image marker is missing")
    elif found is ImageFormat.PNG:
        width, height = _png_size(data)
        if not data.endswith(PNG_IEND):
            raise _truncated("PNG", "the IEND chunk is missing")
    else:
        width, height = _webp_size(data)
        if len(data) < int.from_bytes(data[4:8], "little") + 8:
            raise _truncated("WebP", "the data ends before the size its RIFF header gives")
    _check_pixels(width, height, limits)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ApiError(400, ErrorKind.INVALID_IMAGE, f"the {found.name} data could not be decoded")
    return to_bgr(image)


def decode_raw(envelope: FrameEnvelope, limits: ImageLimits) -> np.ndarray:
    assert envelope.array is not None and envelope.shape is not None
    check_size(envelope.array, limits)
    height, width = envelope.shape[0], envelope.shape[1]
    _check_pixels(width, height, limits)
    pixels = np.frombuffer(envelope.array, dtype=np.uint8).reshape(envelope.shape)
    image = to_bgr(pixels, envelope.channel_order)
    if image is pixels or not image.flags.writeable:
        image = image.copy()
    return image


def parse_envelope(data: bytes, limits: ImageLimits) -> FrameEnvelope:
    try:
        raw = unpack(data, max_bytes=limits.max_bytes + ENVELOPE_OVERHEAD)
    except MsgpackDecodeError as exc:
        raise ApiError(
            400, ErrorKind.MALFORMED_MSGPACK, str(exc), expected="one msgpack map", received=f"{len(data)} bytes"
        ) from exc
    if not isinstance(raw, dict):
        raise ApiError(
            400,
            ErrorKind.INVALID_ENVELOPE,
            "a msgpack frame must be a map with 'image' or 'array'",
            expected="map",
            received=type(raw).__name__,
        )
    try:
        return FrameEnvelope.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'envelope'}: {e['msg']}" for e in exc.errors()
        )
        raise ApiError(
            400,
            ErrorKind.INVALID_ENVELOPE,
            f"invalid msgpack frame envelope: {problems}",
            expected=[*sorted(FrameEnvelope.model_fields)],
            received=[*sorted(str(k) for k in raw)[:16]],
        ) from exc


def _form_image(data: bytes, content_type: str, limits: ImageLimits) -> tuple[bytes, ImageFormat | None, FormFrame]:
    """The image of a form upload, with the format its part declares (None: told by its bytes)."""
    form = parse_form(data, content_type, limits.max_bytes)
    if form.media_type in _IMAGE_TYPES:
        return form.image, _IMAGE_TYPES[form.media_type], form
    if form.media_type in ("", "application/octet-stream"):
        return form.image, None, form
    raise ApiError(
        415,
        ErrorKind.UNSUPPORTED_MEDIA_TYPE,
        "the form's file must be a JPEG, PNG or WebP image",
        expected=[*IMAGE_MEDIA_TYPES, "application/octet-stream"],
        received=form.media_type,
    )


def _starts_msgpack_map(data: bytes) -> bool:
    """Whether ``data`` begins as a msgpack map does (fixmap 0x80-0x8f, map 16 0xde, map 32 0xdf)."""
    return 0x80 <= data[0] <= 0x8F or data[0] in (0xDE, 0xDF)


def decode_frame(data: bytes, body: BodyType | None, limits: ImageLimits) -> DecodedFrame:
    """Decode one frame. ``body`` None (WebSocket): encoded image if it has JPEG/PNG/WebP magic, else an envelope
    (bytes that do not begin as a msgpack map are refused as neither)."""
    start = time.perf_counter()
    if not data:
        check_size(data, limits)
    if len(data) > limits.max_bytes + ENVELOPE_OVERHEAD:
        check_size(data, limits)
    if body is None:
        body = BodyType(BodyKind.ENCODED_IMAGE if sniff(data) is not None else BodyKind.ENVELOPE)
        if body.kind is BodyKind.ENVELOPE and not _starts_msgpack_map(data):
            raise ApiError(
                400,
                ErrorKind.MALFORMED_MSGPACK,
                "a binary message is one frame: a JPEG, PNG or WebP image or a msgpack map; these bytes are neither",
                expected=[*IMAGE_MEDIA_TYPES, "a msgpack map"],
                received=f"bytes starting {data[:8].hex()}",
            )
    frame_index: int | None = None
    timestamp: float | None = None
    if body.kind is BodyKind.ENCODED_IMAGE:
        image = decode_encoded(data, body.declared, limits)
    elif body.kind is BodyKind.FORM:
        encoded, declared, form = _form_image(data, body.content_type, limits)
        frame_index, timestamp = form.frame_index, form.timestamp
        image = decode_encoded(encoded, declared, limits)
    else:
        envelope = parse_envelope(data, limits)
        frame_index, timestamp = envelope.frame_index, envelope.timestamp
        if envelope.image is not None:
            image = decode_encoded(envelope.image, None, limits)
        else:
            image = decode_raw(envelope, limits)
    return DecodedFrame(
        image=image,
        frame_index=frame_index,
        timestamp=timestamp,
        decode_ms=(time.perf_counter() - start) * 1000.0,
    )
