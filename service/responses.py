"""Encoding response models as JSON or msgpack, as negotiated; their OpenAPI entries."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel
from starlette.responses import Response

from api_schemas import JSON_MEDIA_TYPE, MSGPACK_MEDIA_TYPE, ErrorBody, ResultFormat, to_json, to_msgpack


def negotiated_doc(model: type[BaseModel], description: str) -> dict[str, Any]:
    """An OpenAPI response whose body is ``model`` in JSON (default) or msgpack (``Accept: application/msgpack``);
    the route's ``response_model`` must be ``model`` so that its schema is in the document's components."""
    schema = {"$ref": f"#/components/schemas/{model.__name__}"}
    return {
        "description": f"{description} (JSON; msgpack with Accept: {MSGPACK_MEDIA_TYPE})",
        "content": {JSON_MEDIA_TYPE: {"schema": schema}, MSGPACK_MEDIA_TYPE: {"schema": schema}},
    }


def error_doc(description: str) -> dict[str, Any]:
    """An OpenAPI error response: an :class:`api_schemas.ErrorBody` in JSON."""
    return {"model": ErrorBody, "description": description}


UNAUTHORIZED_DOC = error_doc("missing or invalid API key (only when the server has API keys)")
SESSION_NOT_FOUND_DOC = error_doc("unknown session (never created, deleted, or evicted after being idle)")
STORE_UNAVAILABLE_DOC = error_doc(
    "store_unavailable: the session is not held by this replica and the session store (GSDT_REDIS_URL) does not "
    "answer; retry (Retry-After)"
)


def encode(model: BaseModel, fmt: ResultFormat, status_code: int = 200) -> Response:
    if fmt is ResultFormat.MSGPACK:
        return Response(to_msgpack(model), status_code=status_code, media_type=MSGPACK_MEDIA_TYPE)
    return Response(to_json(model), status_code=status_code, media_type=JSON_MEDIA_TYPE)


def encode_bytes(model: BaseModel, fmt: ResultFormat) -> bytes | str:
    """WebSocket payload: msgpack bytes (binary message) or JSON text."""
    if fmt is ResultFormat.MSGPACK:
        return to_msgpack(model)
    return model.model_dump_json()
