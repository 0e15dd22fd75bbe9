"""The single inference worker: a thread that batches frames of distinct sessions into one forward pass."""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from gsdt_core.letterbox import PreparedFrame
    from gsdt_core.pipeline import FrameResult, StreamState

log = logging.getLogger(__name__)


class BatchEngine(Protocol):
    def step_batch(self, states: list[StreamState],
                   images: list[np.ndarray | PreparedFrame]) -> list[FrameResult]: ...


class WorkerState(str, Enum):
    CREATED = "created"
    RUNNING = "running"
    STOPPING = "stopping"
    STOPPED = "stopped"
    FAILED = "failed"


class WorkerStopped(RuntimeError):
    """The worker is not running, so the frame was not processed."""


@dataclass(frozen=True)
class JobOutput:
    result: FrameResult
    batch_size: int
    queue_ms: float
    batch_ms: float


@dataclass(eq=False)
class _Job:
    key: str
    state: StreamState
    image: np.ndarray | PreparedFrame  # BGR uint8 [H, W, 3], or already resized by Engine.prepare
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[JobOutput]
    submitted: float = field(default_factory=time.perf_counter)


class InferenceWorker:
    """Runs ``engine.step_batch`` on one thread.

    A batch holds at most ``max_batch`` jobs, never two with the same key (session); after the first job
    arrives the worker waits up to ``max_wait_s`` for more, or less when every live session already has a
    job waiting (``live_streams``). Later jobs of a key already in the batch stay queued, in order.
    """

    def __init__(
        self,
        engine: BatchEngine,
        max_batch: int,
        max_wait_s: float,
        live_streams: Callable[[], int] | None = None,
        on_batch: Callable[[int, float], None] | None = None,
    ) -> None:
        self._engine = engine
        self._max_batch = max_batch
        self._max_wait_s = max_wait_s
        self._live_streams = live_streams
        self._on_batch = on_batch
        self._pending: deque[_Job] = deque()
        self._cond = threading.Condition()
        self._state = WorkerState.CREATED
        self._thread: threading.Thread | None = None

    @property
    def state(self) -> WorkerState:
        return self._state

    @property
    def running(self) -> bool:
        return self._state is WorkerState.RUNNING and self._thread is not None and self._thread.is_alive()

    def queue_depth(self) -> int:
        return len(self._pending)

    def start(self) -> None:
        with self._cond:
            if self._state is not WorkerState.CREATED:
                raise RuntimeError(f"worker can start once, it is {self._state.value}")
            self._state = WorkerState.RUNNING
        self._thread = threading.Thread(target=self._run, name="gsdt-inference", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> None:
        """Finish the running batch, fail the queued jobs, join the thread."""
        with self._cond:
            if self._state is WorkerState.RUNNING:
                self._state = WorkerState.STOPPING
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout_s)
        with self._cond:
            leftover = list(self._pending)
            self._pending.clear()
            if self._state is not WorkerState.FAILED:
                self._state = WorkerState.STOPPED
        for job in leftover:
            self._resolve(job, None, WorkerStopped("the service is shutting down"))

    def submit(self, key: str, state: StreamState,
               image: np.ndarray | PreparedFrame) -> asyncio.Future[JobOutput]:
        """Queue one frame; the future resolves on the calling event loop."""
        loop = asyncio.get_running_loop()
        job = _Job(key=key, state=state, image=image, loop=loop, future=loop.create_future())
        with self._cond:
            if self._state is not WorkerState.RUNNING:
                raise WorkerStopped(f"the inference worker is {self._state.value}")
            self._pending.append(job)
            self._cond.notify_all()
        return job.future

    # -- worker thread -------------------------------------------------------------------------------

    def _select(self) -> list[_Job]:
        chosen: list[_Job] = []
        keys: set[str] = set()
        for job in self._pending:
            if job.key in keys:
                continue
            chosen.append(job)
            keys.add(job.key)
            if len(chosen) >= self._max_batch:
                break
        return chosen

    def _enough(self, chosen: list[_Job]) -> bool:
        if len(chosen) >= self._max_batch:
            return True
        if self._live_streams is not None:
            try:
                return len(chosen) >= self._live_streams()
            except Exception:  # noqa: BLE001 - a probe must never stop the worker
                return False
        return False

    def _next_batch(self) -> list[_Job] | None:
        with self._cond:
            while not self._pending and self._state is WorkerState.RUNNING:
                self._cond.wait()
            if self._state is not WorkerState.RUNNING:
                return None
            deadline = time.monotonic() + self._max_wait_s
            chosen = self._select()
            while not self._enough(chosen) and self._state is WorkerState.RUNNING:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
                chosen = self._select()
            taken = {id(job) for job in chosen}
            self._pending = deque(job for job in self._pending if id(job) not in taken)
            return chosen

    def _run(self) -> None:
        try:
            while True:
                batch = self._next_batch()
                if batch is None:
                    return
                self._process(batch)
        except BaseException:
            log.exception("inference worker died")
            with self._cond:
                self._state = WorkerState.FAILED
            raise

    def _process(self, batch: list[_Job]) -> None:
        start = time.perf_counter()
        try:
            results = self._engine.step_batch([j.state for j in batch], [j.image for j in batch])
            if len(results) != len(batch):
                raise RuntimeError(f"engine returned {len(results)} results for {len(batch)} frames")
        except Exception as exc:
            log.exception("batch of %d frames failed", len(batch))
            for job in batch:
                self._resolve(job, None, exc)
            return
        end = time.perf_counter()
        batch_ms = (end - start) * 1000.0
        if self._on_batch is not None:
            self._on_batch(len(batch), batch_ms)
        for job, result in zip(batch, results, strict=True):
            output = JobOutput(
                result=result,
                batch_size=len(batch),
                queue_ms=(start - job.submitted) * 1000.0,
                batch_ms=batch_ms,
            )
            self._resolve(job, output, None)

    @staticmethod
    def _resolve(job: _Job, output: JobOutput | None, error: BaseException | None) -> None:
        def settle() -> None:
            if job.future.done():
                return
            if error is not None:
                job.future.set_exception(error)
            else:
                job.future.set_result(output)  # type: ignore[arg-type]  # output is None only with an error

        try:
            job.loop.call_soon_threadsafe(settle)
        except RuntimeError:  # the loop is closed: nobody waits any more
            pass


