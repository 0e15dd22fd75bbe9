"""Optional API-key authentication: ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``.

A browser cannot set headers on a WebSocket, so a WebSocket may instead offer the key as a subprotocol,
``gsdt.key.<key, base64url without padding>``, beside ``gsdt.v1`` (the one the server accepts and echoes: the
key itself is never echoed). Unlike a query parameter, the subprotocol header is not written to access logs.
"""

from __future__ import annotations

import base64
import hashlib
import hmac

from starlette.requests import HTTPConnection

from api_schemas import ErrorKind
from service.errors import ApiError

WS_SUBPROTOCOL = "gsdt.v1"  # what a WebSocket client offering a key subprotocol must also offer
WS_KEY_PREFIX = "gsdt.key."
ANONYMOUS_TENANT = "anonymous"  # the one tenant of a server without GSDT_API_KEYS
_TENANT_DOMAIN = b"gsdt.tenant.v1\x00"  # keeps the tenant id apart from any other hash of the key


def _subprotocol_key(conn: HTTPConnection) -> str | None:
    """The key offered as a ``gsdt.key.<base64url>`` subprotocol of a WebSocket; "" when it does not decode."""
    if conn.scope.get("type") != "websocket":
        return None
    for offered in conn.scope.get("subprotocols") or ():
        if offered.startswith(WS_KEY_PREFIX):
            encoded = offered[len(WS_KEY_PREFIX):]
            try:
                raw = base64.b64decode(encoded + "=" * (-len(encoded) % 4), altchars=b"-_", validate=True)
                key = raw.decode("utf-8")
            except ValueError:  # binascii.Error and UnicodeDecodeError are ValueErrors
                return ""
            return key.strip()
    return None


def presented_key(conn: HTTPConnection) -> str | None:
    """The key the client presented (headers first, then a WebSocket's key subprotocol); None: none at all."""
    header = conn.headers.get("authorization")
    if header:
        scheme, _, token = header.partition(" ")
        if scheme.lower() == "bearer" and token.strip():
            return token.strip()
    key = conn.headers.get("x-api-key")
    if key and key.strip():
        return key.strip()
    return _subprotocol_key(conn)


def accepted_subprotocol(conn: HTTPConnection) -> str | None:
    """The subprotocol to accept a WebSocket with: ``gsdt.v1`` when offered (a browser fails the handshake
    when it offered subprotocols and none is echoed), else none."""
    offered = conn.scope.get("subprotocols") or ()
    return WS_SUBPROTOCOL if WS_SUBPROTOCOL in offered else None


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


def key_is_valid(key: str | None, keys: tuple[str, ...]) -> bool:
    """Whether ``key`` is one of ``keys``: compared with every key, whatever matches (no early exit), as
    SHA-256 digests of equal length (``compare_digest`` is constant-time only over equal lengths)."""
    if not key:
        return False
    presented = _digest(key)
    found = False
    for candidate in keys:
        found |= hmac.compare_digest(presented, _digest(candidate))
    return found


def tenant_of(key: str | None, keys: tuple[str, ...]) -> str:
    """The opaque owner id of what a (valid) key creates: the first 16 hex digits of a domain-separated
    SHA-256 of the key, never the key itself (the id is stored with the session, which may be serialised).
    The same on every replica (no per-process secret), so a session moved to another replica keeps its owner.
    Without configured keys everyone is the one ``anonymous`` tenant."""
    if not keys or not key:
        return ANONYMOUS_TENANT
    return "k-" + hashlib.sha256(_TENANT_DOMAIN + key.encode()).hexdigest()[:16]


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
