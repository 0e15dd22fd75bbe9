"""``/docs`` and ``/openapi.json`` of a live server: Swagger UI served from the server itself, a truthful schema."""

from __future__ import annotations

import re
from html.parser import HTMLParser
from typing import Any

import httpx

from gsdt_core.pipeline import Engine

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


def _responses(schema: dict[str, Any], method: str, path: str) -> dict[str, Any]:
    return schema["paths"][path][method]["responses"]


def test_openapi_documents_the_status_codes_each_route_answers(server: LiveServer) -> None:
    schema = httpx.get(f"{server.url}/openapi.json", timeout=30).json()
    codes = {
        (method, path): sorted(operation["responses"])
        for path, operations in schema["paths"].items()
        for method, operation in operations.items()
    }
    assert codes == {
        ("get", "/healthz"): ["200"],
        ("get", "/readyz"): ["200", "503"],
        ("get", "/v1/model"): ["200", "401"],
        ("post", "/v1/sessions"): ["201", "401", "415", "422", "429"],
        ("get", "/v1/sessions"): ["200", "401"],
        ("get", "/v1/sessions/{session_id}"): ["200", "401", "404", "503"],
        ("patch", "/v1/sessions/{session_id}"): ["200", "401", "404", "409", "415", "422", "503"],
        ("delete", "/v1/sessions/{session_id}"): ["204", "401", "404", "503"],
        ("post", "/v1/sessions/{session_id}/frames"): [
            "200", "400", "401", "404", "409", "413", "415", "422", "500", "503"
        ],
        ("get", "/metrics"): ["200", "401"],
    }
    created = _responses(schema, "post", "/v1/sessions")["201"]["content"]
    assert set(created) == {"application/json", "application/msgpack"}
    assert all(c["schema"] == {"$ref": "#/components/schemas/SessionInfo"} for c in created.values())
    frame = _responses(schema, "post", "/v1/sessions/{session_id}/frames")["200"]["content"]
    assert all(c["schema"] == {"$ref": "#/components/schemas/FrameResponse"} for c in frame.values())
    # Every error is an ErrorBody (the service's 422 too, not FastAPI's HTTPValidationError).
    for (method, path), statuses in codes.items():
        for status in statuses:
            if status.startswith(("4", "5")) and path != "/readyz":
                content = _responses(schema, method, path)[status]["content"]["application/json"]
                assert content["schema"] == {"$ref": "#/components/schemas/ErrorBody"}, (method, path, status)
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    # The statuses are real: what the document promises for POST /v1/sessions is what the server answers.
    with httpx.Client(base_url=server.url, timeout=30) as http:
        assert http.post("/v1/sessions").status_code == 201
        assert http.post("/v1/sessions", json={"fps": 0}).status_code == 422
        assert http.post("/v1/sessions", json={"fps": 25}).status_code == 201


def test_openapi_session_options_are_the_validated_bounds(server: LiveServer, engine: Engine) -> None:
    schema = httpx.get(f"{server.url}/openapi.json", timeout=30).json()
    body = schema["paths"]["/v1/sessions"]["post"]["requestBody"]
    assert not body.get("required", False)  # no body: the defaults
    assert body["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/SessionOptions"}
    options = schema["components"]["schemas"]["SessionOptions"]
    assert options["additionalProperties"] is False
    props = options["properties"]
    assert props["fps"]["exclusiveMinimum"] == 0 and props["fps"]["maximum"] == 240
    assert props["embedding_thresh"]["exclusiveMinimum"] == 0 and props["embedding_thresh"]["maximum"] == 1
    assert props["iou_thresh"]["exclusiveMinimum"] == 0 and props["iou_thresh"]["maximum"] == 1
    det = next(c for c in props["det_thresh"]["anyOf"] if c.get("type") == "number")
    assert det["exclusiveMinimum"] == 0 and det["exclusiveMaximum"] == 1
    for name, low, high in (("high_thresh", "exclusiveMinimum", "exclusiveMaximum"),
                            ("new_track_thresh", "exclusiveMinimum", "exclusiveMaximum"),
                            ("part_height_ratio", "minimum", "maximum"), ("part_containment", "exclusiveMinimum",
                                                                          "maximum")):
        bounds = next(c for c in props[name]["anyOf"] if c.get("type") == "number")
        assert bounds[low] == 0 and bounds[high] == 1, name
        assert props[name]["description"], name
    similarity = next(c for c in props["part_similarity"]["anyOf"] if c.get("type") == "number")
    assert similarity["minimum"] == -1 and similarity["maximum"] == 1
    lost = next(c for c in props["max_lost_seconds"]["anyOf"] if c.get("type") == "number")
    assert lost["exclusiveMinimum"] == 0 and lost["maximum"] == 600
    layer = next(c for c in props["layer"]["anyOf"] if c.get("type") == "integer")
    layers = engine.config.num_gnn_layers
    assert layer["minimum"] == 0 and layer["maximum"] == layers  # the loaded model's bound
    # Each documented bound is the validated one: on it accepted, past it refused with an ErrorBody.
    on_bounds = {"fps": 240, "layer": layers, "det_thresh": 0.999, "embedding_thresh": 1, "iou_thresh": 1,
                 "max_lost_seconds": 600, "high_thresh": 0.999, "new_track_thresh": 0.999, "part_height_ratio": 1,
                 "part_containment": 1, "part_similarity": -1}
    past_bounds = {"fps": 240.5, "layer": layers + 1, "det_thresh": 1, "embedding_thresh": 0, "iou_thresh": 1.01,
                   "max_lost_seconds": 0, "extra": 1, "high_thresh": 1, "new_track_thresh": 0,
                   "part_height_ratio": 1.01, "part_containment": 0, "part_similarity": 1.5}
    with httpx.Client(base_url=server.url, timeout=30) as http:
        created = http.post("/v1/sessions", json=on_bounds)
        assert created.status_code == 201, created.text
        for name, value in past_bounds.items():
            refused = http.post("/v1/sessions", json={name: value})
            assert refused.status_code == 422, (name, value, refused.text)
            assert refused.json()["error"] == "invalid_request" and name in refused.json()["detail"]
        for session in http.get("/v1/sessions").json()["sessions"]:
            http.delete(f"/v1/sessions/{session['session_id']}")
