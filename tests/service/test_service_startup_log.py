"""``gsdt serve`` says in its log what it loaded: the weights, the network, precision, device, its settings
(API keys redacted)."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from gsdt_core.models.checkpoint import save_checkpoint
from gsdt_core.pipeline import Engine

REPO = Path(__file__).resolve().parents[2]
KEYS = "first-secret-key,second-secret-key"


@pytest.fixture(scope="module")
def weights(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("weights") / "startup-log-test.pt"
    save_checkpoint(engine.model, path)
    return path


def _serve_and_stop(env: dict[str, str]) -> str:
    """Run ``gsdt serve`` until it is ready, stop it as a container runtime does, and return its log."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=REPO, env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 180
        while True:
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "gsdt serve did not become ready"
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert proc.returncode == 0, out.decode()
    return out.decode()


def test_serve_logs_the_model_configuration_precision_device_and_settings(weights: Path, engine: Engine) -> None:
    log = _serve_and_stop({
        "GSDT_WEIGHTS": str(weights), "GSDT_API_KEYS": KEYS, "GSDT_WARMUP": "false", "GSDT_TORCH_THREADS": "1",
        "GSDT_MAX_SESSIONS": "7", "GSDT_LOG_LEVEL": "info", "GSDT_PRECISION": "fp32",
    })
    config = engine.config
    assert f"model weights: {weights} (" in log and f"config '{config.name}'" in log
    assert re.search(
        rf"backbone {config.backbone.value} \(neck {config.neck.value}\), GNN {config.gnn_type.value} x "
        rf"{config.num_gnn_layers} layers .*input {config.input_width}x{config.input_height}",
        log,
    ), log
    assert "precision fp32 on device cpu, 1 torch threads" in log
    settings_line = next(line for line in log.splitlines() if "settings: {" in line)
    settings = json.loads(settings_line.split("settings: ", 1)[1])
    assert settings["weights"] == str(weights) and settings["max_sessions"] == 7 and settings["device"] == "cpu"
    assert settings["min_image_side"] == 32 and settings["warmup"] is False and settings["precision"] == "fp32"
    assert settings["api_keys"] == ["<redacted>", "<redacted>"]
    assert "secret-key" not in log
    ready = "gsdt service ready: max_batch=2, max_sessions=7, authentication on (2 keys), at most 3 sessions per key"
    assert ready in log
    # the order an operator reads: what was loaded, then ready, then uvicorn's own lines
    assert log.index("model weights:") < log.index("gsdt service ready") < log.index("Uvicorn running on")
