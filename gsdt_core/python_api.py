"""Tracking from Python, in this process: ``gsdt_core.track(source)`` yields each frame's tracks as it goes.

    import gsdt_core

    for frame in gsdt_core.track("video.mp4"):          # or a folder, a MOT sequence, a URL, 0 (a camera)
        for t in frame.tracks:                          # id, box (x1, y1, x2, y2 in the image's pixels), score
            print(frame.frame_index, t.track_id, t.box, t.score)
        cv2.imshow("gsdt", frame.plot())                # the image with boxes and ids drawn

The same model, precision and input-size policy as ``gsdt track`` (and the service's defaults), so the same
source gives the same rows; :func:`load_engine` loads once for many calls (``track(..., engine=engine)``).
No web framework and no server: for another process or machine, use the service and ``service.client``.
"""

from __future__ import annotations

import warnings
from collections.abc import Generator, Iterable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, cast

import numpy as np

from gsdt_core.drawing import Trails
from gsdt_core.io.sources import (
    ArraySource,
    FrameSource,
    StridedSource,
    as_bgr_image,
    check_stride,
    open_source,
    source_kind,
    tracked_fps,
)
from gsdt_core.offline import FrameSizeWatch, TrackedFrame, track_frames
from gsdt_core.pipeline import Engine, StreamOptions, StreamState
from gsdt_core.precision import DEFAULT_PRECISION_MODE, parse_precision_mode
from gsdt_core.sizes import AUTO_SIZE, parse_input_size

Source = str | Path | int | FrameSource | Sequence[str | Path] | Iterable[np.ndarray]
"""What :func:`track` takes: a path, glob pattern (``"frames/*.jpg"``) or URL (as ``gsdt track``), a camera index,
a list of image file paths (the frames of one sequence, in order), an open :class:`FrameSource`, or BGR uint8 images
``[H, W, 3]`` (a list, a generator, an array ``[N, H, W, 3]``, or one image)."""


def load_engine(weights: str | Path | None = None, *, device: str = "cpu",
                precision: str = DEFAULT_PRECISION_MODE, input_size: str | tuple[int, int] = AUTO_SIZE,
                calibration: str | Path | None = None, warmup_batches: Sequence[int] = (1,),
                warmup_frames: int = 1) -> Engine:
    """Load a checkpoint (None: the bundled model) as ``gsdt track`` does, ready to track.

    ``precision``: ``auto`` (int8 on a CPU where the weights have their calibration artefact, else bf16 where it
    runs fast, else fp32), ``fp32``, ``bf16``, ``bf16-mixed``, ``int8``... (:data:`PRECISION_MODES`).
    ``input_size``: ``"auto"`` (the model's, or smaller for a stream whose people are tall), or a fixed
    ``"WxH"`` / ``(w, h)``. The fused network is built and warmed up before this returns (a second or two), so
    the first frame runs at the tracking rate: ``warmup_frames`` steps at each of ``warmup_batches`` (a server
    batching streams warms up its largest batch too; ``()``: no warm-up).
    """
    size = parse_input_size(input_size)
    mode, mixed = parse_precision_mode(precision)
    engine = Engine.load(weights, device=device, input_size=size, precision=mode, mixed=mixed,
                         calibration=calibration, auto_input_size=size is None)
    if warmup_batches:
        engine.warmup(warmup_batches, frames=warmup_frames)
    return engine


def _warn_unreadable(frame_index: int, path: Path, why: str) -> None:
    """A folder's or sequence's image file that cannot be decoded: skipped, with a warning."""
    warnings.warn(f"frame {frame_index} ({path}) skipped: {why}", UserWarning, stacklevel=2)


def _warn_reconnect(message: str) -> None:
    """A live source that stopped delivering, being opened again (``reconnect_s``): a warning a step."""
    warnings.warn(message, UserWarning, stacklevel=2)


def _frame_source(source: Source, fps: float | None, timeout_s: float, realtime: bool,
                  vid_stride: int, reconnect_s: float = 0.0) -> tuple[FrameSource, bool]:
    """The source to read (``vid_stride``'s frames of it) and whether :func:`track` opened it (and so closes it).
    A stride or ``realtime`` the source cannot take is refused before it is opened."""
    if isinstance(source, bool):  # a bool is an int: not a camera
        raise TypeError(f"source: expected a path, URL, camera index, FrameSource or images, got {source!r}")
    if isinstance(source, int):
        source = str(source)
    if vid_stride != 1 and isinstance(source, str | Path):
        check_stride(vid_stride, str(source), source_kind(source).live)
    if (realtime or reconnect_s) and not (isinstance(source, str | Path) and source_kind(source).live):
        what = source_kind(source).described if isinstance(source, str | Path) else f"a {type(source).__name__}"
        if realtime:
            raise ValueError(f"realtime is for stream URLs and cameras, whose frames come whether or not they are "
                             f"taken; {source} is {what}, whose frames are all tracked")
        raise ValueError(f"reconnect_s is for stream URLs and cameras; {source} is {what}, which has an end")
    frames: FrameSource
    if isinstance(source, FrameSource):
        frames, owned = source, False
    elif isinstance(source, str | Path) or (isinstance(source, list | tuple) and source
                                            and all(isinstance(s, str | Path) for s in source)):
        frames, owned = open_source(source, open_timeout_s=timeout_s, read_timeout_s=timeout_s,
                                    latest_only=realtime, on_unreadable=_warn_unreadable, reconnect_s=reconnect_s,
                                    on_reconnect=_warn_reconnect), True
    elif isinstance(source, np.ndarray) and (source.ndim == 2 or (source.ndim == 3 and source.shape[2] == 3)):
        frames, owned = ArraySource([source], fps=fps, name="image"), True
    elif isinstance(source, Iterable):
        frames, owned = ArraySource(cast(Iterable[np.ndarray], source), fps=fps), True
    else:
        raise TypeError(f"source: expected a path, URL, camera index, FrameSource or images, got a "
                        f"{type(source).__name__}")
    if vid_stride == 1:
        return frames, owned
    try:
        return StridedSource(frames, vid_stride), owned
    except ValueError:
        if owned:
            frames.close()
        raise


