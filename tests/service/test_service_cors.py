"""Cross-origin browser apps (``GSDT_CORS_ORIGINS``): off by default; when set, preflights of the named origins
pass without an API key, the requests themselves still need one, and a refused preflight gets a JSON error body.
The last test is a real page on another origin in Chromium, calling the service with ``fetch``."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
from pydantic import ValidationError

from service.settings import Settings

from browser_helpers import chromium, require_browser
from service_helpers import LiveServer

APP = "http://app.example:3000"
KEY = "k-one"


def _preflight(http: httpx.Client, path: str, origin: str, method: str = "POST",
               headers: str = "authorization,content-type") -> httpx.Response:
    return http.options(path, headers={"Origin": origin, "Access-Control-Request-Method": method,
                                       "Access-Control-Request-Headers": headers})


def test_without_origins_no_page_elsewhere_may_read_an_answer(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url) as http:
        response = http.get("/v1/sessions", headers={"Origin": APP})
        assert response.status_code == 200 and "access-control-allow-origin" not in response.headers
        refused = _preflight(http, "/v1/sessions", APP)
        assert refused.status_code == 405 and "access-control-allow-origin" not in refused.headers
        assert refused.json()["error"] == "method_not_allowed"


def test_a_named_origin_is_allowed_and_the_key_still_needed(make_server: object, tud_jpegs: list[bytes]) -> None:
    live: LiveServer = make_server(cors_origins=f"{APP}, http://localhost:5173", api_keys=KEY)  # type: ignore
    with httpx.Client(base_url=live.url) as http:
        ok = _preflight(http, "/v1/sessions/abc/frames", APP)  # no key: a browser never sends one on a preflight
        assert ok.status_code == 200, ok.text
        assert ok.headers["access-control-allow-origin"] == APP
        assert set(ok.headers["access-control-allow-methods"].replace(" ", "").split(",")) >= {"GET", "POST",
                                                                                              "PATCH", "DELETE"}
        assert "authorization" in ok.headers["access-control-allow-headers"].lower()
        assert "x-api-key" in ok.headers["access-control-allow-headers"].lower()

        created = http.post("/v1/sessions", headers={"Origin": APP, "Authorization": f"Bearer {KEY}"})
        assert created.status_code == 201 and created.headers["access-control-allow-origin"] == APP
        assert "retry-after" in created.headers["access-control-expose-headers"].lower()
        sid = created.json()["session_id"]
        frame = http.post(f"/v1/sessions/{sid}/frames", content=tud_jpegs[0],
                          headers={"Origin": APP, "Content-Type": "image/jpeg", "X-API-Key": KEY})
        assert frame.status_code == 200 and frame.headers["access-control-allow-origin"] == APP
        # an error is readable by the page too: it can show what was wrong
        unauthorized = http.get("/v1/sessions", headers={"Origin": APP})
        assert unauthorized.status_code == 401 and unauthorized.headers["access-control-allow-origin"] == APP
        assert unauthorized.json()["error"] == "unauthorized"
        other = http.get("/v1/sessions", headers={"Origin": "https://evil.example", "X-API-Key": KEY})
        assert other.status_code == 200 and "access-control-allow-origin" not in other.headers


def test_a_refused_preflight_says_what_and_what_is_allowed(make_server: object) -> None:
    live: LiveServer = make_server(cors_origins=APP)  # type: ignore[operator]
    with httpx.Client(base_url=live.url) as http:
        origin = _preflight(http, "/v1/sessions", "https://evil.example")
        assert origin.status_code == 400 and "access-control-allow-origin" not in origin.headers
        body = origin.json()
        assert body["error"] == "cors_refused" and body["received"] == "https://evil.example"
        assert body["expected"] == [APP] and "GSDT_CORS_ORIGINS" in body["detail"]
        header = _preflight(http, "/v1/sessions", APP, headers="x-custom")
        assert header.status_code == 400
        assert header.json()["received"] == "x-custom" and "Authorization" in header.json()["expected"]
        method = _preflight(http, "/v1/sessions", APP, method="PUT")
        assert method.status_code == 400 and method.json()["received"] == "PUT"
        assert http.get("/healthz").status_code == 200  # the server carries on


def test_any_origin_with_a_star(make_server: object) -> None:
    live: LiveServer = make_server(cors_origins="*")  # type: ignore[operator]
    with httpx.Client(base_url=live.url) as http:
        assert _preflight(http, "/v1/sessions", "https://anywhere.example").status_code == 200
        response = http.get("/v1/sessions", headers={"Origin": "https://anywhere.example"})
        assert response.headers["access-control-allow-origin"] == "*"


@pytest.mark.parametrize("origins", ["https://app.example/", "app.example", "https://app.example/path", "ftp://x"])
def test_an_origin_that_can_never_match_is_refused_at_start(origins: str) -> None:
    with pytest.raises(ValidationError, match="scheme and host, no path or trailing slash"):
        Settings(cors_origins=origins)


class _Page(BaseHTTPRequestHandler):
    """An empty page of another origin (this server's port), for the browser to run ``fetch`` from."""

    def do_GET(self) -> None:
        body = b"<!doctype html><title>app</title><body>app</body>"
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:
        pass


@pytest.fixture
def page() -> Iterator[str]:
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _Page)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()
        httpd.server_close()


# a page's script: create a session with the key, send one JPEG (base64 in, bytes out), report what came back
FETCH = """
const [url, key, jpeg, done] = arguments;
const bytes = Uint8Array.from(atob(jpeg), c => c.charCodeAt(0));
(async () => {
  try {
    const auth = {"Authorization": "Bearer " + key};
    const session = await (await fetch(url + "/v1/sessions", {method: "POST", headers: auth})).json();
    const frame = await fetch(url + "/v1/sessions/" + session.session_id + "/frames",
                              {method: "POST", headers: {...auth, "Content-Type": "image/jpeg"}, body: bytes});
    done({status: frame.status, result: await frame.json()});
  } catch (e) { done({failed: String(e)}); }
})();
"""


def test_a_page_on_another_origin_tracks_through_fetch(make_server: object, page: str,
                                                        tud_jpegs: list[bytes]) -> None:
    import base64

    require_browser()
    allowed: LiveServer = make_server(cors_origins=page, api_keys=KEY)  # type: ignore[operator]
    closed: LiveServer = make_server(api_keys=KEY)  # type: ignore[operator]
    jpeg = base64.b64encode(tud_jpegs[0]).decode()
    with chromium() as driver:
        driver.get(page)
        got = driver.execute_async_script(FETCH, allowed.url, KEY, jpeg)
        assert got.get("status") == 200, got
        assert got["result"]["frame_index"] == 1 and isinstance(got["result"]["tracks"], list)
        refused = driver.execute_async_script(FETCH, closed.url, KEY, jpeg)
        assert "failed" in refused and "fetch" in refused["failed"].lower(), refused  # the browser's CORS block
