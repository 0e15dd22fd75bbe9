"""A real HTTP server on 127.0.0.1 for stream-source tests: files from a folder, and an endless MJPEG stream.

``GET /<file>`` serves the file; ``GET /live.mjpg`` serves the given JPEG frames over and over as
``multipart/x-mixed-replace`` (what IP cameras send), ``fps`` a second, until the client goes away.
"""

from __future__ import annotations

import functools
import http.server
import threading
import time
from pathlib import Path
from types import TracebackType

LIVE_PATH = "/live.mjpg"


class _Handler(http.server.SimpleHTTPRequestHandler):
    jpegs: list[bytes] = []
    fps: float = 25.0

    def log_message(self, format: str, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        if self.path != LIVE_PATH:
            super().do_GET()
            return
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.end_headers()
        k = 0
        try:
            while True:
                data = self.jpegs[k % len(self.jpegs)]
                k += 1
                self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(data)
                                 + data + b"\r\n")
                time.sleep(1.0 / self.fps)
        except (BrokenPipeError, ConnectionResetError):
            return


class MediaServer:
    """``with MediaServer(folder, jpegs) as server: server.url("video.avi")``; stops (and its threads) on exit."""

    def __init__(self, folder: Path, jpegs: list[bytes], fps: float = 25.0) -> None:
        handler = type("Handler", (_Handler,), {"jpegs": jpegs, "fps": fps})
        self._server = http.server.ThreadingHTTPServer(
            ("127.0.0.1", 0), functools.partial(handler, directory=str(folder))
        )
        self._server.daemon_threads = True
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
