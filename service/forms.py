"""A frame sent as an HTML form upload (``multipart/form-data``), the way most HTTP clients send a file:
``curl -F file=@frame.jpg``, ``requests.post(url, files={"file": f})``, ``httpx``'s ``files=``, a browser's
``<form enctype="multipart/form-data">``, Swagger UI's file picker.

The form holds one file part, the image (any field name; JPEG, PNG or WebP, its part's Content-Type checked
against the bytes as a plain body's is, ``application/octet-stream`` or none: told by its bytes), and optionally
the fields ``frame_index`` (an integer >= 1, as the query parameter) and ``timestamp`` (seconds). Anything else is
refused with what was expected: tracker options belong to the session (``POST /v1/sessions``), not to a frame, and
a field that would be silently ignored (``conf=0.5``) is a bug the client should hear about.

Parsed by python-multipart (the parser FastAPI and Starlette use for forms) from the body already read within
the byte limit, on the decode thread pool; nothing is spooled to disk.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from email.message import Message

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser

from api_schemas import ErrorKind
from api_schemas.codec import media_type
from api_schemas.errors import ErrorValue
from service.errors import ApiError

# python-multipart logs a warning for each malformed form before it raises; that form is answered 400 and counted
# in gsdt_errors_total already, so one bad client would otherwise write a log line per request
logging.getLogger("python_multipart").setLevel(logging.ERROR)

FORM_MEDIA_TYPE = "multipart/form-data"
FORM_FIELDS = ("frame_index", "timestamp")  # the fields a form may have beside its file
MAX_PARTS = 1 + len(FORM_FIELDS)
MAX_FIELD_BYTES = 64  # a number's text


@dataclass(frozen=True)
class FormFrame:
    """What a form upload holds: the image's bytes, its part's media type ('' when none) and the fields."""

    image: bytes
    media_type: str
    frame_index: int | None = None
    timestamp: float | None = None


@dataclass
class _Part:
    headers: dict[str, str] = field(default_factory=dict)
    chunks: list[bytes] = field(default_factory=list)
    size: int = 0

    def disposition(self) -> tuple[str | None, str | None]:
        """(name, filename) of the part's Content-Disposition."""
        message = Message()
        message["content-disposition"] = self.headers.get("content-disposition", "")
        name, filename = message.get_param("name", header="content-disposition"), message.get_filename()
        return (name if isinstance(name, str) else None), filename

    def media_type(self) -> str:
        return media_type(self.headers.get("content-type"))

    @property
    def data(self) -> bytes:
        return b"".join(self.chunks)


def _invalid(detail: str, expected: ErrorValue, received: str) -> ApiError:
    return ApiError(400, ErrorKind.INVALID_FORM, detail, expected=expected, received=received)


def form_boundary(content_type: str) -> bytes:
    """The boundary parameter of a ``multipart/form-data`` Content-Type, or 400."""
    message = Message()
    message["content-type"] = content_type
    boundary = message.get_param("boundary")
    if not isinstance(boundary, str) or not 1 <= len(boundary) <= 70:
        raise _invalid("a multipart/form-data Content-Type needs its boundary parameter (1-70 characters)",
                       expected="multipart/form-data; boundary=...", received=content_type[:120])
    return boundary.encode("latin-1", errors="replace")


