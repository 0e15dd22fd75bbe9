"""``POST /v1/sessions/{id}/frames``: one frame in, its tracks out."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from starlette.requests import ClientDisconnect

from api_schemas import ErrorKind, FrameResponse
from service.decoding import ACCEPTED_CONTENT_TYPES, IMAGE_MEDIA_TYPES, BodyKind, classify_content_type
from service.deps import Authorized, ProcessorDep, ResultFormatDep, SessionDep, SettingsDep
from service.errors import ApiError
from service.forms import FORM_MEDIA_TYPE
from service.metrics import Transport
from service.processing import ORDER_WINDOW
from service.responses import SESSION_NOT_FOUND_DOC, UNAUTHORIZED_DOC, encode, error_doc, negotiated_doc

router = APIRouter(prefix="/v1/sessions", tags=["frames"], dependencies=[Authorized])

_BINARY = {"schema": {"type": "string", "format": "binary"}}
_FORM = {  # what Swagger UI shows as a file picker (/docs: "Try it out")
    "schema": {
        "type": "object",
        "required": ["file"],
        "properties": {
            "file": {"type": "string", "format": "binary", "description": "the image: JPEG, PNG or WebP"},
            "frame_index": {"type": "integer", "minimum": 1, "description": "as the query parameter"},
            "timestamp": {"type": "number", "description": "seconds, echoed in the result"},
        },
    },
    "encoding": {"file": {"contentType": ", ".join([*IMAGE_MEDIA_TYPES, "application/octet-stream"])}},
}
_BODY_DOC = {
    "requestBody": {
        "required": True,
        "description": "an encoded image, a msgpack map {image | array + shape, frame_index?, timestamp?}, or a "
        "form upload of the image (multipart/form-data: one file, optional frame_index and timestamp fields)",
        "content": {ctype: _FORM if ctype == FORM_MEDIA_TYPE else _BINARY for ctype in ACCEPTED_CONTENT_TYPES},
    }
}


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, refusing it as soon as it passes ``limit`` bytes."""
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise _too_large(int(declared), limit)
    chunks: list[bytes] = []
    size = 0
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise _too_large(size, limit)
            chunks.append(chunk)
    except ClientDisconnect as exc:
        raise ApiError(
            400,
            ErrorKind.CLIENT_DISCONNECTED,
            "the client went away before the frame was complete; nothing was processed",
            received=f"{size} bytes",
        ) from exc
    return b"".join(chunks)


def _too_large(size: int, limit: int) -> ApiError:
    return ApiError(
        413,
        ErrorKind.IMAGE_TOO_LARGE,
        f"the body is {size} bytes or more, over the limit",
        expected=f"at most {limit} bytes",
        received=size,
    )


@router.post(
    "/{session_id}/frames",
    response_model=FrameResponse,
    summary="Track one frame",
    openapi_extra=_BODY_DOC,
    responses={
        200: negotiated_doc(FrameResponse, "the frame's tracks"),
        400: error_doc("not an image, truncated, empty, malformed msgpack, envelope or form, client went away"),
        401: UNAUTHORIZED_DOC,
        404: SESSION_NOT_FOUND_DOC,
        409: error_doc(
            f"frame_index out of order (the body has expected_frame_index; a frame up to {ORDER_WINDOW} ahead "
            "first waits for the ones before it while another request of the session is in flight), a WebSocket "
            "stream is attached, or "
            "session_conflict: another replica advanced the session (retry: the next request loads the current one)"
        ),
        413: error_doc("body or image over the byte or pixel limit"),
        415: error_doc("unsupported Content-Type, or one that does not match the image bytes"),
        422: error_doc("frame_index is not an integer >= 1, or the image is smaller than GSDT_MIN_IMAGE_SIDE"),
        500: error_doc("the tracker failed on this frame (the session's state is unchanged)"),
        503: error_doc(
            "the service is shutting down (the inference worker is not running), or store_unavailable: the session "
            "is not held by this replica and the session store does not answer (retry)"
        ),
    },
)
async def post_frame(
    request: Request,
    session: SessionDep,
    processor: ProcessorDep,
    settings: SettingsDep,
    fmt: ResultFormatDep,
    frame_index: Annotated[
        int | None, Query(ge=1, description="1-based index; a repeat of the last one replays its result")
    ] = None,
) -> Response:
    received_at = time.perf_counter()
    body_type = classify_content_type(request.headers.get("content-type"))
    cached = processor.replay(session, frame_index)
    if cached is not None:
        return encode(cached, fmt)
    with session.request():  # counted while in flight: a frame sent ahead waits for its turn only while others are
        body = await read_body(request, settings.max_message_bytes)
        decoded = await processor.decode(body, body_type, session.state.input_size)
        if frame_index is not None and decoded.frame_index is not None and frame_index != decoded.frame_index:
            form = body_type.kind is BodyKind.FORM
            raise ApiError(
                400,
                ErrorKind.INVALID_FORM if form else ErrorKind.INVALID_ENVELOPE,
                f"frame_index in the query and in the {'form' if form else 'envelope'} differ",
                expected=frame_index,
                received=decoded.frame_index,
            )
        response = await processor.track(
            session, decoded, Transport.REST, requested_index=frame_index, received_at=received_at
        )
    return encode(response, fmt)
