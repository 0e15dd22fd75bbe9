"""``GET /viewer`` over HTTP (the browser itself: test_viewer_browser.py): the page and its two files, same origin
only, public while the API stays behind its keys, and inside a built wheel. The WebSocket key subprotocol the page
authenticates with: test_service_auth.py."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import httpx

from service_helpers import LiveServer

ROOT = Path(__file__).resolve().parents[2]
STATIC = ROOT / "service" / "static" / "viewer"
SHIPPED = ("index.html", "viewer.js", "viewer.css")
# an absolute URL, or a protocol-relative one in an attribute
EXTERNAL = re.compile(r"""\b(?:https?|wss?|ftp):/*[a-z0-9]|(?:src|href|action)\s*=\s*["']?\s*//""", re.IGNORECASE)


def test_the_page_and_its_files(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as http:
        page = http.get("/viewer")
        assert page.status_code == 200
        assert page.headers["content-type"] == "text/html; charset=utf-8"
        csp = page.headers["content-security-policy"]
        assert "default-src 'none'" in csp and "connect-src 'self'" in csp and "script-src 'self'" in csp
        assert page.headers["x-content-type-options"] == "nosniff"
        slash = http.get("/viewer/")
        assert slash.status_code == 307 and slash.headers["location"].endswith("/viewer")  # relative URLs hold
        # the page names its script and style relative to itself (a path prefix in front of the service works)
        assert 'src="viewer/viewer.js"' in page.text and 'href="viewer/viewer.css"' in page.text
        for name, media in (("viewer.js", "text/javascript"), ("viewer.css", "text/css")):
            asset = http.get(f"/viewer/{name}")
            assert asset.status_code == 200 and asset.headers["content-type"].startswith(media)
            assert asset.content == (STATIC / name).read_bytes()
        for missing in ("screenshot.png", "index.html", "nope.js", "..%2F..%2Fservice%2Fapp.py"):
            refused = http.get(f"/viewer/{missing}")
            assert refused.status_code == 404, missing
            body = refused.json()
            assert body["error"] == "not_found", body
            if "%" not in missing:  # one name the route saw: it says which there are
                assert body["expected"] == "viewer.css or viewer.js", body


def test_no_external_url_anywhere_in_the_viewer() -> None:
    """No CDN, font or anything else fetched from elsewhere: the page works offline, and the CSP would block it."""
    for name in SHIPPED:
        text = (STATIC / name).read_text()
        found = EXTERNAL.findall(text)
        assert not found, f"{name} names {found}"
        if name.endswith(".css"):
            assert "@import" not in text and "url(" not in text, name


def test_the_page_is_public_and_the_api_is_not(make_server: object) -> None:
    live: LiveServer = make_server(api_keys=("k-viewer",))  # type: ignore[operator]
    with httpx.Client(base_url=live.url, timeout=30) as http:
        assert http.get("/viewer").status_code == 200
        assert http.get("/viewer/viewer.js").status_code == 200
        assert http.post("/v1/sessions").status_code == 401
        assert http.post("/v1/sessions", headers={"Authorization": "Bearer k-viewer"}).status_code == 201


def test_a_built_wheel_ships_the_viewer(tmp_path: Path) -> None:
    """pyproject's package-data: an installed wheel (and so the container) has the page, script and style."""
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for folder in ("service", "api_schemas", "gsdt_core"):
        shutil.copytree(ROOT / folder, src / folder, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(tmp_path),
         str(src)],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("gsdt-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in SHIPPED:
        assert f"service/static/viewer/{name}" in names, f"{name} is not in the wheel"
    assert "service/static/viewer/screenshot.png" not in names  # the README's picture stays in the repository