def _check_options(options: dict[str, Any]) -> None:
    """Raise TypeError for keywords that are not :class:`StreamOptions` fields (fps and input_size are named)."""
    known = [f for f in StreamOptions.__dataclass_fields__ if f not in ("fps", "input_size")]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise TypeError(f"unknown stream option(s) {', '.join(unknown)}; expected some of {', '.join(known)}")


class TrackStream(Iterator[TrackedFrame]):
    """The frames of one tracked source, each tracked when asked for (:func:`track` returns one).

    Iterate it once; ``close()`` (or ``with``, or the end of the source) stops the reader and closes a source
    that :func:`track` opened. ``engine`` is the model it runs; ``state`` the stream's tracker state."""

    def __init__(self, engine: Engine, source: FrameSource, options: StreamOptions, owned: bool) -> None:
        self.engine = engine
        self.source = source
        self.state = engine.new_stream(options)
        self._owned = owned
        self._frames: Generator[TrackedFrame, None, None] = track_frames(engine, source, self.state)

    def __next__(self) -> TrackedFrame:
        try:
            return next(self._frames)
        except StopIteration:
            said = self.source.ended_early()
            if said is not None:  # a video cut off: its frames end here, and the caller should know why
                warnings.warn(said, UserWarning, stacklevel=2)
            self.close()
            raise
        except BaseException:  # a bad frame or Ctrl-C: nothing more comes
            self.close()
            raise

    def close(self) -> None:
        """Stop reading and close the source if :func:`track` opened it; harmless to call twice."""
        self._frames.close()
        if self._owned:
            self.source.close()

    def __enter__(self) -> TrackStream:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        if hasattr(self, "_frames"):  # not when __init__ failed
            self.close()


def track(source: Source, weights: str | Path | None = None, *, engine: Engine | None = None,
          device: str = "cpu", precision: str = DEFAULT_PRECISION_MODE,
          input_size: str | tuple[int, int] = AUTO_SIZE, calibration: str | Path | None = None,
          fps: float | None = None, timeout_s: float = 10.0, realtime: bool = False, vid_stride: int = 1,
          reconnect_s: float = 0.0, **options: Any) -> TrackStream:
    """Track ``source`` frame by frame: ``for frame in track(source)`` gives a :class:`TrackedFrame` per frame,
    in order (``frame.frame_index`` from 1, ``frame.image`` BGR ``[H, W, 3]``, ``frame.tracks``: ``track_id``,
    ``box`` x1, y1, x2, y2 in the image's pixels, ``score``, ``state``; ``frame.plot()``).

    Args:
        source: a video file, image folder, MOT sequence folder, glob pattern of images (``"frames/*.jpg"``,
            natural order), stream URL or camera index (as ``gsdt track``), a list of image file paths (frames
            in the order given), an open :class:`FrameSource` (left open), or BGR uint8 images: a list, a
            generator, an array ``[N, H, W, 3]``, or one image ``[H, W, 3]``.
        weights, device, precision, input_size, calibration: the model, as :func:`load_engine` loads it; or
        engine: one already loaded (then only ``input_size`` is used: a fixed ``"WxH"`` is this stream's own,
            ``"auto"`` the engine's policy).
        fps: the frame rate (default: the source's, else 30): how long a lost track is kept.
        timeout_s: a stream or camera: seconds to wait for it to open and for each frame.
        realtime: a stream or camera: track the newest frame, skipping those that came while the tracker was
            busy (as ``gsdt track --realtime``; frame numbers are the received ones, with gaps).
        vid_stride: a file, folder, sequence or images: track frames 1, 1 + N, 1 + 2N, ... only (as ``gsdt
            track --vid-stride``; their own numbers; the tracker runs at ``fps`` / N).
        reconnect_s: a stream or camera that stops delivering (a network drop, a camera reboot): open it again,
            for up to this many seconds (``math.inf``: as long as it takes), a ``UserWarning`` a step; frame
            numbers go on (as ``gsdt track --reconnect``). 0: the frames end there.
        options: per-stream options of :class:`StreamOptions` (``det_thresh``, ``high_thresh``, ``layer``...).

    A path where nothing is, a stream that does not open, weights that do not load or an unknown option fail
    here, before the first frame; an image that is not BGR uint8 fails at its frame. An image file of a folder or
    sequence that cannot be decoded (truncated, broken) is skipped with a ``UserWarning``: no frame of its number
    comes, the frames after it keep theirs (as ``gsdt track`` skips it).
    """
    _check_options(options)
    frames, owned = _frame_source(source, fps, timeout_s, realtime, vid_stride, reconnect_s)
    try:
        stream_options = StreamOptions(fps=tracked_fps(frames, fps), input_size=parse_input_size(input_size), **options)
        if engine is None:
            engine = load_engine(weights, device=device, precision=precision, input_size=input_size,
                                 calibration=calibration)
        return TrackStream(engine, frames, stream_options, owned)
    except BaseException:
        if owned:
            frames.close()
        raise


