"""From a decoded frame to a result: ordering, idempotent replay, the worker, bookkeeping, metrics."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import TYPE_CHECKING

from api_schemas import ErrorKind, FrameResponse, FrameSizeChange, ModelChange, TrackOut, TrackState
from service.counts import counts_out, events_out
from service.decoding import BodyType, DecodedFrame, ImageLimits, decode_frame
from service.errors import ApiError, session_not_found
from service.metrics import ServiceMetrics, Transport
from service.sessions import Session, SessionManager
from service.worker import InferenceWorker, JobOutput, WorkerStopped

if TYPE_CHECKING:
    import numpy as np

    from gsdt_core.letterbox import PreparedFrame
    from gsdt_core.pipeline import FrameResult


log = logging.getLogger(__name__)

# Engine timing keys that are not per-stage milliseconds (the batch size is reported on its own).
ENGINE_NOT_TIMINGS = frozenset({"batch_size"})
# A REST frame with a frame_index up to ORDER_WINDOW past the next one (a client with several requests of one
# session in flight, whose later frame was decoded first) waits for the frames before it: at most ORDER_WAIT_S, and
# only while another request of the session is in flight (or for ORDER_ALONE_S without one); then it is refused
# as out of order (409).
ORDER_WINDOW = 8
ORDER_WAIT_S = 10.0
ORDER_ALONE_S = 0.5


@dataclass(frozen=True)
class Resets:
    """Why a frame's session started its tracks again before it (None: it did not for that reason)."""

    size: FrameSizeChange | None = None  # the frames changed size
    model: ModelChange | None = None  # the session came from a replica with other weights


def to_response(
    session: Session,
    frame_index: int,
    output: JobOutput,
    decoded: DecodedFrame,
    dropped: list[int],
    resets: Resets = Resets(),
) -> FrameResponse:
    result: FrameResult = output.result
    timings = {"image_decode": decoded.decode_ms, "queue": output.queue_ms}
    if decoded.prepared is not None:
        timings["resize"] = decoded.prepare_ms  # on the decode thread, ahead of the batch
    for stage, ms in result.timings_ms.items():
        if stage in ENGINE_NOT_TIMINGS:
            continue
        timings["engine" if stage == "total" else stage] = float(ms)
    return FrameResponse(
        session_id=session.session_id,
        frame_index=frame_index,
        tracks=[
            TrackOut(
                track_id=int(t.track_id),
                box=tuple(float(v) for v in t.box),  # type: ignore[arg-type]  # 4 items: TrackOutput.box
                score=float(t.score),
                state=TrackState(t.state),
            )
            for t in result.tracks
        ],
        timings_ms=timings,
        batch_size=output.batch_size,
        dropped_frames=dropped,
        timestamp=decoded.timestamp,
        frame_size_changed=resets.size,
        model_changed=resets.model,
        counts=counts_out(result.counts),
        count_events=events_out(result.crossings),
    )


def frame_size(decoded: DecodedFrame) -> tuple[int, int]:
    """Width, height of the frame as sent (before any resize for the network)."""
    height, width = decoded.image.shape[:2]
    return int(width), int(height)


