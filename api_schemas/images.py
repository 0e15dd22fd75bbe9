"""The encoded image formats a frame may be sent in, told by their first bytes (what a server checks a declared
Content-Type against, and what a client sends as one)."""

from __future__ import annotations

from enum import Enum

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
RIFF_MAGIC, WEBP_FOURCC = b"RIFF", b"WEBP"  # a WebP file: RIFF, its size (4 bytes), WEBP, then its chunks


class ImageFormat(str, Enum):
    """An encoded frame's format, as its media type."""

    JPEG = "image/jpeg"
    PNG = "image/png"
    WEBP = "image/webp"


def sniff(data: bytes) -> ImageFormat | None:
    """The format ``data`` starts as (its magic bytes), or None: none of them."""
    if data.startswith(JPEG_MAGIC):
        return ImageFormat.JPEG
    if data.startswith(PNG_MAGIC):
        return ImageFormat.PNG
    if data.startswith(RIFF_MAGIC) and data[8:12] == WEBP_FOURCC:
        return ImageFormat.WEBP
    return None
