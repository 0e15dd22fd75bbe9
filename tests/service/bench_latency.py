"""Latency of one frame: in-process ``engine.step`` against REST and WebSocket (not collected by pytest).

    .venv/bin/python tests/service/bench_latency.py [small|light] [FRAMES]

``small`` is the test network (256x192), ``light`` the CPU serving configuration (768x576), both random-init
(the cost does not depend on the weights). The server runs as ``gsdt serve`` in its own process; the paths
are interleaved frame by frame so that load from other processes hits each of them alike.
"""

from __future__ import annotations

import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path

import cv2
import httpx
import numpy as np

from gsdt_core.config import light_config
from gsdt_core.models.checkpoint import save_checkpoint
from gsdt_core.pipeline import Engine, StreamOptions
from service.client import StreamClient, TrackingClient

sys.path.insert(0, str(Path(__file__).resolve().parent))
from service_helpers import SMALL_CONFIG, TUD, detecting_engine, sequence_files

WARM_UP = 5
PATHS = (
    "in-process step (main thread)",
    "in-process imdecode + step (thread)",
    "REST image/jpeg",
    "REST msgpack raw array",
    "WebSocket image/jpeg",
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main(which: str = "small", frames: int = 30) -> None:
    files = [p for p in sorted((Path("/work/shared/data/TUD-Stadtmitte") / "img1").glob("*.jpg"))]
    files = (files or sequence_files(TUD))[: frames + WARM_UP]
    jpegs = [f.read_bytes() for f in files]
    images = [cv2.imread(str(f)) for f in files]
    engine = detecting_engine() if which == "small" else Engine.from_config(light_config())
    config = SMALL_CONFIG if which == "small" else light_config()
    weights = Path(tempfile.mkdtemp()) / f"{which}.pt"
    save_checkpoint(engine.model, weights)
    port = _free_port()
    env = {**os.environ, "GSDT_WEIGHTS": str(weights), "GSDT_LOG_LEVEL": "warning"}
    server = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port)], env=env)
    url = f"http://127.0.0.1:{port}"
    while True:
        try:
            if httpx.get(f"{url}/readyz").status_code == 200:
                break
        except httpx.TransportError:
            time.sleep(0.2)
    wall: dict[str, list[float]] = {p: [] for p in PATHS}
    served: dict[str, list[dict[str, float]]] = {p: [] for p in PATHS}
    pool = ThreadPoolExecutor(1)

    def timed(path: str, call: Callable[[], object]) -> None:
        start = time.perf_counter()
        result = call()
        wall[path].append((time.perf_counter() - start) * 1000.0)
        if hasattr(result, "timings_ms"):
            served[path].append(result.timings_ms)

    try:
        with TrackingClient(url) as client:
            main_state, thread_state = engine.new_stream(StreamOptions()), engine.new_stream(StreamOptions())
            rest_jpeg, rest_raw, ws_session = (client.create_session().session_id for _ in range(3))
            with StreamClient.connect(url, ws_session) as stream:

                def over_ws(jpeg: bytes) -> object:
                    stream.send(jpeg)
                    return stream.recv(120)

                def in_thread(jpeg: bytes) -> object:
                    return pool.submit(
                        lambda: engine.step(thread_state, cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR))
                    ).result()

                # Each call is bound to this frame's data (partial), not to the loop variables.
                for index, (jpeg, image) in enumerate(zip(jpegs, images, strict=True), start=1):
                    timed(PATHS[0], partial(engine.step, main_state, image))
                    timed(PATHS[1], partial(in_thread, jpeg))
                    timed(PATHS[2], partial(client.track, rest_jpeg, jpeg, frame_index=index))
                    timed(PATHS[3], partial(client.track, rest_raw, image, frame_index=index))
                    timed(PATHS[4], partial(over_ws, jpeg))
    finally:
        server.terminate()
        server.wait(30)
    print(
        f"model '{which}' ({config.backbone.value}, input {config.input_width}x{config.input_height}); "
        f"{images[0].shape[1]}x{images[0].shape[0]} JPEG frames; {frames} frames after {WARM_UP} warm-up; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    for path in PATHS:
        xs = sorted(wall[path][WARM_UP:])
        line = f"  {path:38s} median {statistics.median(xs):7.1f} ms   p90 {xs[int(0.9 * (len(xs) - 1))]:7.1f} ms"
        if served[path] and "engine" in served[path][0] and "total" in served[path][0] and path != PATHS[0]:
            engine_ms = statistics.median(t["engine"] for t in served[path][WARM_UP:])
            total_ms = statistics.median(t["total"] for t in served[path][WARM_UP:])
            line += f"   (server: engine {engine_ms:6.1f} ms, total {total_ms:6.1f} ms)"
        print(line)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "small", int(sys.argv[2]) if len(sys.argv) > 2 else 30)
