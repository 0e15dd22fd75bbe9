"""Helpers of the service tests: a small engine that detects, a live uvicorn server, reference runs."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType

import cv2
import httpx
import numpy as np
import torch

from api_schemas import FrameResponse
from gsdt_core.config import ModelConfig
from gsdt_core.pipeline import Engine, FrameResult, StreamOptions, StreamState
from service.app import create_app
from service.draining import DrainingServer, drain
from service.server import uvicorn_config
from service.settings import Settings

DATA = Path(__file__).resolve().parents[1] / "data" / "service"
TUD = DATA / "TUD-Stadtmitte"
MOT17_05 = DATA / "MOT17-05-FRCNN"
LARGE_JPEG = DATA / "large-1920x1080.jpg"

SMALL_CONFIG = ModelConfig(
    backbone="mobilenetv2",
    neck="conv",
    num_gnn_layers=1,
    head_conv=32,
    emb_dim=32,
    input_width=256,  # 640x480 frames fill 256x192 exactly: no letterbox padding, whose flat
    input_height=192,  # response would give peaks of equal scores
    name="service-test",
)


def detecting_engine(seed: int = 0) -> Engine:
    """The small random-init network, with heads turned so that it reports boxes of a person's size.

    Random heads give a flat heatmap and zero-sized boxes (all filtered by the tracker); scaling the heatmap
    logits spreads the scores and a constant size head gives 24x56-pixel boxes at the input. The forward
    pass, decoding and association are the real ones, so equal outputs mean equal computations.
    """
    engine = Engine.from_config(SMALL_CONFIG, device="cpu", seed=seed)
    with torch.no_grad():
        for head in engine.model.heads:
            head.hm[2].weight.mul_(100.0)
            head.hm[2].bias.fill_(-0.6)
            head.wh[2].weight.mul_(0.1)
            head.wh[2].bias.copy_(torch.tensor([6.0, 14.0]))
    return engine


def sequence_files(folder: Path) -> list[Path]:
    return sorted((folder / "img1").glob("*.jpg"))


def read_bgr(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None, path
    return image


def decode_images(blobs: Sequence[bytes]) -> list[np.ndarray]:
    """Encoded images (JPEG, PNG, WebP...) -> ``[H, W, 3]`` uint8 BGR each, as the server decodes them."""
    images = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in blobs]
    assert all(image is not None for image in images), "an image did not decode"
    return images


def run_in_process(
    engine: Engine, images: Sequence[np.ndarray], options: StreamOptions | None = None
) -> list[FrameResult]:
    """What ``gsdt track`` does: one stream, ``engine.step`` frame after frame."""
    state: StreamState = engine.new_stream(options or StreamOptions())
    return [engine.step(state, image) for image in images]


Summary = list[tuple[int, str, tuple[float, float, float, float], float]]


def summarize(tracks: Sequence[object]) -> Summary:
    """(id, state, box, score) of each track, in output order."""
    out: Summary = []
    for t in tracks:
        state = getattr(t.state, "value", t.state)  # type: ignore[attr-defined]
        out.append((int(t.track_id), str(state), tuple(float(v) for v in t.box), float(t.score)))  # type: ignore[attr-defined]
    return out


def assert_same_tracks(got: Sequence[object], expected: Sequence[object], atol: float = 1e-2) -> None:
    a, b = summarize(got), summarize(expected)
    assert [(i, s) for i, s, _, _ in a] == [(i, s) for i, s, _, _ in b]
    if a:
        np.testing.assert_allclose([x[2] for x in a], [x[2] for x in b], atol=atol)
        np.testing.assert_allclose([x[3] for x in a], [x[3] for x in b], atol=1e-3)


def assert_same_run(got: Sequence[FrameResponse], expected: Sequence[FrameResult], atol: float = 1e-2) -> None:
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        assert_same_tracks(g.tracks, e.tracks, atol)
    assert sum(len(e.tracks) for e in expected) > 0, "the reference run tracked nothing: the test would be void"


class GatedEngine:
    """The real engine behind a gate: ``step_batch`` waits for ``gate`` (to hold the worker still)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.config = engine.config
        self.device = engine.device
        self.prepare = engine.prepare
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()
        self.batch_sizes: list[int] = []

    def new_stream(self, options: StreamOptions | None = None) -> StreamState:
        return self.engine.new_stream(options)

    def step_batch(self, states: list[StreamState], images: list[np.ndarray]) -> list[FrameResult]:
        self.entered.set()
        assert self.gate.wait(120), "the test never opened the gate"
        self.batch_sizes.append(len(states))
        return self.engine.step_batch(states, images)


