"""Optional API-key authentication: ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``."""

from __future__ import annotations

import hmac

from starlette.requests import HTTPConnection

from api_schemas import ErrorKind
from service.errors import ApiError


def presented_key(conn: HTTPConnection) -> str | None:
    header = conn.headers.get("authorization")
    if header:
        scheme, _, token = header.partition(" ")
        if scheme.lower() == "bearer" and token.strip():
            return token.strip()
    key = conn.headers.get("x-api-key")
    return key.strip() if key and key.strip() else None


def key_is_valid(key: str | None, keys: tuple[str, ...]) -> bool:
    if key is None:
        return False
    found = False
    for candidate in keys:  # compare with every key, in constant time, whatever matches
        found |= hmac.compare_digest(key.encode(), candidate.encode())
    return found


def authorization_error(conn: HTTPConnection, keys: tuple[str, ...]) -> ApiError | None:
    """None when the connection may proceed (no keys configured, or a valid key presented)."""
    if not keys:
        return None
    key = presented_key(conn)
    if key_is_valid(key, keys):
        return None
    return ApiError(
        401,
        ErrorKind.UNAUTHORIZED,
        "this server requires an API key" if key is None else "the API key is not valid",
        expected="Authorization: Bearer <key> or X-API-Key: <key>",
        received="no key" if key is None else "an unknown key",
        headers={"WWW-Authenticate": 'Bearer realm="gsdt"'},
    )