class StreamTracker:
    """One stream tracked frame by frame from the caller's own loop (a callback, a camera SDK, a queue):
    ``tracker.update(image)`` tracks the next frame and returns its :class:`TrackedFrame`; the tracks and their
    ids carry over from call to call. :func:`stream_tracker` makes one; ``state`` is the stream's tracker state.

    A frame that is not a BGR uint8 image raises ValueError and counts for nothing: the stream goes on from the
    frame before it. :meth:`snapshot` is the stream as bytes, for ``stream_tracker(resume=...)`` to go on from in
    another process (a restart, another machine), as the service's replicas do."""

    def __init__(self, engine: Engine, options: StreamOptions, resume: bytes | None = None) -> None:
        self.engine = engine
        self._trails = Trails()  # the tracks' recent paths, for ``TrackedFrame.plot`` (not in a snapshot)
        self._sizes = FrameSizeWatch()  # a frame of another size than the one before starts the tracks again
        if resume is None:
            self.state: StreamState = engine.new_stream(options)
            return
        state = StreamState.from_bytes(resume)
        if state.made_by_other(engine.model_fingerprint):
            warnings.warn(f"the snapshot was made by other weights ({str(state.model)[:12]}..., these are "
                          f"{engine.model_fingerprint[:12]}...): its tracks start again, the frame count and the ids "
                          "go on", stacklevel=3)
            state = engine.carry_on(state)
        self.state = state

    @property
    def frame_index(self) -> int:
        """The last frame tracked (0 before the first)."""
        return int(self.state.frame_index)

    def update(self, image: np.ndarray) -> TrackedFrame:
        """Track the next frame: ``image`` BGR uint8 ``[H, W, 3]`` (or grey ``[H, W]``), any size; a frame of
        another size than the one before starts the tracks again (ids go on; ``size_changed`` says so)."""
        checked = as_bgr_image(image, self.frame_index + 1)
        changed = self._sizes.check(self.state, checked)
        result = self.engine.step(self.state, checked)
        return TrackedFrame(self.frame_index, checked, result, self.state.options.counters,
                            self._trails.update(result), size_changed=changed)

    def snapshot(self) -> bytes:
        """The stream as it is after the last frame (its tracks, Kalman states, embeddings, graph nodes, options
        and the model's fingerprint): ``stream_tracker(resume=snapshot)`` goes on from it, with the same ids."""
        return self.state.to_bytes()


def stream_tracker(weights: str | Path | None = None, *, engine: Engine | None = None, device: str = "cpu",
                   precision: str = DEFAULT_PRECISION_MODE, input_size: str | tuple[int, int] = AUTO_SIZE,
                   calibration: str | Path | None = None, fps: float | None = None, resume: bytes | None = None,
                   **options: Any) -> StreamTracker:
    """A :class:`StreamTracker` for frames the caller pushes one at a time, at ``fps`` (how long a lost track is
    kept; default 30). The model as :func:`load_engine` loads it, or ``engine`` (``input_size`` as in
    :func:`track`); ``options``: :class:`StreamOptions` keywords (``det_thresh``, ...). Raises as :func:`track`
    does, before any frame.

    ``resume``: a :meth:`StreamTracker.snapshot` to go on from, with its own options (so ``fps``, ``input_size``
    and ``options`` are refused beside it). A snapshot of other weights warns and starts its tracks again (their
    embeddings are the other network's), the frame count and the ids going on."""
    _check_options(options)
    if resume is not None:
        given = [name for name, set_ in (("fps", fps is not None), ("input_size", input_size != AUTO_SIZE),
                                         *((k, True) for k in options)) if set_]
        if given:
            raise ValueError(f"resume: the stream goes on with the snapshot's options; got {', '.join(given)} too")
        if not isinstance(resume, bytes):
            raise TypeError(f"resume: expected the bytes of StreamTracker.snapshot(), got {type(resume).__name__}")
    stream_options = StreamOptions(fps=30.0 if fps is None else fps, input_size=parse_input_size(input_size),
                                   **options)
    if engine is None:
        engine = load_engine(weights, device=device, precision=precision, input_size=input_size,
                             calibration=calibration)
    return StreamTracker(engine, stream_options, resume)
