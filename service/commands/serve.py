"""``gsdt serve``: run the tracking service (one process; settings from ``GSDT_*`` variables)."""

from __future__ import annotations

import argparse
import faulthandler
import signal
import sys
from types import FrameType


class _Terminated(Exception):
    """SIGTERM, re-raised by uvicorn after its graceful shutdown."""


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise _Terminated()


def _stack_dumps_on_sigusr1() -> bool:
    """``kill -USR1 PID`` (``docker kill -s USR1``) writes every thread's Python stack to stderr and the server
    carries on: what a replica that seems stuck (a request that never answers, a stop that never ends) is doing.
    False where the platform has no SIGUSR1."""
    if not hasattr(signal, "SIGUSR1"):
        return False
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    return True


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the tracking service (REST + WebSocket)",
        description="Run the tracking service. Every setting also reads a GSDT_* environment variable "
        "(GSDT_WEIGHTS, GSDT_DEVICE, GSDT_INPUT_SIZE, GSDT_MAX_SESSIONS, GSDT_SESSION_TTL_S, GSDT_MAX_BATCH, "
        "GSDT_MAX_BATCH_WAIT_MS, GSDT_MAX_IMAGE_BYTES, GSDT_MAX_IMAGE_PIXELS, GSDT_API_KEYS, GSDT_HOST, "
        "GSDT_PORT, ...); flags given here win.",
        epilog="Signals: SIGTERM (docker stop) drains it: /readyz answers 503, every stream's received frames are "
        "answered and its WebSocket closed 1012 (at most GSDT_DRAIN_TIMEOUT_S), then it exits 0. SIGUSR1 (docker "
        "kill -s USR1) writes every thread's Python stack to stderr and it carries on.",
    )
    p.add_argument("--host", default=None, help="address to bind (default: GSDT_HOST or 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port to bind (default: GSDT_PORT or 8000)")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes; must be 1: sessions live in the process's memory (scale with more containers "
        "behind a balancer that keeps a session on one of them)",
    )
    p.add_argument("--weights", default=None, help="checkpoint (default: GSDT_WEIGHTS or the bundled model)")
    p.add_argument("--device", default=None, help="torch device (default: GSDT_DEVICE or cpu)")
    p.add_argument("--log-level", default=None, choices=["critical", "error", "warning", "info", "debug"])
    p.add_argument("--log-format", default=None, choices=["text", "json"],
                   help="text: uvicorn's lines; json: one JSON object per line, with the request id (default: "
                   "GSDT_LOG_FORMAT or text)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from service.app import create_app
    from service.draining import draining_server
    from service.server import uvicorn_config
    from service.settings import Settings

    if args.workers != 1:
        print(
            f"gsdt serve: error: --workers must be 1, got {args.workers}: each session's tracker state lives in "
            "the process that created it; run more containers behind a session-affine balancer instead",
            file=sys.stderr,
        )
        return 2
    overrides = {
        key: value
        for key, value in {
            "host": args.host,
            "port": args.port,
            "weights": args.weights,
            "device": args.device,
            "log_level": args.log_level,
            "log_format": args.log_format,
        }.items()
        if value is not None
    }
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        print(f"gsdt serve: error: invalid settings:\n{exc}", file=sys.stderr)
        return 2
    app = create_app(settings)
    server = draining_server(app, uvicorn_config(app, settings))
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    dumps = _stack_dumps_on_sigusr1()
    try:
        server.run()
    except (KeyboardInterrupt, _Terminated):
        pass  # uvicorn has shut down gracefully, then re-raised the signal it caught
    finally:
        signal.signal(signal.SIGTERM, previous)
        if dumps:
            faulthandler.unregister(signal.SIGUSR1)
    return 0 if server.started else 1