def _parts(body: bytes, boundary: bytes, max_bytes: int) -> list[_Part]:
    parts: list[_Part] = []
    header: list[bytes] = [b"", b""]
    ended = False

    def on_part_begin() -> None:
        if len(parts) >= MAX_PARTS:
            raise _invalid(f"a frame's form has at most {MAX_PARTS} parts: the image and {', '.join(FORM_FIELDS)}",
                           expected=[*("file", *FORM_FIELDS)], received=f"more than {MAX_PARTS} parts")
        parts.append(_Part())

    def on_header_field(data: bytes, start: int, end: int) -> None:
        header[0] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        header[1] += data[start:end]

    def on_header_end() -> None:
        parts[-1].headers[header[0].decode("latin-1").strip().lower()] = header[1].decode("latin-1").strip()
        header[0] = header[1] = b""

    def on_part_data(data: bytes, start: int, end: int) -> None:
        part = parts[-1]
        part.size += end - start
        if part.size > max_bytes:
            raise ApiError(413, ErrorKind.IMAGE_TOO_LARGE, f"a part of the form is over {max_bytes} bytes",
                           expected=f"at most {max_bytes} bytes", received=f"{part.size} bytes or more")
        part.chunks.append(data[start:end])

    def on_end() -> None:
        nonlocal ended
        ended = True

    parser = MultipartParser(boundary, {
        "on_part_begin": on_part_begin, "on_header_field": on_header_field, "on_header_value": on_header_value,
        "on_header_end": on_header_end, "on_part_data": on_part_data, "on_end": on_end,
    })
    try:
        parser.write(body)
        parser.finalize()
    except MultipartParseError as exc:
        raise _invalid(f"the multipart/form-data body is malformed: {exc}", expected="a multipart/form-data body "
                       "with the Content-Type's boundary", received=f"{len(body)} bytes") from exc
    if not ended:
        raise _invalid("the multipart/form-data body ends before its closing boundary (truncated?)",
                       expected="--BOUNDARY-- at the end", received=f"{len(body)} bytes")
    return parts


def _number(part: _Part, name: str) -> str:
    text = part.data
    if len(text) > MAX_FIELD_BYTES:
        raise _invalid(f"the form field {name} is {len(text)} bytes long", expected="a number",
                       received=f"{len(text)} bytes")
    return text.decode("utf-8", errors="replace").strip()


def _binary(media_type: str) -> bool:
    """A part's media type that says it holds a file (some clients give text fields ``text/plain``)."""
    return media_type.startswith("image/") or media_type == "application/octet-stream"


def parse_form(body: bytes, content_type: str, max_bytes: int) -> FormFrame:
    """The image and fields of a ``multipart/form-data`` frame; 400 (``invalid_form``) for a form that is
    malformed, has no file or two, or fields other than ``FORM_FIELDS``; 413 for a part over ``max_bytes``."""
    parts = _parts(body, form_boundary(content_type), max_bytes)
    files: list[_Part] = []
    fields: dict[str, str] = {}
    for part in parts:
        name, filename = part.disposition()
        if name in FORM_FIELDS and filename is None:
            if name in fields:
                raise _invalid(f"the form field {name} is given twice", expected=f"one {name}",
                               received=f"two {name}")
            fields[name] = _number(part, name)
        elif filename is not None or _binary(part.media_type()) or part.size > MAX_FIELD_BYTES:
            files.append(part)  # a file (by its filename or media type), or a field too long to be anything else
        else:
            raise _invalid(
                f"unexpected form field {name!r}: a frame's form holds the image file and optionally "
                f"{' and '.join(FORM_FIELDS)}; tracker options (det_thresh, ...) are the session's, set with "
                "POST /v1/sessions", expected=[*("file", *FORM_FIELDS)], received=str(name))
    if len(files) != 1:
        names = [part.disposition()[0] or "(unnamed)" for part in files]
        raise _invalid(f"a frame's form holds exactly one file, the image; this one has {len(files)}",
                       expected="one file part (e.g. curl -F file=@frame.jpg)",
                       received=", ".join(names) if names else "no file part")
    frame_index: int | None = None
    timestamp: float | None = None
    if "frame_index" in fields:
        text = fields["frame_index"]
        if not re.fullmatch(r"[0-9]{1,18}", text) or int(text) < 1:
            raise _invalid("the form field frame_index must be an integer >= 1", expected="an integer >= 1",
                           received=text[:32])
        frame_index = int(text)
    if "timestamp" in fields:
        try:
            timestamp = float(fields["timestamp"])
        except ValueError:
            timestamp = math.nan
        if not math.isfinite(timestamp):
            raise _invalid("the form field timestamp must be a finite number (seconds)", expected="a number",
                           received=fields["timestamp"][:32])
    (image,) = files
    return FormFrame(image.data, image.media_type(), frame_index, timestamp)
