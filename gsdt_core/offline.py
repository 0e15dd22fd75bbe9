"""Offline tracking of a whole source (video, image folder, MOT sequence) with the per-stream step."""

from __future__ import annotations

import contextlib
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from gsdt_core.counting import CounterSpec, CounterTotals
from gsdt_core.drawing import TRAIL_POINTS, TrailMap, Trails, draw_tracks
from gsdt_core.io.crops import BestCrops
from gsdt_core.io.jsonl import JsonlResultWriter, frame_record
from gsdt_core.io.mot import MotResultWriter
from gsdt_core.io.sources import FrameSource
from gsdt_core.io.video import AnnotatedVideoWriter
from gsdt_core.letterbox import PreparedFrame
from gsdt_core.pipeline import Engine, FrameResult, StreamOptions, StreamState, TrackResult


@dataclass(frozen=True)
class TrackingSummary:
    """What :func:`track_source` did: frames tracked, MOT rows written, wall time, distinct track ids, and
    whether Ctrl-C stopped it (the files are complete up to the last frame tracked either way); the network
    input the stream ended at, and the frame at which an ``"auto"`` stream chose it (None: it did not)."""

    frames: int
    rows: int
    seconds: float
    unique_ids: int
    interrupted: bool = False
    input_size: tuple[int, int] | None = None
    input_size_chosen_at: int | None = None
    counts: tuple[CounterTotals, ...] = ()  # each counter's totals after the last frame
    # milliseconds a frame, the mean over the frames tracked: the step's stages (STEP_STAGES, as the step
    # timed them) and "step", the whole step
    stage_ms: dict[str, float] = field(default_factory=dict)
    crops: int = 0  # the tracks' best views written (``save_crops``)
    size_changes: int = 0  # the times the frames changed size (tracks started again; the video keeps its size)

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    @property
    def other_ms(self) -> float:
        """Milliseconds a frame outside the step: waiting for the source's frames (reading, decoding), writing
        the rows, JSON lines and video, the progress bar."""
        if not self.frames or "step" not in self.stage_ms:
            return 0.0
        return max(self.seconds * 1e3 / self.frames - self.stage_ms["step"], 0.0)


# the stages of Engine.step's timings that track_source averages, in the order they run, and their names
STEP_STAGES = {"camera_motion": "camera motion", "letterbox": "letterbox", "backbone": "backbone",
               "size_probe": "size probe",
               "graph_gnn": "graph + GNN", "heads": "heads", "decode": "copy", "association": "association",
               "node_cache": "node cache"}


