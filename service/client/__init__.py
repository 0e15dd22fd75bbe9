"""A small typed client of the tracking service, for other Python applications and ``gsdt stream``: synchronous
(:class:`TrackingClient` for REST, :class:`StreamClient` for the WebSocket) and asyncio
(:class:`AsyncTrackingClient`, :class:`AsyncStreamClient`), with the same calls, results and errors.

REST::

    with TrackingClient("http://127.0.0.1:8000") as client:
        session = client.create_session(SessionOptions(fps=25))
        result = client.track(session.session_id, jpeg_bytes, frame_index=1)

WebSocket::

    with StreamClient.connect("http://127.0.0.1:8000", session.session_id) as stream:
        stream.send(jpeg_bytes)
        result = stream.recv()

A whole sequence, carrying on through a replica that stops or fails (:mod:`service.client.resume`)::

    for message in stream_frames("http://127.0.0.1:8000", session.session_id, enumerate(jpegs, start=1)):
        ...

and on asyncio ``async for message in stream_frames_async(...)``.
"""

from service.client.aio import AsyncStreamClient, AsyncTrackingClient
from service.client.aio_resume import stream_frames_async, track_frames_async, track_with_retries_async
from service.client.common import (
    Frame,
    ServiceError,
    ServiceUnavailable,
    StreamClosed,
    StreamMessage,
    frame_payload,
    parse_stream_message,
    websocket_url,
)
from service.client.resume import retryable, stream_frames, track_frames, track_with_retries
from service.client.sync import StreamClient, TrackingClient

__all__ = [
    "AsyncStreamClient",
    "AsyncTrackingClient",
    "Frame",
    "ServiceError",
    "ServiceUnavailable",
    "StreamClient",
    "StreamClosed",
    "StreamMessage",
    "TrackingClient",
    "frame_payload",
    "parse_stream_message",
    "retryable",
    "stream_frames",
    "stream_frames_async",
    "track_frames",
    "track_frames_async",
    "track_with_retries",
    "track_with_retries_async",
    "websocket_url",
]
