"""Stopping a replica without losing a stream's frames: the first SIGTERM (or SIGINT) drains, then the server stops.

Draining: ``/readyz`` answers 503 (``"shutting down"``), so the balancer takes the replica out; a new WebSocket is
closed at once with 1012 ``shutting_down``; each attached stream reads nothing more, answers the frames it has
received and closes with 1012 and ``last_frame_index``, so its client reconnects (to another replica, with the
session store) and resumes after that frame. REST requests are served as before. A stream still busy after
``GSDT_DRAIN_TIMEOUT_S`` (``Settings.drain_timeout_s``) is closed the same way with what it answered; uvicorn's own
graceful shutdown follows.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import Awaitable, Callable
from types import FrameType

import uvicorn
from fastapi import FastAPI

from service.errors import WS_CLOSE_SERVICE_RESTART

log = logging.getLogger(__name__)


async def drain(app: FastAPI, timeout_s: float | None = None) -> None:
    """Refuse new streams, end the attached ones after the frames they received (1012), readiness 503; a stream
    not done after ``timeout_s`` (None: the settings' ``drain_timeout_s``) is closed with what it answered."""
    runtime = getattr(app.state, "runtime", None)
    if runtime is None:
        return
    if timeout_s is None:
        timeout_s = runtime.settings.drain_timeout_s
    runtime.draining = True
    streams = list(runtime.streams)
    log.info("stopping: draining %d WebSocket stream(s) (at most %g s)", len(streams), timeout_s)
    for stream in streams:
        stream.drain()
    if streams:
        waits = [asyncio.ensure_future(s.finished.wait()) for s in streams]
        await asyncio.wait(waits, timeout=timeout_s)
        for wait in waits:
            wait.cancel()  # those of the streams still busy: closed below
    late = [s for s in streams if not s.finished.is_set()]
    for stream in late:
        await stream.close(WS_CLOSE_SERVICE_RESTART, stream.shutdown_reason())
    if late:
        log.warning("stopping: %d stream(s) were still busy after %g s and were closed", len(late), timeout_s)


class DrainingServer(uvicorn.Server):
    """uvicorn's server whose first stop signal drains the app (:func:`drain`) before uvicorn's own graceful
    shutdown; a second signal during the drain stops at once, as it does under uvicorn."""

    def __init__(self, config: uvicorn.Config, drain: Callable[[], Awaitable[None]]) -> None:
        super().__init__(config)
        self._drain = drain
        self._loop: asyncio.AbstractEventLoop | None = None
        self._draining = False

    async def serve(self, sockets: list[socket.socket] | None = None) -> None:
        self._loop = asyncio.get_running_loop()
        await super().serve(sockets)

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        """Called for SIGTERM / SIGINT (in the main thread), or by a test from any thread."""
        loop = self._loop
        if self._draining or loop is None or not self.started or loop.is_closed():
            super().handle_exit(sig, frame)
            return
        self._draining = True
        loop.call_soon_threadsafe(lambda: loop.create_task(self._drain_then_exit(sig), name="gsdt-drain"))

    async def _drain_then_exit(self, sig: int) -> None:
        try:
            await self._drain()
        except Exception:
            log.exception("draining failed; stopping anyway")
        finally:
            super().handle_exit(sig, None)


def draining_server(app: FastAPI, config: uvicorn.Config) -> DrainingServer:
    """The server ``gsdt serve`` runs: ``config``'s uvicorn, draining ``app`` on the first stop signal."""
    return DrainingServer(config, lambda: drain(app))

