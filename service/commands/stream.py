"""``gsdt stream``: send a video, image folder or MOT sequence to a running service, write MOT rows."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from service.commands.counters import add_counter_flags, counters_from_args, format_totals
from service.commands.live import add_live_flags, check_live_flags, reconnected, say_on_stderr, sigterm_as_ctrl_c
from service.commands.thresholds import add_tracker_flags, tracker_options
from service.commands.unreadable import UnreadableFrames

if TYPE_CHECKING:
    from tqdm import tqdm

    from api_schemas import FrameResponse
    from service.client import TrackingClient

Frames = Iterator[tuple[int, "bytes | np.ndarray"]]



FRAME_ENCODINGS = ("raw", "png", "jpeg")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "stream",
        help="track a video / image folder / MOT sequence on a running server",
        description="Send every frame of SOURCE to a running `gsdt serve` and write the tracks as "
        "MOTChallenge rows (the same rows `gsdt track` writes).",
    )
    p.add_argument("source", help="a video file, a folder of images, image files (a pattern in quotes: "
                   "'frames/*.jpg'), a MOTChallenge sequence folder, or a stream URL or camera index (the camera's "
                   "frames sent to the service as they come: Ctrl-C stops)")
    p.add_argument("--url", required=True, help="the server, e.g. http://127.0.0.1:8000")
    p.add_argument("-o", "--output", required=True, help="MOT result file to write")
    p.add_argument("--save-json", nargs="?", const="", default=None, metavar="OUT.jsonl",
                   help="also write a JSON line per frame, as `gsdt track --save-json` writes it (tracks, and the "
                   "counts with --line / --zone; default: next to -o, .jsonl)")
    p.add_argument("--ws", action="store_true", help="stream over a WebSocket instead of one POST per frame")
    p.add_argument("--api-key", default=None, help="API key (default: the GSDT_API_KEY environment variable)")
    p.add_argument("--fps", type=float, default=None, help="frame rate (default: the source's, else 30)")
    p.add_argument("--layer", type=int, default=None, help="GNN layer whose heads are used (default: last)")
    p.add_argument("--input-size", default=None, metavar="WxH|auto",
                   help="the session's own network input, e.g. 512x384 for a near-field camera, or auto (default: "
                   "the server's); the rows equal `gsdt track --input-size WxH`'s")
    add_tracker_flags(p)
    add_counter_flags(p)
    p.add_argument(
        "--encoding",
        choices=FRAME_ENCODINGS,
        default="raw",
        help="how frames travel: raw pixels in a msgpack envelope (lossless, the same results as `gsdt "
        "track`), png (lossless, smaller, slower) or jpeg (smallest, lossy)",
    )
    p.add_argument("--jpeg-quality", type=int, default=95)
    p.add_argument(
        "--window",
        type=int,
        default=2,
        help="frames sent ahead of their results: over REST, requests in flight (the server takes them in order); "
        "over the WebSocket the stream is opened with on_full=wait, so nothing is dropped (keep it at most the "
        "server's queue size + 1 so that keepalives get through)",
    )
    add_live_flags(p, "send")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for one result")
    p.add_argument("--keep-session", action="store_true", help="do not delete the session at the end")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def encode_frame(image: np.ndarray, encoding: str, jpeg_quality: int) -> bytes | np.ndarray:
    import cv2

    if encoding == "raw":
        return image
    if encoding == "png":
        ok, buf = cv2.imencode(".png", image)
    else:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise ValueError(f"could not encode a frame as {encoding}")
    return buf.tobytes()


def json_record(response: FrameResponse) -> dict[str, Any]:
    """The JSON line of one result, as ``gsdt track --save-json`` writes it (``gsdt_core.io.jsonl.frame_record``)."""
    from gsdt_core.io.jsonl import frame_record

    tracks = response.tracks
    return frame_record(response.frame_index, [t.track_id for t in tracks], [t.box for t in tracks],
                        [t.score for t in tracks], [t.state.value for t in tracks],
                        [c.model_dump(mode="json") for c in response.counts],
                        [e.model_dump(mode="json") for e in response.count_events])


def tracks_to_mot(response: FrameResponse) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ids, left-top-width-height boxes and scores of one result (as ``gsdt track`` writes them)."""
    tracks = response.tracks
    ids = np.array([t.track_id for t in tracks], dtype=np.int64)
    boxes = np.array([t.box for t in tracks], dtype=np.float64).reshape(-1, 4)
    ltwh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)
    scores = np.array([t.score for t in tracks], dtype=np.float64)
    return ids, ltwh, scores