class Progress:
    """Progress on stderr: a tqdm bar on a terminal (with a total when the source has a length, frames/s always);
    elsewhere (a log, a pipe) one whole line every ``interval_s`` seconds instead of a bar's carriage returns."""

    def __init__(self, name: str, total: int | None, enabled: bool, interval_s: float = 10.0) -> None:
        self.name = name
        self.enabled = enabled
        self.interval_s = interval_s
        self.frames = 0
        self._start = time.perf_counter()
        self._last_line = self._start
        self._bar: tqdm | None = None
        if enabled and sys.stderr.isatty():
            self._bar = tqdm(total=total, desc=name, unit="frame", file=sys.stderr, dynamic_ncols=True)

    def update(self, tracks: int) -> None:
        """One more frame, with ``tracks`` live tracks in it."""
        self.frames += 1
        now = time.perf_counter()
        fps = self.frames / max(now - self._start, 1e-9)
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(fps=f"{fps:.1f}", tracks=tracks)
        elif self.enabled and now - self._last_line >= self.interval_s:
            self._last_line = now
            print(f"{self.name}: {self.frames} frames, {fps:.1f} frames/s, {tracks} tracks", file=sys.stderr,
                  flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class FrameSizeWatch:
    """A stream's frame size, frame after frame: a frame of another size than the one before (a camera back at
    another resolution) starts the stream's tracks again, as the service does, since their boxes and motion are
    in the old frames' pixels (ids go on)."""

    def __init__(self) -> None:
        self.size: tuple[int, ...] | None = None  # the last frame's [H, W]

    def check(self, state: StreamState, image: np.ndarray) -> bool:
        """Before ``image`` ``[H, W, 3]`` is stepped: whether it changed size (then ``state``'s tracks are let
        go)."""
        changed = self.size is not None and image.shape[:2] != self.size
        if changed:
            state.forget_tracks()
        self.size = image.shape[:2]
        return changed


PREFETCH_FRAMES = 2  # frames read and resized ahead of the step: bounded, so a long video holds no more


def prefetched(engine: Engine, source: FrameSource,
               input_size: tuple[int, int] | Callable[[], tuple[int, int] | None] | None = None
               ) -> Generator[tuple[int, np.ndarray, PreparedFrame], None, None]:
    """``(frame_index, BGR image [H, W, 3], the image resized for the network)`` of ``source`` in order (resized
    for ``input_size``, the stream's, or what a callable returns when the frame is read: the size of a stream
    that may change it; None: the engine's; a frame read ahead at a size the stream has since left is
    prepared again from its original by the step), read, decoded and resized (``Engine.prepare``) on a
    reader thread up to ``PREFETCH_FRAMES`` ahead, while the step runs the frame before: OpenCV's decode and
    resize release the GIL, so on 2 cores they fill the gaps the network leaves. A reader error is raised here,
    at the frame it stopped at; closing the generator (the loop ends, Ctrl-C) stops the reader."""
    frames: queue.Queue[tuple[int, np.ndarray, PreparedFrame] | BaseException | None] = \
        queue.Queue(maxsize=PREFETCH_FRAMES)
    stop = threading.Event()

    def put(item: tuple[int, np.ndarray, PreparedFrame] | BaseException | None) -> bool:
        while not stop.is_set():
            try:
                frames.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def read() -> None:
        try:
            for index, image in source:
                size = input_size() if callable(input_size) else input_size
                if not put((index, image, engine.prepare(image, size))):
                    return
            put(None)
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, which raises it
            put(exc)

    reader = threading.Thread(target=read, name="gsdt-track-reader", daemon=True)
    reader.start()
    try:
        while (item := frames.get()) is not None:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        reader.join(timeout=5.0)


@contextlib.contextmanager
def _stop_signals_held(hold: bool) -> Iterator[None]:
    """SIGINT and SIGTERM held while the block runs and delivered (to the handlers they had) when it ends.

    A stop that lands between a frame's rows, its video frame and its count would leave that frame in one and
    not the others: held, it ends the run after the frame is written everywhere or before it is written at all.
    Only the main thread can set handlers; elsewhere (and without ``hold``) the block runs as it is."""
    if not hold or threading.current_thread() is not threading.main_thread():
        yield
        return
    stops = (signal.SIGINT, signal.SIGTERM)
    handlers = {signum: signal.getsignal(signum) for signum in stops}
    held: list[int] = []
    for signum in stops:
        signal.signal(signum, lambda signum, _frame: held.append(signum))
    try:
        yield
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        if held:
            signal.raise_signal(held[0])  # now to its own handler: Ctrl-C's KeyboardInterrupt, say


@dataclass(frozen=True)
class TrackedFrame:
    """One frame of a tracked source: its number (the source's, from 1), the BGR image ``[H, W, 3]`` as read, and
    the result (``result.tracks``: id, ``box`` x1, y1, x2, y2 in the image's pixels, score, state)."""

    frame_index: int
    image: np.ndarray
    result: FrameResult
    counters: tuple[CounterSpec, ...] = ()  # the stream's (``StreamOptions.counters``), for ``plot``
    trails: TrailMap = field(default_factory=dict)  # the tracks' recent paths (``Trails.update``), for ``plot``
    # the frames changed size here (a camera back at another resolution): the tracks before it were let go
    size_changed: bool = False

    @property
    def tracks(self) -> list[TrackResult]:
        """The frame's output tracks (``result.tracks``)."""
        return self.result.tracks

    def plot(self, trails: bool = True) -> np.ndarray:
        """A copy of the image with each track's box and id drawn in its colour, with its recent path (the feet
        in its last 30 frames; ``trails=False``: none), and the stream's counting lines and zones with their
        totals (:func:`gsdt_core.drawing.draw_tracks`)."""
        return draw_tracks(self.image, self.result, self.counters, self.trails if trails else None)

    def to_dict(self) -> dict[str, Any]:
        """The frame as ``gsdt track --save-json`` writes its line (:func:`gsdt_core.io.jsonl.frame_record`):
        ``{"frame_index": ..., "tracks": [{"track_id", "box": [x1, y1, x2, y2], "score", "state"}]}``."""
        tracks, result = self.result.tracks, self.result
        return frame_record(self.frame_index, [t.track_id for t in tracks], [t.box for t in tracks],
                            [t.score for t in tracks], [t.state for t in tracks],
                            [t.to_dict() for t in result.counts], [c.to_dict() for c in result.crossings])


def track_frames(engine: Engine, source: FrameSource, state: StreamState, trail_points: int = TRAIL_POINTS
                 ) -> Generator[TrackedFrame, None, None]:
    """Every frame of ``source`` through ``state``'s stream, in order, as it is tracked: a file's frames read and
    resized ahead on a reader thread (:func:`prefetched`), a live source's as they come; each frame with its
    tracks' paths over their last ``trail_points`` frames (0: none). Frames of another size than those before
    them (a camera back at another resolution) start the tracks again (ids go on), as the service does, and say so
    (``TrackedFrame.size_changed``). Closing the generator (the loop ends, ``break``, Ctrl-C) stops the reader;
    the source stays open (its owner closes it)."""
    # a live source has its own reader (and may drop stale frames): no frames are held ahead of it
    frames: Generator[tuple[int, np.ndarray, np.ndarray | PreparedFrame], None, None] = \
        ((i, im, im) for i, im in source) if source.live else prefetched(engine, source, lambda: state.input_size)
    trails = Trails(trail_points) if trail_points > 0 else None
    sizes = FrameSizeWatch()
    try:
        for frame_index, image, prepared in frames:
            changed = sizes.check(state, image)
            result = engine.step(state, prepared)
            yield TrackedFrame(frame_index, image, result, state.options.counters,
                               trails.update(result) if trails is not None else {}, size_changed=changed)
    finally:
        frames.close()  # stops the reader thread


def track_source(engine: Engine, source: FrameSource, output: Path, options: StreamOptions,
                 save_video: Path | None = None, progress: bool = True,
                 on_result: Callable[[FrameResult], None] | None = None,
                 stop_on_interrupt: bool = False, save_json: Path | None = None,
                 trail_points: int = TRAIL_POINTS, save_crops: Path | None = None) -> TrackingSummary:
    """Track every frame of ``source`` in order, writing MOT rows ``frame,id,left,top,width,height,score,-1,-1,-1``.

    Frame numbers in the file are the source's own (from 1). ``save_video`` also writes each frame with its boxes
    and ids drawn, with the codec its extension names (:mod:`gsdt_core.io.video`; checked before the first
    frame), each track's path over its last ``trail_points`` frames under its box (0: none). ``save_json`` also
    writes a JSON line per frame (:mod:`gsdt_core.io.jsonl`), and ``save_crops`` each track's best view into
    that folder (:class:`gsdt_core.io.crops.BestCrops`: ``<track id>.jpg``, its highest-scoring box). With
    ``stop_on_interrupt``, Ctrl-C (KeyboardInterrupt) ends the loop instead of propagating: the rows, the JSON
    lines and the video hold every frame tracked so far, whole, the summary counts those frames and says
    ``interrupted`` (SIGINT and SIGTERM are held while a frame is written, so a stop never splits one).
    """
    state = engine.new_stream(options)
    video = AnnotatedVideoWriter(save_video, options.fps) if save_video is not None else None
    json_lines = JsonlResultWriter(save_json) if save_json is not None else None
    crops = BestCrops(save_crops) if save_crops is not None else None
    # distinct ids output, counted with the ids of the tracks the tracker still holds only (bounded on a live
    # source that runs for days): a track it let go never comes back, so an id not among them is a new one
    held_seen: set[int] = set()
    unique_ids = 0
    stage_sums = dict.fromkeys([*STEP_STAGES, "step"], 0.0)
    interrupted = False
    size_changes = 0
    chosen_at: int | None = None
    start = time.perf_counter()
    bar = Progress(source.name, source.num_frames, progress)
    frames = track_frames(engine, source, state, trail_points if video is not None else 0)
    try:
        with MotResultWriter(output) as writer:
            try:
                decided = state.sizer is not None and state.sizer.decided
                for frame in frames:  # each frame stepped as it comes
                    frame_index, result = frame.frame_index, frame.result
                    for stage in STEP_STAGES:
                        stage_sums[stage] += result.timings_ms.get(stage, 0.0)
                    stage_sums["step"] += result.timings_ms.get("total", 0.0)
                    if state.sizer is not None and state.sizer.decided and not decided:
                        chosen_at = frame_index
                    decided = state.sizer is not None and state.sizer.decided
                    boxes = np.array([t.box for t in result.tracks], dtype=np.float64).reshape(-1, 4)
                    ltwh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)
                    with _stop_signals_held(stop_on_interrupt):  # the frame written everywhere, or nowhere
                        writer.write_frame(frame_index, np.array([t.track_id for t in result.tracks],
                                                                 dtype=np.int64),
                                           ltwh, np.array([t.score for t in result.tracks]))
                        if json_lines is not None:
                            json_lines.write_record(frame.to_dict())
                        if source.live:
                            writer.flush()  # a live run has no end to wait for: its rows are readable as they come
                            if json_lines is not None:
                                json_lines.flush()
                        held = state.tracker.track_ids  # the ids the tracker holds after this frame
                        new = {t.track_id for t in result.tracks} - held_seen
                        unique_ids += len(new)
                        held_seen = (held_seen | new) & held
                        size_changes += frame.size_changed
                        if video is not None:
                            plotted = frame.plot()
                            if video.size is not None and plotted.shape[1::-1] != video.size:
                                plotted = cv2.resize(plotted, video.size, interpolation=cv2.INTER_AREA)
                            video.write(plotted)
                        if crops is not None:
                            crops.update(frame_index, frame.image,
                                         [(t.track_id, t.box, t.score) for t in result.tracks], held)
                        if on_result is not None:
                            on_result(result)
                        bar.update(len(result.tracks))
            except KeyboardInterrupt:
                if not stop_on_interrupt:
                    raise
                interrupted = True
            rows = writer.rows_written
    finally:
        frames.close()  # stops the reader thread
        bar.close()
        if video is not None:
            video.close()
        if json_lines is not None:
            json_lines.close()
        if crops is not None:
            crops.close()
    return TrackingSummary(frames=bar.frames, rows=rows, seconds=time.perf_counter() - start, unique_ids=unique_ids,
                           interrupted=interrupted, input_size=engine.input_size_of(state),
                           input_size_chosen_at=chosen_at, counts=tuple(state.counters.totals()),
                           stage_ms={k: v / bar.frames for k, v in stage_sums.items()} if bar.frames else {},
                           crops=crops.written if crops is not None else 0, size_changes=size_changes)
