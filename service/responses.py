"""Encoding response models as JSON or msgpack, as negotiated."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel
from starlette.responses import Response

from api_schemas import JSON_MEDIA_TYPE, MSGPACK_MEDIA_TYPE, ResultFormat, to_json, to_msgpack

MSGPACK_RESPONSE_DOC: dict[str, Any] = {  # an entry of FastAPI's `responses`
    "content": {MSGPACK_MEDIA_TYPE: {}}, "description": "msgpack when asked (Accept)"
}


def encode(model: BaseModel, fmt: ResultFormat, status_code: int = 200) -> Response:
    if fmt is ResultFormat.MSGPACK:
        return Response(to_msgpack(model), status_code=status_code, media_type=MSGPACK_MEDIA_TYPE)
    return Response(to_json(model), status_code=status_code, media_type=JSON_MEDIA_TYPE)


def encode_bytes(model: BaseModel, fmt: ResultFormat) -> bytes | str:
    """WebSocket payload: msgpack bytes (binary message) or JSON text."""
    if fmt is ResultFormat.MSGPACK:
        return to_msgpack(model)
    return model.model_dump_json()