class Progress:
    """Frames written so far, and the progress bar that shows them."""

    def __init__(self, total: int | None, enabled: bool, label: str) -> None:
        from tqdm import tqdm

        self.frames = 0
        self.bar: tqdm = tqdm(total=total, unit="frame", desc=label, disable=not enabled, file=sys.stderr)

    def advance(self) -> None:
        self.frames += 1
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def run(args: argparse.Namespace) -> int:
    from api_schemas import SessionOptions
    from gsdt_core.io.jsonl import JsonlResultWriter
    from gsdt_core.io.mot import MotResultWriter
    from gsdt_core.io.sources import open_source
    from service.client import ServiceError, ServiceUnavailable, TrackingClient

    api_key = args.api_key or os.environ.get("GSDT_API_KEY") or None
    if args.window < 1:
        print("gsdt stream: error: --window must be at least 1", file=sys.stderr)
        return 2
    counters = [c.to_dict() for c in counters_from_args(args)]  # refused before the source is opened
    from gsdt_core.io.sources import LiveSource, source_kind

    check_live_flags(args, args.source, source_kind(args.source))
    unreadable = UnreadableFrames("gsdt stream")
    source = open_source(args.source, on_unreadable=unreadable, latest_only=args.realtime,
                         reconnect_s=args.reconnect, on_reconnect=say_on_stderr("gsdt stream"))
    fps = args.fps or source.fps or 30.0
    options: dict[str, Any] = {"fps": fps, "layer": args.layer, **tracker_options(args), "counters": counters}
    if args.input_size:
        from service.commands.info import parse_input_size

        options["input_size"] = parse_input_size(args.input_size)
    with source, TrackingClient(args.url, api_key=api_key, timeout_s=args.timeout) as client:
        try:
            session = client.create_session(SessionOptions(**options))
        except ServiceUnavailable as exc:
            print(f"gsdt stream: error: {exc} (is `gsdt serve` running there?)", file=sys.stderr)
            return 3
        except ServiceError as exc:
            print(f"gsdt stream: error: the server refused the session: {exc}", file=sys.stderr)
            return 4
        # the session takes its frames in order without gaps: a source frame skipped (a file that cannot be
        # decoded, as gsdt track skips it) leaves none; each result's rows carry its source frame's own number
        numbers: dict[int, int] = {}  # the session's frame_index -> the source's, while unanswered

        def session_frames() -> Frames:
            for sent, (index, image) in enumerate(source, start=1):
                numbers[sent] = index
                yield sent, encode_frame(image, args.encoding, args.jpeg_quality)

        frames = session_frames()
        progress = Progress(source.num_frames, not args.no_progress, source.name)
        json_path = None if args.save_json is None else Path(args.save_json or Path(args.output).with_suffix(".jsonl"))
        interrupted = False
        try:
            with MotResultWriter(args.output) as writer, \
                    (JsonlResultWriter(json_path) if json_path is not None else contextlib.nullcontext()) as lines:

                def record(result: FrameResponse) -> None:
                    number = numbers.pop(result.frame_index, result.frame_index)
                    if number != result.frame_index:
                        result = result.model_copy(update={"frame_index": number})
                    ids, boxes, scores = tracks_to_mot(result)
                    writer.write_frame(result.frame_index, ids, boxes, scores)
                    if lines is not None:
                        lines.write_record(json_record(result))
                    if source.live:  # a live run has no end to wait for: its rows are readable as they come
                        writer.flush()
                        if lines is not None:
                            lines.flush()
                    progress.advance()

                with sigterm_as_ctrl_c():
                    if args.ws:
                        _stream_ws(args, session.session_id, api_key, frames, record)
                    else:
                        _stream_rest(client, session.session_id, frames, record, args.window)
        except ServiceUnavailable as exc:
            print(
                f"gsdt stream: error: the server went away after {progress.frames} frames: {exc}; "
                f"rows so far are in {args.output}",
                file=sys.stderr,
            )
            return 3
        except ServiceError as exc:
            print(f"gsdt stream: error: the server refused a frame: {exc}", file=sys.stderr)
            return 4
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: how a live source's run ends (a file's too, early)
            interrupted = True
            print(f"gsdt stream: stopped (Ctrl-C or SIGTERM) after {progress.frames} frames; the rows of those are in "
                  f"{args.output}", file=sys.stderr)
        finally:
            progress.close()
        if counters:
            for line in format_totals(client.get_session(session.session_id).counts):
                print(f"gsdt stream: {line}", file=sys.stderr)
        if not args.keep_session:
            try:
                client.delete_session(session.session_id)
            except ServiceError:
                pass
    cut = source.ended_early() if not interrupted else None
    if cut is not None:
        print(f"gsdt stream: warning: {cut}", file=sys.stderr)
    print(f"{progress.frames} frames tracked, rows written to {args.output}"
          + (f", JSON lines to {json_path}" if json_path is not None else "") + unreadable.summary()
          + (f"; {source.skipped} stale frames skipped (--realtime)" if isinstance(source, LiveSource)
             and source.latest_only else "")
          + reconnected(source.reconnects if isinstance(source, LiveSource) else 0), file=sys.stderr)
    return 130 if interrupted and not source.live else 0


def _stream_rest(
    client: TrackingClient, session_id: str, frames: Frames, record: Callable[[FrameResponse], None], window: int,
) -> None:
    """One POST per frame, ``window`` of them in flight, each retried while the answer says to
    (``service.client.track_frames``); ``record`` each result, in order."""
    from service.client import track_frames

    for result in track_frames(client, session_id, frames, window=window):
        record(result)


def _stream_ws(
    args: argparse.Namespace,
    session_id: str,
    api_key: str | None,
    frames: Frames,
    record: Callable[[FrameResponse], None],
) -> None:
    """Over a WebSocket, at most ``--window`` unanswered, carrying on through a replica that stops
    (``service.client.stream_frames``: reconnects and resends what was not answered); ``record`` each result."""
    from api_schemas import FrameResponse, StreamEnd, StreamError
    from service.client import ServiceError, StreamClosed, stream_frames

    def reconnecting(closed: StreamClosed, count: int) -> None:
        where = f"after frame {closed.resume_after}" if closed.resume_after is not None else "with what was unanswered"
        print(f"gsdt stream: the server closed the stream ({closed}); reconnecting ({count}), resending {where}",
              file=sys.stderr)

    for message in stream_frames(args.url, session_id, frames, api_key=api_key, window=args.window,
                                 timeout_s=args.timeout, on_reconnect=reconnecting):
        if isinstance(message, StreamError):
            raise ServiceError(f"{message.error.value}: {message.detail}", body=message)
        if isinstance(message, StreamEnd):
            return
        assert isinstance(message, FrameResponse)
        if message.dropped_frames:
            print(f"gsdt stream: warning: the server dropped frames {message.dropped_frames}", file=sys.stderr)
        record(message)
