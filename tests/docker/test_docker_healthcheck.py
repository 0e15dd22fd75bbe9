"""docker/healthcheck.py, the image's HEALTHCHECK: the URL it probes and its exit status against a live server."""

from __future__ import annotations

import http.server
import importlib.util
import socket
import threading
from pathlib import Path

import pytest

PATH = Path(__file__).resolve().parents[2] / "docker" / "healthcheck.py"


@pytest.fixture()
def healthcheck():
    spec = importlib.util.spec_from_file_location("docker_healthcheck", PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    ("host", "port", "url"),
    [
        (None, None, "http://127.0.0.1:8000/healthz"),
        ("0.0.0.0", "9000", "http://127.0.0.1:9000/healthz"),
        ("::", "8000", "http://127.0.0.1:8000/healthz"),
        ("10.1.2.3", "8080", "http://10.1.2.3:8080/healthz"),
        ("fd00::5", "8000", "http://[fd00::5]:8000/healthz"),
    ],
)
def test_probe_url(healthcheck, monkeypatch, host, port, url):
    for var, value in (("GSDT_HOST", host), ("GSDT_PORT", port)):
        if value is None:
            monkeypatch.delenv(var, raising=False)
        else:
            monkeypatch.setenv(var, value)
    assert healthcheck.probe_url() == url


class _Handler(http.server.BaseHTTPRequestHandler):
    def do_GET(self):  # the name http.server dispatches GET to
        status = 200 if self.path == "/healthz" and self.server.healthy else 503
        self.send_response(status)
        self.send_header("Content-Length", "2")
        self.end_headers()
        self.wfile.write(b"{}")

    def log_message(self, *args):
        pass


@pytest.mark.parametrize("healthy", [True, False])
def test_exit_status_against_a_server(healthcheck, monkeypatch, healthy):
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    server.healthy = healthy
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        monkeypatch.setenv("GSDT_HOST", "0.0.0.0")
        monkeypatch.setenv("GSDT_PORT", str(server.server_address[1]))
        assert healthcheck.main() == (0 if healthy else 1)
    finally:
        server.shutdown()
        server.server_close()


def test_nothing_listening_is_unhealthy(healthcheck, monkeypatch):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again when the probe runs
    monkeypatch.setenv("GSDT_HOST", "127.0.0.1")
    monkeypatch.setenv("GSDT_PORT", str(port))
    assert healthcheck.main() == 1
