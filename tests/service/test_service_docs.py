"""``/docs`` and ``/openapi.json`` of a live server: Swagger UI served from the server itself, a truthful schema."""

from __future__ import annotations

import re
from html.parser import HTMLParser

import httpx

from service_helpers import LiveServer

ASSET_TYPES = {".js": "text/javascript", ".css": "text/css", ".png": "image/png"}


class _AssetLinks(HTMLParser):
    """Every URL the page loads: ``<script src>``, ``<link href>``, ``<img src>``."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if value and ((tag in ("script", "img") and name == "src") or (tag == "link" and name == "href")):
                self.urls.append(value)


def test_docs_page_loads_its_assets_from_this_server(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as http:
        page = http.get("/docs")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert not re.search(r"https?://", page.text), "the docs page names an outside URL"
        parser = _AssetLinks()
        parser.feed(page.text)
        assert len(parser.urls) == 3, parser.urls  # the script, the stylesheet, the icon
        for url in parser.urls:
            assert url.startswith("/docs/assets/"), url
            asset = http.get(url)
            assert asset.status_code == 200, url
            expected = ASSET_TYPES[url[url.rindex("."):]]
            assert asset.headers["content-type"].startswith(expected), (url, asset.headers["content-type"])
            assert len(asset.content) > 100
        script = http.get("/docs/assets/swagger-ui-bundle.js").text
        assert "SwaggerUIBundle" in script  # the page's inline script calls SwaggerUIBundle(...)
        assert "'/openapi.json'" in page.text and http.get("/openapi.json").status_code == 200
        missing = http.get("/docs/assets/index.html")
        assert missing.status_code == 404
        assert missing.json()["error"] == "not_found" and "swagger-ui.css" in missing.json()["expected"]
        assert http.get("/docs/assets/..%2Fcore.py").status_code == 404
