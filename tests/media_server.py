"""A real HTTP server on 127.0.0.1 for stream-source tests: files from a folder, and an endless MJPEG stream.

``GET /<file>`` serves the file; ``GET /live.mjpg`` serves the given JPEG frames over and over as
``multipart/x-mixed-replace`` (what IP cameras send), ``fps`` a second, until the client goes away; with
``?frames=N`` it drops the connection after N frames (a camera that reboots), and with ``?connections=M`` it answers
503 from the (M + 1)-th connection on (a camera that does not come back).
"""

from __future__ import annotations

import functools
import http.server
import threading
import time
import urllib.parse
from pathlib import Path
from types import TracebackType
from typing import Any

LIVE_PATH = "/live.mjpg"


class _Handler(http.server.SimpleHTTPRequestHandler):
    jpegs: list[bytes] = []
    fps: float = 25.0

    def log_message(self, format: str, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        url = urllib.parse.urlsplit(self.path)
        if url.path != LIVE_PATH:
            super().do_GET()
            return
        query = {key: int(values[0]) for key, values in urllib.parse.parse_qs(url.query).items()}
        server = self.server
        assert isinstance(server, _Server)
        with server.lock:
            server.live_connections += 1
            refused = server.live_connections > query.get("connections", server.live_connections)
        if refused:
            self.send_error(503, "the camera is off")
            return
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.end_headers()
        k = 0
        try:
            while k < query.get("frames", k + 1):
                data = self.jpegs[k % len(self.jpegs)]
                k += 1
                self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(data)
                                 + data + b"\r\n")
                time.sleep(1.0 / self.fps)
        except (BrokenPipeError, ConnectionResetError):
            return


class _Server(http.server.ThreadingHTTPServer):
    """Counts the live connections it has taken (``?connections=M``)."""

    daemon_threads = True

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.lock = threading.Lock()
        self.live_connections = 0


class MediaServer:
    """``with MediaServer(folder, jpegs) as server: server.url("video.avi")``; stops (and its threads) on exit."""

    def __init__(self, folder: Path, jpegs: list[bytes], fps: float = 25.0) -> None:
        handler = type("Handler", (_Handler,), {"jpegs": jpegs, "fps": fps})
        self._server = _Server(("127.0.0.1", 0), functools.partial(handler, directory=str(folder)))
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    def url(self, name: str) -> str:
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}/{name.lstrip('/')}"

    @property
    def live_url(self) -> str:
        return self.url(LIVE_PATH)

    def __enter__(self) -> MediaServer:
        self._thread.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self._server.shutdown()
        self._server.server_close()