class LiveServer:
    """A real uvicorn server on 127.0.0.1 (a free port, or ``port``: e.g. a restart of a stopped one), in a
    thread, serving ``create_app``."""

    def __init__(self, settings: Settings, engine: object, port: int = 0, **uvicorn_overrides: object) -> None:
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._socket.bind(("127.0.0.1", port))
        self.port = self._socket.getsockname()[1]
        self.settings = settings.model_copy(update={"host": "127.0.0.1", "port": self.port})
        self.app = create_app(self.settings, engine=engine)  # type: ignore[arg-type]
        config = uvicorn_config(self.app, self.settings, **{"log_level": "warning", **uvicorn_overrides})
        self.server = DrainingServer(config, lambda: drain(self.app))  # as gsdt serve runs it
        self._thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [self._socket]}, name="uvicorn-test", daemon=True
        )

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def running(self) -> bool:
        """The server's thread is alive (it ends when the server stops, e.g. after a drain)."""
        return self._thread.is_alive()

    def __enter__(self) -> LiveServer:
        self._thread.start()
        deadline = time.monotonic() + 120
        while not self.server.started:
            if not self._thread.is_alive():
                raise RuntimeError("the test server stopped while starting")
            if time.monotonic() > deadline:
                raise RuntimeError("the test server did not start")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        """Stop the server (uvicorn's graceful exit) and close its socket; the port is free again."""
        self.server.should_exit = True
        self._thread.join(60)
        self._socket.close()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


_SAMPLE = re.compile(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})?\s+([-+0-9.eEinfNa]+)$")


def metric_values(text: str) -> dict[str, float]:
    """``{'name{labels}': value}`` of a Prometheus text exposition."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        m = _SAMPLE.match(line.strip())
        if m:
            out[m.group(1) + (m.group(2) or "")] = float(m.group(3))
    return out


def metrics(url: str, headers: dict[str, str] | None = None) -> dict[str, float]:
    response = httpx.get(f"{url}/metrics", headers=headers, timeout=30)
    response.raise_for_status()
    return metric_values(response.text)


def wait_for(predicate: Callable[[], bool], what: str, deadline_s: float = 60.0) -> None:
    """Poll until ``predicate()`` holds (a generous deadline only guards against hanging forever)."""
    end = time.monotonic() + deadline_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.02)


def foreground_sigint() -> None:
    """A ``preexec_fn`` giving the child SIGINT as a foreground job on a terminal has it: a shell that starts a run in
    the background (``&``, no job control) passes SIGINT down ignored, and Python then installs no
    KeyboardInterrupt for it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def stop_after_frames(process: subprocess.Popen[str], rows: Path, frames: int, stop: signal.Signals,
                      deadline_s: float = 90.0) -> tuple[str, str]:
    """Once the MOT rows that a running command writes to ``rows`` hold ``frames`` distinct frame numbers, send it
    ``stop`` (SIGINT, SIGTERM); its ``(stdout, stderr)`` when it has ended. Fails where it ended before."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end and process.poll() is None:
        if rows.is_file() and len({line.split(",")[0] for line in rows.read_text().splitlines()}) >= frames:
            break
        time.sleep(0.2)
    assert process.poll() is None, process.communicate()[1]
    process.send_signal(stop)
    return process.communicate(timeout=60)
