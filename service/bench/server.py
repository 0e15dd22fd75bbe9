"""The benchmark's server: a real uvicorn server in a subprocess on 127.0.0.1 (``BenchServer``), and what runs in
that subprocess (``python -m service.bench.server --serve SPEC_JSON``): it builds the benchmark engine
(``gsdt_core.bench.make_engines``: the same network as the model-only figures), warms it up before it listens, and
serves ``service.app.create_app``."""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from gsdt_core.procfs import proc_status_mib

READY_LINE = "GSDT-BENCH-SERVER-READY"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class RssSampler:
    """Samples a process's RSS in a thread; ``peak`` is the largest seen."""

    def __init__(self, pid: int, interval_s: float = 0.02) -> None:
        self.pid, self.interval_s, self.peak = pid, interval_s, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, proc_status_mib(self.pid, "VmRSS") or 0.0)
            self._stop.wait(self.interval_s)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)


class BenchServer:
    """The server subprocess: ``with BenchServer(spec) as srv: srv.url``.

    ``spec``: ``{"config": ModelConfig dict, "variant": str, "weights": str | None, "threads": int | None,
    "max_batch": int, "warmup_batches": [int]}``.
    """

    def __init__(self, spec: dict, start_timeout_s: float = 240.0) -> None:
        self.spec = dict(spec)
        self.port = _free_port()
        self.spec["port"] = self.port
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen[str] | None = None
        self.startup_s = 0.0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> BenchServer:
        start = time.perf_counter()
        env = dict(os.environ)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.bench.server", "--serve", json.dumps(self.spec)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )
        ready = threading.Event()
        lines: list[str] = []

        def read() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:
                lines.append(line)
                if line.startswith(READY_LINE):
                    ready.set()

        threading.Thread(target=read, name="bench-server-stdout", daemon=True).start()
        deadline = time.monotonic() + self.start_timeout_s
        while not ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                err = self.proc.stderr.read() if self.proc.stderr and self.proc.poll() is not None else ""
                self.__exit__(None, None, None)
                raise RuntimeError(f"the benchmark server did not start: {err[-2000:]}")
        self.startup_s = time.perf_counter() - start
        return self

    def rss_mb(self) -> float:
        return (proc_status_mib(self.proc.pid, "VmRSS") or 0.0) if self.proc else 0.0

    def hwm_mb(self) -> float:
        return (proc_status_mib(self.proc.pid, "VmHWM") or 0.0) if self.proc else 0.0

    def __exit__(self, *exc: object) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        if self.proc.stderr:
            threading.Thread(target=self.proc.stderr.read, daemon=True).start()


def serve(spec: dict) -> int:
    """The server process: build and warm up the engine, then serve until SIGINT/SIGTERM."""
    import torch
    import uvicorn

    from gsdt_core.bench import make_engines
    from gsdt_core.config import ModelConfig
    from gsdt_core.pipeline import Engine
    from service.app import create_app
    from service.server import uvicorn_config
    from service.settings import Settings

    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    cfg = ModelConfig.from_dict(spec["config"])

    def build(_settings: Settings) -> Engine:
        # Built by the app's lifespan on a thread that then ends, as the service builds its own (service.threads)
        engine = make_engines(cfg, [spec["variant"]], weights=spec.get("weights"),
                              device=spec.get("device", "cpu"))[spec["variant"]]
        # as the service runs without GSDT_INPUT_SIZE: each session's input size its own (auto)
        engine.auto_input_size = bool(spec.get("auto_input_size", True))
        engine.warmup(batch_sizes=tuple(spec.get("warmup_batches", (1,))), frames=2)
        return engine

    # Passed only when set: an unset max_batch is the service's own default (1 on a CPU, 8 on a GPU).
    batch: dict[str, Any] = {"max_batch": int(spec["max_batch"])} if spec.get("max_batch") else {}
    settings = Settings(host="127.0.0.1", port=int(spec["port"]), device=spec.get("device", "cpu"), **batch,
                        max_sessions=max(64, int(spec.get("max_sessions", 64))), log_level="warning")
    app = create_app(settings, engine=build)
    server = uvicorn.Server(uvicorn_config(app, settings, log_level="warning"))

    def announce() -> None:
        while not server.started and not server.should_exit:
            time.sleep(0.02)
        if server.started:
            print(READY_LINE, flush=True)

    threading.Thread(target=announce, daemon=True).start()
    server.run()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="the gsdt bench server process (internal)")
    parser.add_argument("--serve", required=True, help="JSON spec")
    args = parser.parse_args(argv)
    return serve(json.loads(args.serve))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