class FrameProcessor:
    """Decodes off the event loop and runs frames through the worker, one at a time per session."""

    def __init__(
        self,
        sessions: SessionManager,
        worker: InferenceWorker,
        metrics: ServiceMetrics,
        decode_pool: Executor,
        limits: ImageLimits,
        prepare: Callable[[np.ndarray, tuple[int, int] | None], PreparedFrame] | None = None,
        model: str | None = None,
    ) -> None:
        self.sessions = sessions
        # model: the fingerprint of the weights this replica runs (Engine.model_fingerprint); None: unknown, a
        # session's tracks are never reset for coming from another model
        self.model = model
        self.worker = worker
        self.metrics = metrics
        self.decode_pool = decode_pool
        self.limits = limits
        # prepare: the engine's resize to its input, run on the decode thread right after decoding (off the
        # worker's critical path); None leaves the whole letterbox to the step.
        self.prepare = prepare
        self._finishing: set[asyncio.Task[FrameResponse]] = set()

    async def decode(self, data: bytes, body: BodyType | None,
                     input_size: tuple[int, int] | None = None) -> DecodedFrame:
        """Decode a request body of ``body``'s type (None: a WebSocket message, told by its bytes) and, with
        ``prepare``, resize it for the stream's network ``input_size`` (None: the engine's), on the decode pool."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.decode_pool, self._decode, data, body, input_size)

    def _decode(self, data: bytes, body: BodyType | None, input_size: tuple[int, int] | None) -> DecodedFrame:
        frame = decode_frame(data, body, self.limits)
        if self.prepare is None:
            return frame
        start = time.perf_counter()
        prepared = self.prepare(frame.image, input_size)
        return dataclasses.replace(frame, prepared=prepared, prepare_ms=(time.perf_counter() - start) * 1e3)

    @staticmethod
    async def _wait_for_turn(session: Session, requested: int) -> None:
        """A REST frame that comes before the frames ahead of it waits for them (``ORDER_WINDOW`` and the limits
        above); then ``_order`` takes it, or refuses it (409 with ``expected_frame_index``) if they never came."""
        ahead = requested - (session.last_index + 1)
        if 0 < ahead <= ORDER_WINDOW:
            await session.wait_for_frame(requested - 1, ORDER_WAIT_S, ORDER_ALONE_S)

    @staticmethod
    def _order(session: Session, requested: int | None, skipped: int) -> int | FrameResponse:
        """The index this frame takes, or the cached result of a repeated last index; 409 otherwise."""
        expected = session.last_index + 1 + skipped
        if requested is None:
            return expected
        if requested == session.last_index and session.last_response is not None:
            return session.last_response
        if requested != expected:
            raise ApiError(
                409,
                ErrorKind.FRAME_ORDER,
                f"frames of a session are processed strictly in order: expected frame_index {expected}"
                + (f" (or {session.last_index} to repeat the last one)" if session.last_index else ""),
                expected=expected,
                received=requested,
                expected_frame_index=expected,
            )
        return expected

    def replay(self, session: Session, requested: int | None) -> FrameResponse | None:
        """The cached result when ``requested`` repeats the session's last index (no decoding needed)."""
        if requested is None or requested != session.last_index or session.last_response is None:
            return None
        self.metrics.replayed.inc()
        self.sessions.touch(session)
        return session.last_response.model_copy(update={"replayed": True, "dropped_frames": []})

    async def track(
        self,
        session: Session,
        decoded: DecodedFrame,
        transport: Transport,
        requested_index: int | None = None,
        skipped: int = 0,
        received_at: float | None = None,
    ) -> FrameResponse:
        """Process one decoded frame of ``session``.

        ``skipped`` frames (dropped from a WebSocket queue) consume the indices before this one. A frame is
        either processed completely (state advanced, result cached) or not at all: cancellation of the
        caller never leaves a half-recorded frame, and the session lock is held until the worker is done.
        """
        started = received_at if received_at is not None else time.perf_counter()
        requested = requested_index if requested_index is not None else decoded.frame_index
        if transport is Transport.REST and requested is not None:
            await self._wait_for_turn(session, requested)
        await session.lock.acquire()
        handed_off = False  # once _finish owns the lock, it releases it
        try:
            if not session.is_open:
                raise session_not_found(session.session_id)
            if transport is Transport.REST and session.streaming:
                raise ApiError(
                    409,
                    ErrorKind.SESSION_BUSY,
                    "the session is streaming over a WebSocket; send its frames there or end the stream",
                    expected="no WebSocket attached",
                    received="WebSocket attached",
                )
            order = self._order(session, requested, skipped)
            if isinstance(order, FrameResponse):
                cached = self.replay(session, requested)
                assert cached is not None
                return cached
            resets = self._resets(session, frame_size(decoded))  # under the session lock: no step of it runs
            try:
                future = self.worker.submit(session.session_id, session.state, decoded.network_input)
            except WorkerStopped as exc:
                raise ApiError(503, ErrorKind.NOT_READY, str(exc)) from exc
            finish = asyncio.ensure_future(
                self._finish(session, future, order, decoded, skipped, transport, started, resets)
            )
            handed_off = True
        finally:
            if not handed_off:
                session.lock.release()
        self._finishing.add(finish)
        finish.add_done_callback(self._finishing.discard)
        return await asyncio.shield(finish)

    async def _finish(
        self,
        session: Session,
        future: asyncio.Future[JobOutput],
        frame_index: int,
        decoded: DecodedFrame,
        skipped: int,
        transport: Transport,
        started: float,
        resets: Resets,
    ) -> FrameResponse:
        try:
            try:
                output = await future
            except WorkerStopped as exc:
                raise ApiError(503, ErrorKind.NOT_READY, str(exc)) from exc
            except Exception as exc:
                raise ApiError(
                    500, ErrorKind.ENGINE_ERROR, f"the tracker failed on this frame: {type(exc).__name__}: {exc}"
                ) from exc
            dropped = list(range(session.last_index + 1, frame_index))
            response = to_response(session, frame_index, output, decoded, dropped, resets)
            session.frame_size = frame_size(decoded)
            session.advanced(frame_index)
            session.last_response = response
            self.sessions.touch(session)
            # The snapshot (GSDT_REDIS_URL): after the worker is done with the frame (it runs other sessions' frames
            # meanwhile), before the result goes out, so that a result the client has seen is never lost. A
            # conflict (another replica advanced the session) raises 409 here and the result is not sent.
            store_ms = await self.sessions.save(session)
            if store_ms is not None:
                response.timings_ms["store"] = store_ms
            total_ms = (time.perf_counter() - started) * 1000.0
            response.timings_ms["total"] = total_ms
            self._observe(response, transport)
            return response
        finally:
            session.lock.release()

    def _resets(self, session: Session, size: tuple[int, int]) -> Resets:
        """Start the session's tracks again where they cannot carry on into this frame: it came (from the store)
        with another model's embeddings (a new stream of this model continues it), or the frames changed size
        (its boxes and motion are in the old frames' pixels)."""
        model = None
        if session.state.made_by_other(self.model):  # both fingerprints known, and they differ
            model = ModelChange(previous=str(session.state.model), current=str(self.model))
            self.sessions.carry_on(session)
            self.metrics.model_changes.inc()
            log.warning("session %s: its tracks were made by model %s, this replica runs %s: tracks reset",
                        session.session_id, model.previous[:12], model.current[:12])
        size_change = None
        if session.frame_size is not None and session.frame_size != size:
            size_change = FrameSizeChange(previous=session.frame_size, current=size)
            session.state.forget_tracks()
        return Resets(size_change, model)

    def _observe(self, response: FrameResponse, transport: Transport) -> None:
        self.metrics.frames.labels(transport=transport.value).inc()
        for stage, ms in response.timings_ms.items():
            self.metrics.observe_stage(stage, ms)
