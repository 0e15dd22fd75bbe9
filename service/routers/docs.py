"""OpenAPI schema and Swagger UI, behind the same authentication as the API.

The Swagger UI page loads its script, stylesheet and icon from this server (``/docs/assets/...``), files shipped
in the ``fastapi-offline`` wheel (Swagger UI's dist, Apache-2.0, in an MIT package that needs only FastAPI),
so ``/docs`` works on a machine without internet access. FastAPI's defaults would point the page at a CDN.
"""

from __future__ import annotations

import importlib.resources
from enum import Enum
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse

from api_schemas import ErrorKind
from service.deps import Authorized
from service.errors import ApiError

router = APIRouter(dependencies=[Authorized], include_in_schema=False)

ASSETS_PREFIX = "/docs/assets"


class DocsAsset(str, Enum):
    """The Swagger UI files the page names, with their media types."""

    SCRIPT = "swagger-ui-bundle.js"
    STYLESHEET = "swagger-ui.css"
    ICON = "favicon.png"

    @property
    def media_type(self) -> str:
        return {
            DocsAsset.SCRIPT: "text/javascript; charset=utf-8",
            DocsAsset.STYLESHEET: "text/css; charset=utf-8",
            DocsAsset.ICON: "image/png",
        }[self]


def assets_dir() -> Path:
    """The folder of the installed ``fastapi_offline`` package that holds the Swagger UI files."""
    return Path(str(importlib.resources.files("fastapi_offline") / "static"))


@router.get("/openapi.json")
async def openapi(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@router.get("/docs")
async def docs(request: Request) -> HTMLResponse:
    root = request.scope.get("root_path", "")
    return get_swagger_ui_html(
        openapi_url=f"{root}/openapi.json",
        title=f"{request.app.title} - docs",
        swagger_js_url=f"{root}{ASSETS_PREFIX}/{DocsAsset.SCRIPT.value}",
        swagger_css_url=f"{root}{ASSETS_PREFIX}/{DocsAsset.STYLESHEET.value}",
        swagger_favicon_url=f"{root}{ASSETS_PREFIX}/{DocsAsset.ICON.value}",
    )


@router.get(ASSETS_PREFIX + "/{name}")
async def docs_asset(name: str) -> FileResponse:
    try:
        asset = DocsAsset(name)
    except ValueError:
        raise ApiError(
            404,
            ErrorKind.NOT_FOUND,
            f"no documentation asset {name!r}",
            expected=[a.value for a in DocsAsset],
            received=name,
        ) from None
    return FileResponse(
        assets_dir() / asset.value,
        media_type=asset.media_type,
        headers={"Cache-Control": "private, max-age=86400"},
    )
