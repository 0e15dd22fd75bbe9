"""One WebSocket stream of a session: a bounded frame queue feeding the frame processor.

A full queue drops its oldest frame (``on_full=drop``, the default: a live camera wants the newest frames) or
stops reading the socket until there is room (``on_full=wait``: a file upload wants every frame; the kernel's
socket buffers fill and TCP slows the sender). A ``wait`` stream decodes its next frame while the frame before it
is tracked, as ``gsdt track`` reads ahead; a ``drop`` stream does not take a frame early, so that a newer one can
still replace it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import deque
from dataclasses import dataclass
from enum import Enum

from pydantic import ValidationError
from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from api_schemas import EndControl, ErrorKind, OnFull, ResultFormat, StreamEnd, StreamError
from api_schemas.errors import ErrorBody
from service.decoding import DecodedFrame
from service.errors import (
    WS_CLOSE_CONFLICT,
    WS_CLOSE_INTERNAL,
    WS_CLOSE_NORMAL,
    WS_CLOSE_NOT_FOUND,
    WS_CLOSE_SERVICE_RESTART,
    WS_CLOSE_TOO_BIG,
    ApiError,
)
from service.metrics import ServiceMetrics, Transport
from service.processing import FrameProcessor
from service.responses import encode_bytes
from service.sessions import Session

log = logging.getLogger(__name__)


class StreamPhase(str, Enum):
    OPEN = "open"  # frames are read and processed
    ENDING = "ending"  # the client sent "end": the queue is drained, then the stream closes normally
    DRAINING = "draining"  # the server is stopping: nothing more is read, the queue is processed, then 1012
    CLOSED = "closed"  # the client went away or the server closed the stream: stop now


def close_reason(error: ErrorKind, **extra: object) -> str:
    """A JSON close reason, within the 123 bytes a close frame allows."""
    reason = json.dumps({"error": error.value, **extra}, separators=(",", ":"))
    return reason if len(reason.encode()) <= 123 else json.dumps({"error": error.value})


def shutting_down_reason(last_frame_index: int | None = None) -> str:
    """The 1012 close reason of a stopping server: reconnect, and (for a stream it drained) the last frame its
    session has a result for, to resume after."""
    extra = {} if last_frame_index is None else {"last_frame_index": last_frame_index}
    return close_reason(ErrorKind.SHUTTING_DOWN, detail="reconnect", **extra)


@dataclass
class _TakenFrame:
    """A frame out of the queue: its decode (started at once, on the decode pool), when it arrived, and the
    dropped frames that take the indices before it."""

    decoding: asyncio.Future[DecodedFrame]
    received_at: float
    skipped: int


class StreamConnection:
    """Reads frames into a bounded queue and processes them one at a time, in order.

    When the queue is full, with :attr:`OnFull.DROP` the oldest waiting frame is dropped and the next result
    lists the indices dropped since the previous one (``dropped_frames``); with :attr:`OnFull.WAIT` the next
    message is not read until a frame has left the queue. Either way a slow client or a burst never grows memory.
    """

    def __init__(
        self,
        websocket: WebSocket,
        session: Session,
        processor: FrameProcessor,
        metrics: ServiceMetrics,
        fmt: ResultFormat,
        queue_size: int,
        max_message_bytes: int,
        on_full: OnFull = OnFull.DROP,
    ) -> None:
        self.ws = websocket
        self.session = session
        self.processor = processor
        self.metrics = metrics
        self.fmt = fmt
        self.queue_size = queue_size
        self.max_message_bytes = max_message_bytes
        self.on_full = on_full
        self.phase = StreamPhase.OPEN
        self._queue: deque[tuple[bytes, float]] = deque()
        self._wake = asyncio.Event()  # the processor: a frame was queued, or the phase changed
        self._room = asyncio.Event()  # the receiver (on_full=wait): a frame left the queue, or the phase changed
        self._send_lock = asyncio.Lock()
        self._skipped = 0
        self._receiver: asyncio.Task[None] | None = None
        self.finished = asyncio.Event()  # run() has returned: the stream is closed
        self.frames_processed = 0
        self.frames_dropped = 0

    async def run(self) -> None:
        receiver = asyncio.create_task(self._receive(), name=f"ws-recv-{self.session.session_id}")
        self._receiver = receiver
        worker = asyncio.create_task(self._process(), name=f"ws-proc-{self.session.session_id}")
        try:
            done, _ = await asyncio.wait({receiver, worker}, return_when=asyncio.FIRST_COMPLETED)
            if receiver in done and self.phase in (StreamPhase.ENDING, StreamPhase.DRAINING):
                await worker  # process the queue, then the end message (or the drain's close), close
            for task in (receiver, worker):
                if not task.done():
                    task.cancel()
            for task in (receiver, worker):
                try:
                    await task
                except (asyncio.CancelledError, WebSocketDisconnect):
                    pass
                except Exception:
                    log.exception("WebSocket stream of session %s failed", self.session.session_id)
        finally:
            self.phase = StreamPhase.CLOSED
            self.metrics.ws_queue_depth.dec(len(self._queue))
            self._queue.clear()
            self.finished.set()

    def drain(self) -> None:
        """The server is stopping: read nothing more, answer the frames already received, then close with 1012
        and the last frame index, so that the client reconnects (to another replica) and resumes after it. A
        stream the client is ending already ends as it asked."""
        if self.phase is not StreamPhase.OPEN:
            return
        self.phase = StreamPhase.DRAINING
        if self._receiver is not None:
            self._receiver.cancel()  # a message not yet read is not acknowledged: the client resends it
        self._wake.set()
        self._room.set()

    def shutdown_reason(self) -> str:
        """The 1012 close reason: why, and the last frame this session has a result for."""
        return shutting_down_reason(self.session.last_index)

    # -- sending ----------------------------------------------------------------------------------------

    async def _send(self, payload: bytes | str) -> bool:
        if self.phase is StreamPhase.CLOSED:
            return False
        async with self._send_lock:
            try:
                if isinstance(payload, bytes):
                    await self.ws.send_bytes(payload)
                else:
                    await self.ws.send_text(payload)
            except (WebSocketDisconnect, RuntimeError, OSError):
                self._gone()
                return False
        return True

    async def send_error(self, body: ErrorBody) -> bool:
        self.metrics.error(body.error)
        message = StreamError(**body.model_dump())
        return await self._send(encode_bytes(message, self.fmt))

    async def close(self, code: int, reason: str) -> None:
        if self.phase is StreamPhase.CLOSED:
            return
        self.phase = StreamPhase.CLOSED
        self._wake.set()
        self._room.set()
        async with self._send_lock:
            if self.ws.application_state is WebSocketState.CONNECTED:
                try:
                    await self.ws.close(code=code, reason=reason)
                except (RuntimeError, OSError):
                    pass

    def _gone(self) -> None:
        self.phase = StreamPhase.CLOSED
        self._wake.set()
        self._room.set()

    # -- receiving --------------------------------------------------------------------------------------

    async def _receive(self) -> None:
        while self.phase is StreamPhase.OPEN:
            if self.on_full is OnFull.WAIT:
                while len(self._queue) >= self.queue_size and self.phase is StreamPhase.OPEN:
                    self._room.clear()
                    await self._room.wait()
                if self.phase is not StreamPhase.OPEN:
                    return
            try:
                message = await self.ws.receive()
            except (WebSocketDisconnect, RuntimeError):
                self._gone()
                return
            if message["type"] == "websocket.disconnect":
                self._gone()
                return
            data = message.get("bytes")
            text = message.get("text")
            if data is not None:
                await self._on_frame(data)
            elif text is not None:
                await self._on_control(text)

    async def _on_frame(self, data: bytes) -> None:
        if len(data) > self.max_message_bytes:
            self.metrics.error(ErrorKind.MESSAGE_TOO_LARGE)
            await self.close(
                WS_CLOSE_TOO_BIG,
                close_reason(ErrorKind.MESSAGE_TOO_LARGE, limit=self.max_message_bytes, received=len(data)),
            )
            return
        if len(self._queue) >= self.queue_size:
            self._queue.popleft()
            self._skipped += 1
            self.frames_dropped += 1
            self.metrics.dropped.inc()
            self.metrics.ws_queue_depth.dec()
        self._queue.append((data, time.perf_counter()))
        self.metrics.ws_queue_depth.inc()
        self._wake.set()

    async def _on_control(self, text: str) -> None:
        try:
            EndControl.model_validate_json(text)
        except ValidationError:
            await self.send_error(
                ErrorBody(
                    error=ErrorKind.BAD_CONTROL_MESSAGE,
                    detail="text messages are control messages; frames go in binary messages",
                    expected='{"type": "end"}',
                    received=text[:64],
                )
            )
            return
        self.phase = StreamPhase.ENDING
        self._wake.set()

    # -- processing -------------------------------------------------------------------------------------

    def _take(self) -> _TakenFrame:
        """The oldest queued frame, out of the queue, its decode started."""
        data, received_at = self._queue.popleft()
        self.metrics.ws_queue_depth.dec()
        self._room.set()
        skipped, self._skipped = self._skipped, 0
        decoding = asyncio.ensure_future(self.processor.decode(data, None, self.session.state.input_size))
        return _TakenFrame(decoding, received_at, skipped)

    def _give_back(self, skipped: int, ahead: _TakenFrame | None) -> None:
        """The drops before a frame that took no index: they take the indices before the next frame, already
        taken or still queued."""
        if ahead is not None:
            ahead.skipped += skipped
        else:
            self._skipped += skipped

    async def _process(self) -> None:
        frame: _TakenFrame | None = None
        ahead: _TakenFrame | None = None  # on_full=wait: the next frame, decoding while the current one tracks
        try:
            while True:
                if self.phase is StreamPhase.CLOSED:
                    return
                if ahead is None and not self._queue:
                    if self.phase is StreamPhase.ENDING:
                        await self._finish()
                        return
                    if self.phase is StreamPhase.DRAINING:
                        await self.close(WS_CLOSE_SERVICE_RESTART, self.shutdown_reason())
                        return
                    self._wake.clear()
                    await self._wake.wait()
                    continue
                frame, ahead = ahead or self._take(), None
                try:
                    if not self.session.is_open:
                        raise ApiError(404, ErrorKind.SESSION_NOT_FOUND, "the session was deleted or evicted")
                    decoded = await frame.decoding
                    tracking = asyncio.ensure_future(self.processor.track(
                        self.session, decoded, Transport.WS, skipped=frame.skipped, received_at=frame.received_at
                    ))
                    if self.on_full is OnFull.WAIT and self._queue:
                        # started after the tracking task, so it runs second: the worker has this frame first
                        ahead = self._take()
                    response = await tracking
                except ApiError as exc:
                    self._give_back(frame.skipped, ahead)  # a refused frame takes no index; the drops stay pending
                    if exc.kind is ErrorKind.SESSION_NOT_FOUND:
                        self.metrics.error(exc.kind)
                        await self.close(WS_CLOSE_NOT_FOUND, close_reason(exc.kind, detail="session closed"))
                        return
                    if exc.kind is ErrorKind.SESSION_CONFLICT:  # another replica advanced it: this copy is gone
                        self.metrics.error(exc.kind)
                        await self.close(WS_CLOSE_CONFLICT, close_reason(exc.kind, detail="reconnect"))
                        return
                    await self.send_error(exc.body)
                    continue
                except Exception:  # a bug, not bad input: say so and end this stream only
                    log.exception("stream of session %s failed on a frame", self.session.session_id)
                    self.metrics.error(ErrorKind.INTERNAL)
                    await self.close(WS_CLOSE_INTERNAL, close_reason(ErrorKind.INTERNAL))
                    return
                if response.replayed:
                    self._give_back(frame.skipped, ahead)
                else:
                    self.frames_processed += 1
                if not await self._send(encode_bytes(response, self.fmt)):
                    return
        finally:
            for unused in (frame, ahead):  # the stream ends: a decode whose frame is not processed is dropped
                if unused is None:
                    continue
                if not unused.decoding.done():
                    unused.decoding.cancel()  # the decode thread finishes; its result is not used
                elif not unused.decoding.cancelled():
                    unused.decoding.exception()  # retrieved: a bad frame never processed is not an error

    async def _finish(self) -> None:
        end = StreamEnd(
            session_id=self.session.session_id,
            frames_processed=self.frames_processed,
            frames_dropped=self.frames_dropped,
            last_frame_index=self.session.last_index,
            on_full=self.on_full,
        )
        await self._send(encode_bytes(end, self.fmt))
        await self.close(WS_CLOSE_NORMAL, "end")
