"""Sending a whole sequence of frames and carrying on through a replica that goes away: what ``gsdt stream`` does,
for any client.

:func:`stream_frames` sends frames over a WebSocket, at most ``window`` unanswered, and yields each result in
order. When the server closes the stream in a way a new connection fixes (:data:`RECONNECT_CODES`: a replica
stopping after its drain, the session store down for a moment, the session held elsewhere), it connects again
and resends the frames not answered; through a balancer with the session store, another replica carries the
session on and nothing is lost or applied twice. :func:`track_with_retries` is the same for one REST frame, and
:func:`track_frames` for a sequence over REST, at most ``window`` requests in flight (the server takes a session's
frames in order by their ``frame_index``).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor

from api_schemas import ErrorKind, FrameResponse, OnFull, StreamEnd, StreamError
from service.client.common import Frame, ServiceError, ServiceUnavailable, StreamClosed
from service.client.sync import StreamClient, TrackingClient

# Close codes after which the stream is opened again: the server was stopping (1012: it answered every frame it
# had received and said where to resume), the session store did not answer (1013), the session was held by
# another connection or replica (4409).
RECONNECT_CODES = frozenset({1012, 1013, 4409})
MAX_RECONNECTS = 10
# REST answers after which the same frame is sent again (the README's "What a client should retry"): a balancer
# between replicas (502, 503, 504), another replica advanced the session (409 session_conflict). A repeat of the
# last index is answered from the cache, so no frame is applied twice.
RETRY_STATUSES = frozenset({502, 503, 504})
REST_ATTEMPTS = 20


def backoff_s(attempt: int, step_s: float, cap_s: float) -> float:
    """The wait before try ``attempt + 1``: ``step_s`` more each time, at most ``cap_s``."""
    return min(step_s * attempt, cap_s)


def _backoff(attempt: int, step_s: float, cap_s: float) -> None:
    time.sleep(backoff_s(attempt, step_s, cap_s))


class Unanswered:
    """The frames of a resuming stream read from the source and not answered yet (sent, or the next to send):
    sent again, in order, on a new connection. At most ``window`` + 1 of them."""

    def __init__(self) -> None:
        self.frames: deque[tuple[int, Frame]] = deque()

    def answered(self, message: FrameResponse | StreamError | StreamEnd) -> None:
        """A result answers its frame and those before it (dropped ones); a refused frame is answered too."""
        if isinstance(message, FrameResponse):
            while self.frames and self.frames[0][0] <= message.frame_index:
                self.frames.popleft()
        elif isinstance(message, StreamError) and message.error is not ErrorKind.BAD_CONTROL_MESSAGE and self.frames:
            self.frames.popleft()

    def __len__(self) -> int:
        return len(self.frames)


def check_window(window: int) -> None:
    if window < 1:
        raise ValueError(f"window must be at least 1, got {window}")


def may_reconnect(closed: StreamClosed, reconnects: int, max_reconnects: int) -> bool:
    """Whether a stream closed so is opened again (:data:`RECONNECT_CODES`, ``max_reconnects`` not used up)."""
    return closed.code in RECONNECT_CODES and reconnects < max_reconnects


def stream_frames(
    base_url: str,
    session_id: str,
    frames: Iterable[tuple[int, Frame]],
    api_key: str | None = None,
    window: int = 2,
    timeout_s: float = 60.0,
    max_reconnects: int = MAX_RECONNECTS,
    on_reconnect: Callable[[StreamClosed, int], None] | None = None,
) -> Iterator[FrameResponse | StreamError | StreamEnd]:
    """Send ``frames`` (``(frame_index, frame)``, indices following the session's) over a WebSocket with
    ``on_full=wait`` (nothing dropped), at most ``window`` unanswered; yield every result in order, a
    :class:`StreamError` for a refused frame, and the :class:`StreamEnd` last.

    Reconnects after a close in :data:`RECONNECT_CODES` (and when the first connection attempts after one fail: a
    balancer between replicas), at most ``max_reconnects`` times, calling ``on_reconnect(closed, count)`` before
    each; yields the results that came before the close (a send can meet the close before they are read), then
    resends the frames not answered. Raises :class:`ServiceUnavailable` when the stream cannot go on (another
    close, no result within ``timeout_s``, no server), :class:`ServiceError` as the client does.
    """
    check_window(window)
    source = iter(frames)
    pending = Unanswered()
    reconnects = 0
    while True:
        try:
            stream = StreamClient.connect(base_url, session_id, api_key=api_key, on_full=OnFull.WAIT,
                                          open_timeout_s=min(timeout_s, 30.0))
        except ServiceUnavailable:
            if reconnects == 0 or reconnects >= max_reconnects:  # no server at all, or none came back
                raise
            reconnects += 1
            _backoff(reconnects, 0.2, 2.0)
            continue
        try:
            with stream:
                try:
                    for index, frame in list(pending.frames):  # what the last connection left unanswered
                        stream.send(frame, frame_index=index)
                    for index, frame in source:
                        pending.frames.append((index, frame))  # before the wait: a close during it resends it
                        while len(pending) > window:
                            message = stream.recv(timeout_s=timeout_s)
                            pending.answered(message)
                            yield message
                        stream.send(frame, frame_index=index)
                    stream.end()
                    while True:
                        message = stream.recv(timeout_s=timeout_s)
                        pending.answered(message)
                        yield message
                        if isinstance(message, StreamEnd):
                            return
                except StreamClosed:
                    # a send can meet the close before the results sent ahead of it are read: a stopping server
                    # answers every frame it had received, then closes; those results are the run's too
                    for message in stream.remaining():
                        pending.answered(message)
                        yield message
                        if isinstance(message, StreamEnd):
                            return
                    raise
        except StreamClosed as exc:
            if not may_reconnect(exc, reconnects, max_reconnects):
                raise ServiceUnavailable(str(exc)) from exc
            # what is still pending had no result here: sent again (a repeat of the server's last frame is
            # answered from its cache, replayed), never skipped on the close's last_frame_index alone
            reconnects += 1
            if on_reconnect is not None:
                on_reconnect(exc, reconnects)
            _backoff(reconnects, 0.2, 2.0)
        except TimeoutError as exc:
            raise ServiceUnavailable(f"no result within {timeout_s:g} s") from exc


def retryable(exc: ServiceError) -> bool:
    """Whether the same REST frame should be sent again after ``exc`` (see :data:`RETRY_STATUSES`)."""
    if isinstance(exc, ServiceUnavailable) or exc.status in RETRY_STATUSES:
        return True
    return exc.status == 409 and exc.body is not None and exc.body.error is ErrorKind.SESSION_CONFLICT


def track_with_retries(client: TrackingClient, session_id: str, frame: Frame, frame_index: int,
                       attempts: int = REST_ATTEMPTS) -> FrameResponse:
    """``client.track`` of one frame, sent again (with a backoff, ~15 s in all) while the answer is
    :func:`retryable`: a replica's failover behind a balancer takes 1-3 s."""
    for attempt in range(1, attempts + 1):
        try:
            return client.track(session_id, frame, frame_index=frame_index)
        except ServiceError as exc:
            if not retryable(exc) or attempt == attempts:
                raise
            _backoff(attempt, 0.1, 1.0)
    raise AssertionError("unreachable")  # attempts >= 1


def out_of_turn(exc: ServiceError, frame_index: int) -> bool:
    """A 409 ``frame_order`` that wants a frame before ``frame_index``: one still on its way (e.g. being retried)."""
    body = exc.body
    return (exc.status == 409 and body is not None and body.error is ErrorKind.FRAME_ORDER
            and body.expected_frame_index is not None and body.expected_frame_index < frame_index)


def _in_turn(client: TrackingClient, session_id: str, frame: Frame, frame_index: int,
             before: Future[FrameResponse] | None) -> FrameResponse:
    """One frame of :func:`track_frames`: refused as out of turn while the frame ``before`` it is still being sent
    (the server waits for a predecessor only while another request of the session is in flight, and a retry's
    backoff leaves a gap), it is sent again once that one is answered."""
    try:
        return track_with_retries(client, session_id, frame, frame_index)
    except ServiceError as exc:
        if before is None or not out_of_turn(exc, frame_index):
            raise
        before.result()  # answered (or its error is this frame's too)
        return track_with_retries(client, session_id, frame, frame_index)


def track_frames(client: TrackingClient, session_id: str, frames: Iterable[tuple[int, Frame]],
                 window: int = 2) -> Iterator[FrameResponse]:
    """Send ``(frame_index, frame)`` pairs (in order) over REST with at most ``window`` requests in flight, each
    retried as :func:`track_with_retries`; yield the results in order. With 2 in flight each frame's upload and
    decode overlap the step of the one before (README, Performance: "REST with requests in flight")."""
    check_window(window)
    with ThreadPoolExecutor(window, thread_name_prefix="gsdt-rest") as pool:
        pending: deque[Future[FrameResponse]] = deque()
        before: Future[FrameResponse] | None = None
        try:
            for frame_index, frame in frames:
                while len(pending) >= window:
                    yield pending.popleft().result()
                before = pool.submit(_in_turn, client, session_id, frame, frame_index, before)
                pending.append(before)
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()  # not started yet: never sent
