""":mod:`service.client.resume` for asyncio applications: a sequence over a WebSocket that carries on through a
replica that stops (:func:`stream_frames_async`), one REST frame sent again while its answer is retryable (a
replica's failover behind a balancer), and a REST sequence with a window of requests in flight, results in order."""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import AsyncIterable, AsyncIterator, Callable, Iterable

from api_schemas import FrameResponse, OnFull, StreamEnd, StreamError
from service.client.aio import AsyncStreamClient, AsyncTrackingClient
from service.client.common import Frame, ServiceError, ServiceUnavailable, StreamClosed
from service.client.resume import (
    MAX_RECONNECTS,
    REST_ATTEMPTS,
    Unanswered,
    backoff_s,
    check_window,
    may_reconnect,
    out_of_turn,
    retryable,
)


async def track_with_retries_async(client: AsyncTrackingClient, session_id: str, frame: Frame, frame_index: int,
                                   attempts: int = REST_ATTEMPTS) -> FrameResponse:
    """``await client.track`` of one frame, sent again (with a backoff, ~15 s in all) while the answer is
    :func:`~service.client.resume.retryable`, as :func:`~service.client.resume.track_with_retries`."""
    for attempt in range(1, attempts + 1):
        try:
            return await client.track(session_id, frame, frame_index=frame_index)
        except ServiceError as exc:
            if not retryable(exc) or attempt == attempts:
                raise
            await asyncio.sleep(backoff_s(attempt, 0.1, 1.0))
    raise AssertionError("unreachable")  # attempts >= 1


async def _in_turn(client: AsyncTrackingClient, session_id: str, frame: Frame, frame_index: int,
                   before: asyncio.Task[FrameResponse] | None) -> FrameResponse:
    """One frame of :func:`track_frames_async`: refused as out of turn while the frame ``before`` it is still
    being sent, it is sent again once that one is answered."""
    try:
        return await track_with_retries_async(client, session_id, frame, frame_index)
    except ServiceError as exc:
        if before is None or not out_of_turn(exc, frame_index):
            raise
        await asyncio.shield(before)  # answered (or its error is this frame's too); still the reader's to take
        return await track_with_retries_async(client, session_id, frame, frame_index)


async def _pairs(frames: Iterable[tuple[int, Frame]] | AsyncIterable[tuple[int, Frame]]
                 ) -> AsyncIterator[tuple[int, Frame]]:
    if isinstance(frames, AsyncIterable):
        async for pair in frames:
            yield pair
    else:
        for pair in frames:
            yield pair


async def track_frames_async(client: AsyncTrackingClient, session_id: str,
                             frames: Iterable[tuple[int, Frame]] | AsyncIterable[tuple[int, Frame]],
                             window: int = 2) -> AsyncIterator[FrameResponse]:
    """Send ``(frame_index, frame)`` pairs (in order; an iterable or an async iterable) over REST with at most
    ``window`` requests in flight, each retried as :func:`track_with_retries_async`; yield the results in order:
    :func:`~service.client.resume.track_frames` for asyncio. Closing the generator (``aclose()``, or leaving an
    ``async with contextlib.aclosing(...)`` early) cancels the requests not answered yet."""
    check_window(window)
    pending: deque[asyncio.Task[FrameResponse]] = deque()
    before: asyncio.Task[FrameResponse] | None = None
    try:
        async for frame_index, frame in _pairs(frames):
            while len(pending) >= window:
                yield await pending.popleft()
            before = asyncio.create_task(_in_turn(client, session_id, frame, frame_index, before))
            pending.append(before)
        while pending:
            yield await pending.popleft()
    finally:
        for task in pending:
            task.cancel()


async def stream_frames_async(
    base_url: str,
    session_id: str,
    frames: Iterable[tuple[int, Frame]] | AsyncIterable[tuple[int, Frame]],
    api_key: str | None = None,
    window: int = 2,
    timeout_s: float = 60.0,
    max_reconnects: int = MAX_RECONNECTS,
    on_reconnect: Callable[[StreamClosed, int], None] | None = None,
) -> AsyncIterator[FrameResponse | StreamError | StreamEnd]:
    """:func:`~service.client.resume.stream_frames` on asyncio (``frames`` an iterable or an async iterable): over
    a WebSocket with ``on_full=wait``, at most ``window`` unanswered, every result in order and the
    :class:`StreamEnd` last; after a close in :data:`~service.client.resume.RECONNECT_CODES` the results that came
    before it, then a new connection that resends what was not answered. Raises as its synchronous namesake."""
    check_window(window)
    source = _pairs(frames).__aiter__()
    pending = Unanswered()
    reconnects = 0
    while True:
        try:
            stream = await AsyncStreamClient.connect(base_url, session_id, api_key=api_key, on_full=OnFull.WAIT,
                                                     open_timeout_s=min(timeout_s, 30.0))
        except ServiceUnavailable:
            if reconnects == 0 or reconnects >= max_reconnects:  # no server at all, or none came back
                raise
            reconnects += 1
            await asyncio.sleep(backoff_s(reconnects, 0.2, 2.0))
            continue
        try:
            async with stream:
                try:
                    for index, frame in list(pending.frames):  # what the last connection left unanswered
                        await stream.send(frame, frame_index=index)
                    async for index, frame in source:
                        pending.frames.append((index, frame))  # before the wait: a close during it resends it
                        while len(pending) > window:
                            message = await stream.recv(timeout_s=timeout_s)
                            pending.answered(message)
                            yield message
                        await stream.send(frame, frame_index=index)
                    await stream.end()
                    while True:
                        message = await stream.recv(timeout_s=timeout_s)
                        pending.answered(message)
                        yield message
                        if isinstance(message, StreamEnd):
                            return
                except StreamClosed:
                    for message in await stream.remaining():  # sent before the close, which a send met first
                        pending.answered(message)
                        yield message
                        if isinstance(message, StreamEnd):
                            return
                    raise
        except StreamClosed as exc:
            if not may_reconnect(exc, reconnects, max_reconnects):
                raise ServiceUnavailable(str(exc)) from exc
            reconnects += 1
            if on_reconnect is not None:
                on_reconnect(exc, reconnects)
            await asyncio.sleep(backoff_s(reconnects, 0.2, 2.0))
        except TimeoutError as exc:
            raise ServiceUnavailable(f"no result within {timeout_s:g} s") from exc
