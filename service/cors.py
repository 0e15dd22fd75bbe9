"""Cross-origin requests from browser apps served elsewhere (CORS): off unless ``GSDT_CORS_ORIGINS`` names origins.

A web page on ``https://app.example`` that calls the service on another origin gets its answers only when the
service says that origin may read them: the browser first sends a preflight ``OPTIONS`` (for ``POST`` of an
image, a ``DELETE``, or any request with ``Authorization`` / ``X-API-Key``), and reads the response only where
``Access-Control-Allow-Origin`` names its origin. Starlette's ``CORSMiddleware`` does the protocol; a refused
preflight gets the service's JSON error body (``cors_refused``: what was refused, what is allowed) instead of
its plain text. Preflights need no API key (a browser never sends one on them); the request itself does.
The WebSocket is not under CORS (browsers connect across origins and send the key as a subprotocol).
"""

from __future__ import annotations

from starlette.datastructures import Headers
from starlette.middleware.cors import CORSMiddleware
from starlette.responses import Response
from starlette.types import ASGIApp

from api_schemas import ErrorKind
from service.errors import ApiError

ALLOWED_METHODS = ("GET", "POST", "PATCH", "DELETE")
ALLOWED_HEADERS = ("Authorization", "X-API-Key", "Content-Type", "X-Request-ID")
# the headers a page may read besides the CORS-safelisted ones: how long to wait before retrying, the auth scheme,
# the request's id (service.request_id)
EXPOSED_HEADERS = ("Retry-After", "WWW-Authenticate", "X-Request-ID")
PREFLIGHT_MAX_AGE_S = 600


class ServiceCorsMiddleware(CORSMiddleware):
    """``CORSMiddleware`` for the service's routes and headers, answering a refused preflight with an ErrorBody."""

    def __init__(self, app: ASGIApp, origins: tuple[str, ...]) -> None:
        super().__init__(app, allow_origins=origins, allow_methods=ALLOWED_METHODS, allow_headers=ALLOWED_HEADERS,
                         expose_headers=EXPOSED_HEADERS, max_age=PREFLIGHT_MAX_AGE_S)
        self.origins = origins

    def preflight_response(self, request_headers: Headers) -> Response:
        response = super().preflight_response(request_headers)
        if response.status_code != 400:
            return response
        refused = bytes(response.body).decode().removeprefix("Disallowed CORS ")  # "origin, method, headers"
        origin = request_headers["origin"]
        method = request_headers["access-control-request-method"]
        asked = request_headers.get("access-control-request-headers", "")
        if "origin" in refused:
            expected: list[str] = list(self.origins)
            received = origin
        elif "method" in refused:
            expected, received = list(ALLOWED_METHODS), method
        else:
            expected, received = list(ALLOWED_HEADERS), asked
        error = ApiError(
            400,
            ErrorKind.CORS_REFUSED,
            f"cross-origin preflight refused ({refused}): origin {origin!r}, method {method}, headers "
            f"{asked or 'none'}; this service allows origins {', '.join(self.origins)} (GSDT_CORS_ORIGINS), "
            f"methods {', '.join(ALLOWED_METHODS)}, headers {', '.join(ALLOWED_HEADERS)}",
            expected=expected,  # type: ignore[arg-type]  # list[str] is a list of JSON scalars
            received=received,
        )
        json = error.response()
        for name in ("vary", "access-control-allow-origin", "access-control-allow-methods",
                     "access-control-allow-headers", "access-control-max-age"):
            if name in response.headers:
                json.headers[name] = response.headers[name]
        return json
