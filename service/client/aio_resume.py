"""The REST half of :mod:`service.client.resume` for asyncio applications: one frame sent again while its answer is
retryable (a replica's failover behind a balancer), and a sequence with a window of requests in flight, results in
order."""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import AsyncIterable, AsyncIterator, Iterable

from api_schemas import FrameResponse
from service.client.aio import AsyncTrackingClient
from service.client.common import Frame, ServiceError
from service.client.resume import REST_ATTEMPTS, backoff_s, out_of_turn, retryable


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
    if window < 1:
        raise ValueError(f"window must be at least 1, got {window}")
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
