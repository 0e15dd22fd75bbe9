"""``GET /viewer``: a live viewer in the browser (one page, its script and style, shipped in the package).

The page is public, like the health probes: it is static code and holds no data. Everything it shows comes from
the API it calls, with the key the user types in (REST: ``Authorization: Bearer``; WebSocket: the key subprotocol
of :mod:`service.auth`), so a server with ``GSDT_API_KEYS`` shows nothing to a visitor without a key.
"""

from __future__ import annotations

from importlib import resources

from fastapi import APIRouter
from fastapi.responses import Response

from api_schemas import ErrorKind
from service.errors import ApiError

router = APIRouter(tags=["viewer"], include_in_schema=False)

_STATIC = resources.files("service") / "static" / "viewer"
# name -> media type of every file the viewer serves (nothing else under the folder is reachable)
ASSET_TYPES = {
    "viewer.js": "text/javascript; charset=utf-8",
    "viewer.css": "text/css; charset=utf-8",
}
# Read at import: an install without the package data fails at start (and the image's import check), not later.
PAGE = (_STATIC / "index.html").read_bytes()
ASSETS = {name: (_STATIC / name).read_bytes() for name in ASSET_TYPES}

# Same origin only: no script, style or connection elsewhere (no CDN), the camera and files as local media.
CONTENT_SECURITY_POLICY = "; ".join((
    "default-src 'none'",
    "script-src 'self'",
    "style-src 'self'",
    "img-src 'self' data: blob:",
    "media-src 'self' blob: mediastream:",
    "connect-src 'self'",
    "base-uri 'none'",
    "form-action 'none'",
    "frame-ancestors 'none'",
))
HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "Cache-Control": "no-cache",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}


@router.get("/viewer", summary="Live viewer: webcam or video file, tracked boxes drawn in the browser")
async def viewer_page() -> Response:
    return Response(PAGE, media_type="text/html; charset=utf-8", headers=HEADERS)


@router.get("/viewer/{name}", summary="The viewer's script and style")
async def viewer_asset(name: str) -> Response:
    if name not in ASSETS:
        raise ApiError(
            404,
            ErrorKind.NOT_FOUND,
            f"the viewer has no file {name!r}",
            expected=" or ".join(sorted(ASSETS)),
            received=name[:64],
        )
    return Response(ASSETS[name], media_type=ASSET_TYPES[name], headers=HEADERS)
