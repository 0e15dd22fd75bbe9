"""Writing annotated video with the codec the output's extension asks for, checked against this OpenCV build.

=========  ======  ==================================================================================
extension  fourcc  why
=========  ======  ==================================================================================
``.webm``  VP80    VP8 in WebM plays in every current browser (Chrome, Firefox, Edge, Safari); the default
``.mp4``   avc1    H.264 in MP4 plays in every browser, but only where OpenCV's FFmpeg has an H.264 encoder
``.mkv``   VP80    VP8 in Matroska (players, not browsers)
``.avi``   MJPG    Motion JPEG in AVI (players, not browsers; large, fast)
=========  ======  ==================================================================================

VP8 rather than VP9: both play in browsers, but this OpenCV's libvpx-vp9 encoded 640x480 frames at ~2.5 frames/s
against ~15 for VP8 on the project's CPU. MPEG-4 Part 2 (``mp4v``, what OpenCV writes into .mp4 by default)
plays in no browser, so it is not offered. The opencv-python-headless wheels' FFmpeg carries no software H.264
encoder (only ``h264_v4l2m2m``, a hardware one), so ``.mp4`` is refused there with a message naming ``.webm``.
"""

from __future__ import annotations

import queue
import tempfile
import threading
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from gsdt_core.io.sources import backend_messages, native_stderr_captured

VIDEO_CODECS: dict[str, str] = {".webm": "VP80", ".mp4": "avc1", ".mkv": "VP80", ".avi": "MJPG"}
BROWSER_PLAYABLE: frozenset[str] = frozenset({".webm", ".mp4"})
DEFAULT_VIDEO_EXTENSION = ".webm"

_probed: dict[str, tuple[bool, str]] = {}


def fourcc_text(code: float | int) -> str:
    """``CAP_PROP_FOURCC`` / ``VideoWriter_fourcc`` number -> its four characters (``'VP80'``)."""
    value = int(code)
    return "".join(chr((value >> (8 * k)) & 0xFF) for k in range(4))


def codec_for(path: Path | str) -> str:
    """The fourcc written for ``path``'s extension (see the module table).

    Raises:
        ValueError: an extension without a codec here.
    """
    ext = Path(path).suffix.lower()
    if ext not in VIDEO_CODECS:
        choices = ", ".join(f"{e} ({c})" for e, c in VIDEO_CODECS.items())
        raise ValueError(f"expected a video file name ending in one of {choices}, got {str(path)!r}")
    return VIDEO_CODECS[ext]


def _open_writer(path: Path, fourcc: str, fps: float, size: tuple[int, int]) -> tuple[cv2.VideoWriter, str]:
    """A ``cv2.VideoWriter`` (maybe not opened) and what OpenCV/FFmpeg said while opening it."""
    with native_stderr_captured() as messages:  # FFmpeg's "tag ... not supported, fallback" chatter
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*fourcc), fps, size)
    return writer, backend_messages(messages)


def probe_codec(extension: str) -> tuple[bool, str]:
    """Whether this OpenCV build writes ``extension``'s codec: 3 frames into a temporary file, read back with
    the same fourcc. Returns ``(works, what OpenCV/FFmpeg said)``; cached per extension."""
    ext = extension.lower()
    if ext in _probed:
        return _probed[ext]
    fourcc = codec_for(f"probe{ext}")
    with tempfile.TemporaryDirectory(prefix="gsdt-codec-") as tmp:
        target = Path(tmp) / f"probe{ext}"
        writer, said = _open_writer(target, fourcc, 10.0, (64, 48))
        works = writer.isOpened()
        if works:
            frame = np.zeros((48, 64, 3), np.uint8)
            for k in range(3):
                frame[:, :, k % 3] = 80 * (k + 1)
                writer.write(frame)
        writer.release()
        if works:
            capture = cv2.VideoCapture(str(target))
            frames = 0
            while capture.read()[0]:
                frames += 1
            works = frames == 3 and fourcc_text(capture.get(cv2.CAP_PROP_FOURCC)).upper() == fourcc.upper()
            capture.release()
    _probed[ext] = (works, said)
    return works, said


def check_video_output(path: Path | str) -> str:
    """The fourcc ``path`` will be written with, after checking this OpenCV build can write it.

    Raises:
        ValueError: an unknown extension, or a codec this build cannot write (naming what works instead).
    """
    path = Path(path)
    fourcc = codec_for(path)
    works, said = probe_codec(path.suffix)
    if works:
        return fourcc
    others = [e for e in VIDEO_CODECS if e != path.suffix.lower() and probe_codec(e)[0]]
    playable = [e for e in others if e in BROWSER_PLAYABLE]
    hint = f"; this build writes {', '.join(others)}" if others else ""
    if playable:
        hint += f" ({', '.join(playable)} plays in a browser)"
    said = f" (OpenCV/FFmpeg said: {said})" if said else ""
    raise ValueError(
        f"cannot write {path}: this OpenCV build ({cv2.__version__}) cannot encode {fourcc} into "
        f"{path.suffix.lower()}{said}{hint}"
    )


class AnnotatedVideoWriter:
    """Writes BGR uint8 frames ``[H, W, 3]`` of one size to a video file on a background thread.

    The encoder (VP8 runs at ~15 frames/s at 640x480 here) works beside the tracker instead of after each step;
    at most ``queue_size`` frames wait. The file is opened at the first frame (its size), and closing waits for
    every queued frame, so the file is complete after :meth:`close` (also on Ctrl-C, via the context manager).
    """

    def __init__(self, path: Path | str, fps: float, queue_size: int = 16) -> None:
        self.path = Path(path)
        self.fourcc = check_video_output(self.path)
        self.fps = fps
        self.frames_written = 0
        self._queue: queue.Queue[np.ndarray | None] = queue.Queue(maxsize=queue_size)
        self._thread: threading.Thread | None = None
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None
        self._error: BaseException | None = None

    def _run(self) -> None:
        while True:
            frame = self._queue.get()
            if frame is None:
                return
            if self._error is None and self._writer is not None:
                try:
                    self._writer.write(frame)
                    self.frames_written += 1
                except cv2.error as err:  # keep draining so that write() never blocks forever
                    self._error = err

    @property
    def size(self) -> tuple[int, int] | None:
        """``(width, height)`` of the video: its first frame's; None before it."""
        return self._size

    def write(self, frame: np.ndarray) -> None:
        """Queue one frame; ValueError for a frame of another size than the first, or after a writer failure."""
        if self._error is not None:
            raise ValueError(f"writing {self.path} failed: {self._error}")
        h, w = frame.shape[:2]
        if self._size is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer, said = _open_writer(self.path, self.fourcc, self.fps, (w, h))
            if not self._writer.isOpened():
                raise ValueError(
                    f"cannot open {self.path} for {self.fourcc} video at {w}x{h}: {said or 'no reason given'}"
                )
            self._size = (w, h)
            self._thread = threading.Thread(target=self._run, name="gsdt-video-writer", daemon=True)
            self._thread.start()
        elif (w, h) != self._size:
            raise ValueError(f"expected frames of {self._size[0]}x{self._size[1]} for {self.path}, got {w}x{h}")
        self._queue.put(frame)

    def close(self) -> None:
        """Write what is queued, then finish the file (harmless to call twice)."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def __enter__(self) -> AnnotatedVideoWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()
