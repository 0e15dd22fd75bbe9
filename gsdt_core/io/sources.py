"""Frame sources: a video file, a folder of images, a MOTChallenge sequence folder, image files (a glob pattern or a
list), a network stream or a camera.

:func:`source_kind` tells them apart from what the user typed (:class:`SourceKind`): ``rtsp://``, ``rtsps://``,
``rtmp://``, ``http://`` and ``https://`` URLs are network streams (opened with OpenCV's FFmpeg backend), a plain
number is a camera index (``0``: the first camera), a pattern such as ``frames/*.jpg`` where no such path exists
the image files it matches, a list or tuple of paths those image files; anything else is a path.

Every source is iterable over ``(frame_index, image)`` with ``frame_index`` counting from 1 and ``image`` a BGR
uint8 array ``[H, W, 3]``, and is a context manager that releases what it holds::

    with open_source("/data/TUD-Stadtmitte") as source:
        for frame_index, image in source:
            ...
"""

from __future__ import annotations

import contextlib
import glob
import os
import re
import sys
import tempfile
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Sequence, Sized
from enum import Enum
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from gsdt_core.io.seqinfo import SEQINFO_FILENAME, SequenceInfo, read_seqinfo

IMAGE_EXTENSIONS: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".bmp")
# what a folder of recordings holds (OpenCV's FFmpeg backend reads these and more: any file may be given by name)
VIDEO_EXTENSIONS: tuple[str, ...] = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv",
                                     ".flv", ".ts", ".mts")

# Told of a frame that cannot be decoded -- an image file of a folder or sequence (empty, cut off in its header), a
# video's frame lost to damaged data -- with its frame number, the file's path and why: that frame is then skipped,
# the frames after it keep their own numbers. Without one, such a frame raises ValueError.
OnUnreadable = Callable[[int, Path, str], None]

_DIGITS = re.compile(r"(\d+)")
_URL = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")
_GLOB_MAGIC = re.compile(r"[*?[]")
STREAM_SCHEMES: tuple[str, ...] = ("rtsp", "rtsps", "rtmp", "http", "https")


class SourceKind(str, Enum):
    """What a ``SOURCE`` argument names (see :func:`source_kind`)."""

    MOT_SEQUENCE = "mot-sequence"  # a folder with seqinfo.ini and its image folder
    IMAGE_FOLDER = "image-folder"  # a folder of .jpg/.png/.bmp images
    IMAGE_FILES = "image-files"  # image files as one sequence: a glob pattern (frames/*.jpg) or a list of them
    VIDEO_FILE = "video-file"  # a file OpenCV decodes
    STREAM = "stream"  # rtsp://, rtsps://, rtmp://, http://, https:// (OpenCV's FFmpeg backend)
    CAMERA = "camera"  # a camera index: 0, 1, ... (OpenCV's camera backends, V4L2 on Linux)

    @property
    def live(self) -> bool:
        """Frames arrive as they are made: no frame count, read once, stopped by the user."""
        return self in (SourceKind.STREAM, SourceKind.CAMERA)

    @property
    def described(self) -> str:
        """The kind in words, for a message: "a MOT sequence", "an image folder", "image files", ..."""
        return _DESCRIBED[self]


_DESCRIBED = {SourceKind.MOT_SEQUENCE: "a MOT sequence", SourceKind.IMAGE_FOLDER: "an image folder",
              SourceKind.IMAGE_FILES: "image files", SourceKind.VIDEO_FILE: "a video file",
              SourceKind.STREAM: "a stream", SourceKind.CAMERA: "a camera"}


def source_kind(source: str | Path | Sequence[str | Path]) -> SourceKind:
    """The kind of source ``source`` names, from its text and, for a path, what is there.

    A ``str`` of digits only is a camera index (a file or folder named ``0`` is ``./0``); a ``scheme://`` prefix is
    a network stream; a ``str`` with ``*``, ``?`` or ``[`` where no such path exists is a glob pattern of image
    files; a list or tuple is image files. A :class:`~pathlib.Path` is always a path.

    Raises:
        ValueError: a URL whose scheme is not one of :data:`STREAM_SCHEMES`.
        FileNotFoundError: a path where nothing exists, a pattern that matches no image file.
    """
    if isinstance(source, list | tuple):
        return SourceKind.IMAGE_FILES
    assert isinstance(source, str | Path)
    if isinstance(source, str):
        text = source.strip()
        if text.isdigit():
            return SourceKind.CAMERA
        match = _URL.match(text)
        if match:
            if match.group(1).lower() in STREAM_SCHEMES:
                return SourceKind.STREAM
            raise ValueError(
                f"expected a stream URL with one of the schemes {', '.join(s + '://' for s in STREAM_SCHEMES)}, "
                f"got {text!r}"
            )
    path = Path(source)
    if not path.exists() and isinstance(source, str) and _GLOB_MAGIC.search(source):
        if not any(is_image_file(m) for m in glob.iglob(source, recursive=True)):  # one match will do here
            raise FileNotFoundError(f"expected image files ({', '.join(IMAGE_EXTENSIONS)}) matching the pattern "
                                    f"{source}, found none")
        return SourceKind.IMAGE_FILES
    if not path.exists():
        raise FileNotFoundError(
            f"expected a video file, an image folder, a MOTChallenge sequence folder, a stream URL "
            f"({', '.join(s + '://' for s in STREAM_SCHEMES)}) or a camera index at {path}, found nothing"
        )
    if path.is_dir():
        return SourceKind.MOT_SEQUENCE if (path / SEQINFO_FILENAME).is_file() else SourceKind.IMAGE_FOLDER
    return SourceKind.VIDEO_FILE


@contextlib.contextmanager
def native_stderr_captured() -> Iterator[list[str]]:
    """Capture what native code (OpenCV, FFmpeg) writes to file descriptor 2 inside the block.

    OpenCV and FFmpeg print their warnings straight to fd 2 (``[ WARN:0@2.7] global cap_v4l.cpp:914 open ...``,
    ``[tcp @ 0x...] Connection to tcp://... failed``), past ``sys.stderr``. The list yielded is filled, when the
    block ends, with the non-empty lines captured, for an error message to quote; nothing reaches the terminal.
    """
    lines: list[str] = []
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2 (a daemon): nothing to capture
        yield lines
        return
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield lines
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            text = sink.read().decode("utf-8", errors="replace")
            lines.extend(line.strip() for line in text.splitlines() if line.strip())


# OpenCV's "[ WARN:0@2.7] global cap_v4l.cpp:914 " and FFmpeg's "[tcp @ 0x55d0c1a2b3c0] " line prefixes
_NATIVE_PREFIX = re.compile(
    r"^(?:\[\s*(?:WARN|ERROR|INFO)[^\]]*\]\s*(?:global\s+\S+\s+)?|\[[\w ,-]+ @ 0x[0-9a-fA-F]+\]\s*)"
)


def backend_messages(lines: list[str], limit: int = 3) -> str:
    """The last ``limit`` native messages, without OpenCV's ``[ WARN:0@1.2] global file.cpp:123`` prefix, joined
    for an error message ("" when there are none)."""
    cleaned = [_NATIVE_PREFIX.sub("", line) for line in lines]
    unique = list(dict.fromkeys(c for c in cleaned if c))
    return "; ".join(unique[-limit:])


def _natural_key(path: Path) -> tuple[tuple[int, int | str], ...]:
    """Sort key that orders ``frame2`` before ``frame10`` (zero-padded names sort as plain text would)."""
    return tuple((0, int(part)) if part.isdigit() else (1, part.lower()) for part in _DIGITS.split(path.name) if part)


def is_image_file(path: str | Path) -> bool:
    """A file with one of :data:`IMAGE_EXTENSIONS` (what a folder's frames are)."""
    return Path(path).suffix.lower() in IMAGE_EXTENSIONS and Path(path).is_file()


def videos_in(folder: str | Path) -> list[Path]:
    """The video files (:data:`VIDEO_EXTENSIONS`) directly in a folder, in natural name order; [] for a folder that
    holds images (its frames), a MOT sequence, or no such file."""
    path = Path(folder)
    if not path.is_dir() or (path / SEQINFO_FILENAME).is_file():
        return []
    videos: list[Path] = []
    with os.scandir(path) as entries:  # a folder of frames answers at its first image, not after a listing
        for entry in entries:
            suffix = os.path.splitext(entry.name)[1].lower()
            if suffix in IMAGE_EXTENSIONS and entry.is_file():
                return []
            if suffix in VIDEO_EXTENSIONS and entry.is_file():
                videos.append(Path(entry.path))
    return sorted(videos, key=_natural_key)


def glob_images(pattern: str) -> list[Path]:
    """The image files a glob pattern matches (``frames/*.jpg``; ``**`` spans folders), in natural order: folder by
    folder, ``frame2`` before ``frame10``."""
    files = [Path(m) for m in glob.glob(pattern, recursive=True) if is_image_file(m)]
    return sorted(files, key=lambda p: (str(p.parent), _natural_key(p)))


def _read_image(path: Path) -> np.ndarray:
    """Decode one image file as BGR uint8 ``[H, W, 3]``; ValueError naming the file when it cannot be decoded."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"expected a decodable image (jpg/png/bmp) at {path}, OpenCV could not read it")
    return image


def _read_frame(path: Path, index: int, on_unreadable: OnUnreadable | None) -> np.ndarray | None:
    """Frame ``index``'s image from ``path``; None (``on_unreadable`` told) for a file that cannot be decoded,
    ValueError without ``on_unreadable``."""
    try:
        return _read_image(path)
    except ValueError:
        if on_unreadable is None:
            raise
        on_unreadable(index, path, "OpenCV could not decode it (an empty, cut-off or broken file?)")
        return None


class FrameSource(ABC):
    """A finite stream of frames ``(frame_index_from_1, BGR uint8 image [H, W, 3])``.

    Attributes:
        name: a short name for the stream (the sequence, folder or file stem).
        fps: frames per second when known, else ``None``.
        num_frames: number of frames when known, else ``None``.
        path: where the frames come from.
        live: frames arrive as they are made (a stream or a camera): no length, read once.
    """

    live: bool = False
    name: str
    fps: float | None
    num_frames: int | None
    path: Path

    @abstractmethod
    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(frame_index, image)`` from the first frame; ``frame_index`` counts from 1."""

    def frames(self, stride: int = 1) -> Iterator[tuple[int, np.ndarray]]:
        """Frames ``1, 1 + stride, 1 + 2 * stride, ...`` with their own numbers. Here every frame is read and the
        others dropped; a source that can skip a frame without decoding it (image files, a video's ``grab``)
        does so."""
        for index, image in self:
            if (index - 1) % stride == 0:
                yield index, image

    def close(self) -> None:  # noqa: B027 - an optional hook: sources that hold nothing inherit the no-op
        """Release held resources (a video capture); harmless to call twice."""

    def ended_early(self) -> str | None:
        """After a pass: what to say when its frames ran out before the count the source announces (a video cut
        off); None when they did not, or the source cannot tell."""
        return None

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(path={str(self.path)!r}, name={self.name!r}, fps={self.fps!r}, "
            f"num_frames={self.num_frames!r})"
        )


class ImageFilesSource(FrameSource):
    """Image files as the frames of one sequence, in the order given, frames from 1: the files a glob pattern
    matches (``open_source("frames/*.jpg")``, in natural order) or a list of them (``gsdt track frames/*.jpg``, as
    the shell expands it). ``name``: by default the folder of the first file. A file that cannot be decoded raises
    ValueError at its frame, or is skipped after telling ``on_unreadable`` (:data:`OnUnreadable`)."""

    def __init__(self, files: Sequence[str | Path], name: str | None = None, fps: float | None = None,
                 on_unreadable: OnUnreadable | None = None) -> None:
        """Raises ValueError for no files or a file that is not a .jpg/.jpeg/.png/.bmp image, FileNotFoundError
        for one that is not there."""
        paths = [Path(f) for f in files]
        if not paths:
            raise ValueError(f"expected image files ({', '.join(IMAGE_EXTENSIONS)}), got none")
        for file in paths:
            if not file.is_file():
                raise FileNotFoundError(f"expected an image file at {file}, found none")
            if file.suffix.lower() not in IMAGE_EXTENSIONS:
                raise ValueError(f"expected image files ({', '.join(IMAGE_EXTENSIONS)}) as the frames of one "
                                 f"sequence, got {file}")
        self._take(paths, name, fps, on_unreadable)

    @classmethod
    def _listed(cls, files: list[Path], name: str | None, fps: float | None,
                on_unreadable: OnUnreadable | None) -> ImageFilesSource:
        """One of image files already found to be there (a folder's listing, a pattern's matches): not stat-ed
        again, which a folder of 100 000 frames on a network share would feel."""
        source = cls.__new__(cls)
        source._take(files, name, fps, on_unreadable)
        return source

    def _take(self, files: list[Path], name: str | None, fps: float | None,
              on_unreadable: OnUnreadable | None) -> None:
        self.files: list[Path] = files
        self.on_unreadable = on_unreadable
        self.path = files[0].parent
        self.name = name or self.path.resolve().name or "images"
        self.fps = fps
        self.num_frames = len(files)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        return self.frames()

    def frames(self, stride: int = 1) -> Iterator[tuple[int, np.ndarray]]:
        for index in range(1, len(self.files) + 1, stride):  # the files in between are not read
            image = _read_frame(self.files[index - 1], index, self.on_unreadable)
            if image is not None:
                yield index, image


class ImageFolderSource(ImageFilesSource):
    """Every ``.jpg/.jpeg/.png/.bmp`` image in a folder (not recursive), in natural name order, frames from 1.
    A file that cannot be decoded raises ValueError at its frame, or is skipped after telling ``on_unreadable``
    (:data:`OnUnreadable`)."""

    def __init__(self, folder: Path | str, fps: float | None = None,
                 on_unreadable: OnUnreadable | None = None) -> None:
        """Raises FileNotFoundError for a missing folder, ValueError for a folder without images."""
        path = Path(folder)
        if not path.is_dir():
            raise FileNotFoundError(f"expected a folder of images at {path}, found none")
        files = sorted((p for p in path.iterdir() if is_image_file(p)), key=_natural_key)
        if not files:
            videos = videos_in(path)
            held = (f"; it holds {len(videos)} video file{'s' if len(videos) != 1 else ''} ({videos[0].name}...): "
                    "each is a source of its own (gsdt track tracks such a folder's videos one after another)"
                    if videos else "")
            raise ValueError(
                f"expected image files with extensions {', '.join(IMAGE_EXTENSIONS)} in {path}, found none{held}"
            )
        self._take(files, path.name, fps, on_unreadable)  # listed just now: not checked again
        self.path = path


class MotSequenceSource(FrameSource):
    """A MOTChallenge sequence folder: ``seqinfo.ini`` plus ``<imDir>/000001<imExt> ...``.

    Frames ``1..seqLength`` are read from ``<imDir>/{index:06d}<imExt>``; when the file gives no ``seqLength``,
    every image in ``imDir`` is used in name order.

    A file that cannot be decoded raises ValueError at its frame, or is skipped after telling ``on_unreadable``
    (:data:`OnUnreadable`); an image of another size than ``seqinfo.ini`` says raises ValueError either way.

    Attributes:
        info: the parsed ``seqinfo.ini``.
    """

    def __init__(self, folder: Path | str, on_unreadable: OnUnreadable | None = None) -> None:
        """Raises FileNotFoundError (no folder, no seqinfo.ini, no image folder, missing frames) or ValueError
        (malformed seqinfo.ini, no images)."""
        self.on_unreadable = on_unreadable
        self.path = Path(folder)
        if not self.path.is_dir():
            raise FileNotFoundError(f"expected a MOTChallenge sequence folder at {self.path}, found none")
        self.info: SequenceInfo = read_seqinfo(self.path / SEQINFO_FILENAME)
        image_dir = self.path / self.info.im_dir
        if not image_dir.is_dir():
            raise FileNotFoundError(
                f"expected the image folder '{self.info.im_dir}' named by {self.path / SEQINFO_FILENAME} at "
                f"{image_dir}, found none"
            )
        if self.info.seq_length is not None:
            self.files = [image_dir / f"{index:06d}{self.info.im_ext}" for index in range(1, self.info.seq_length + 1)]
            missing = [f.name for f in self.files if not f.is_file()]
            if missing:
                shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
                raise FileNotFoundError(
                    f"expected {self.info.seq_length} frames (seqLength) in {image_dir}, "
                    f"missing {len(missing)}: {shown}"
                )
        else:
            self.files = sorted(
                (p for p in image_dir.iterdir() if p.is_file() and p.suffix.lower() == self.info.im_ext.lower()),
                key=_natural_key,
            )
            if not self.files:
                raise ValueError(f"expected '{self.info.im_ext}' images in {image_dir}, found none")
        self.name = self.info.name
        self.fps = self.info.frame_rate
        self.num_frames = len(self.files)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        return self.frames()

    def frames(self, stride: int = 1) -> Iterator[tuple[int, np.ndarray]]:
        expected = (self.info.im_height, self.info.im_width)
        for index in range(1, len(self.files) + 1, stride):  # the files in between are not read
            file = self.files[index - 1]
            image = _read_frame(file, index, self.on_unreadable)
            if image is None:
                continue
            if None not in expected and image.shape[:2] != expected:
                raise ValueError(
                    f"expected {self.info.im_width}x{self.info.im_height} images (imWidth x imHeight in "
                    f"{SEQINFO_FILENAME}), {file} is {image.shape[1]}x{image.shape[0]}"
                )
            yield index, image


# consecutive failed reads of a video before it is taken as ended; a frame that comes back within them is past
# damaged data (the frames lost there are told, as an unreadable image file is), not the end
MAX_BAD_READS = 250


class VideoFileSource(FrameSource):
    """A video file decoded with ``cv2.VideoCapture``; frames from 1.

    ``fps`` is ``CAP_PROP_FPS`` and ``num_frames`` is ``CAP_PROP_FRAME_COUNT`` (container metadata, which can be
    approximate); each is ``None`` when the container does not say. Each iteration starts again from the first
    frame. Damaged data in the middle of a file does not end it: reading goes on past it (up to
    :data:`MAX_BAD_READS` failed reads), the frames after it keep their numbers (by their timestamps, where the
    container has them), and each frame lost there raises ValueError, or is skipped after telling
    ``on_unreadable`` (:data:`OnUnreadable`). :attr:`last_frame` is the number of the last frame the latest
    pass reached: short of ``num_frames``, the file was cut off (or damaged to its end).
    """

    def __init__(self, file: Path | str, on_unreadable: OnUnreadable | None = None) -> None:
        """Raises FileNotFoundError for a missing file, ValueError when OpenCV cannot open or decode it."""
        self.on_unreadable = on_unreadable
        self.path = Path(file)
        if not self.path.is_file():
            raise FileNotFoundError(f"expected a video file at {self.path}, found none")
        self._capture: cv2.VideoCapture | None = self._open()
        ok, _ = self._capture.read()
        if not ok:
            self.close()
            raise ValueError(f"expected a video file with decodable frames at {self.path}, OpenCV decoded none")
        fps = float(self._capture.get(cv2.CAP_PROP_FPS))
        count = int(round(self._capture.get(cv2.CAP_PROP_FRAME_COUNT)))
        self.fps = fps if np.isfinite(fps) and fps > 0 else None
        self.num_frames = count if count > 0 else None
        self.name = self.path.stem
        self.last_frame = 0
        self._last_stamp: float | None = None

    def _open(self) -> cv2.VideoCapture:
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            capture.release()
            raise ValueError(f"expected a video file OpenCV can open (e.g. mp4, avi), could not open {self.path}")
        return capture

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        return self.frames()

    def frames(self, stride: int = 1) -> Iterator[tuple[int, np.ndarray]]:
        if self._capture is None:
            raise ValueError(f"expected an open source, {self.path} is already closed")
        self._capture.release()  # rewind by reopening: seeking is unreliable for some codecs
        self._capture = self._open()
        self.last_frame = 0
        self._last_stamp = None
        while self._capture is not None:
            previous = self.last_frame
            number = self._grab()  # demuxed and decoded (a frame in between too: its successors need it)
            if number is None:
                return
            for lost in range(previous + 1, number):
                if (lost - 1) % stride == 0:
                    self._lost(lost)
            if (number - 1) % stride:
                continue  # a frame in between: not converted
            ok, image = self._capture.retrieve()
            if not ok:
                self._lost(number)
                continue
            if image.ndim == 2:
                image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            yield number, image

    def ended_early(self) -> str | None:
        """After a pass: what to say when its frames ran out before the count the container announces (a file
        cut off, or damaged to its end); None when it was read to its end (give or take a frame: the count is
        metadata) or the container gives no count."""
        if self.num_frames is None or self.last_frame >= self.num_frames - 1:
            return None
        return (f"{self.path.name}: the video's frames ended at frame {self.last_frame} of the {self.num_frames} "
                "its container announces: the file is cut off, or damaged from there on")

    def _grab(self) -> int | None:
        """Grab the next frame: its number (past the frames that damaged data before it took, by the timestamps),
        or None at the end (:data:`MAX_BAD_READS` failed reads in a row)."""
        assert self._capture is not None
        failures = 0
        while not self._capture.grab():
            failures += 1
            if failures >= MAX_BAD_READS:
                return None
        stamp = self._stamp()
        number = self.last_frame + 1
        if failures and stamp is not None and self._last_stamp is not None:
            number += max(round(stamp - self._last_stamp) - 1, 0)
        self._last_stamp = stamp
        self.last_frame = number
        return number

    def _stamp(self) -> float | None:
        """The grabbed frame's timestamp in frames (None: the container gives no rate or time)."""
        if self.fps is None or self._capture is None:
            return None
        msec = float(self._capture.get(cv2.CAP_PROP_POS_MSEC))
        return msec * self.fps / 1000.0 if np.isfinite(msec) and msec >= 0 else None

    def _lost(self, number: int) -> None:
        """Frame ``number`` could not be decoded: told to ``on_unreadable``, or ValueError without one."""
        why = "the video's data there could not be decoded (a damaged file?)"
        if self.on_unreadable is None:
            raise ValueError(f"expected decodable frames in {self.path}: frame {number} could not be decoded")
        self.on_unreadable(number, self.path, why)

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


class ArraySource(FrameSource):
    """Images the caller already has: any iterable of BGR uint8 arrays ``[H, W, 3]`` (a list, or a generator
    reading a camera the caller's own way), frames from 1; a grey ``[H, W]`` image is taken as BGR. One pass for
    a generator (read as the tracker asks, up to the prefetch ahead); a list may be iterated again.

    Raises ValueError at the first item that is not such an image, naming its frame number and what it was."""

    def __init__(self, frames: Iterable[np.ndarray], fps: float | None = None, name: str = "frames") -> None:
        self._frames = frames
        self.path = Path(name)
        self.name = name
        self.fps = fps
        self.num_frames = len(frames) if isinstance(frames, Sized) else None

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for index, image in enumerate(self._frames, start=1):
            yield index, as_bgr_image(image, index)


class StridedSource(FrameSource):
    """Every ``stride``-th frame of a file, folder or sequence: frames ``1, 1 + stride, ...`` with their own
    numbers (``gsdt track --vid-stride``); ``fps`` is the source's divided by ``stride`` (the rate the tracker
    sees). Closing it closes the source.

    Raises ValueError for a stride below 1, or for a live source (whose frames come as they are made: take the
    newest with ``latest_only`` instead)."""

    def __init__(self, source: FrameSource, stride: int) -> None:
        check_stride(stride, source.name, source.live)
        self.source = source
        self.stride = stride
        self.path = source.path
        self.name = source.name
        self.fps = source.fps / stride if source.fps else None
        self.num_frames = -(-source.num_frames // stride) if source.num_frames is not None else None

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        return self.source.frames(self.stride)

    def close(self) -> None:
        self.source.close()

    def ended_early(self) -> str | None:
        return self.source.ended_early()


def check_stride(stride: int, name: str, live: bool) -> None:
    """Raise ValueError unless a :class:`StridedSource` of ``stride`` can read source ``name``: a stride of at
    least 1, and a source that is not live (callers check a path's kind before they open it)."""
    if stride < 1:
        raise ValueError(f"stride: expected a whole number of at least 1, got {stride}")
    if live:
        raise ValueError(f"stride is for files, folders and sequences; {name} is live (a stream or camera): track "
                         "its newest frames instead (realtime)")


def tracked_fps(source: FrameSource, recorded_fps: float | None = None) -> float:
    """The rate of the frames ``source`` yields, as the tracker should see it: ``recorded_fps`` (what the caller
    says the frames were recorded at, e.g. ``--fps``), else the source's own, else 30, each divided by the stride
    of a :class:`StridedSource` (whose own ``fps`` is divided already)."""
    stride = source.stride if isinstance(source, StridedSource) else 1
    if recorded_fps:
        return recorded_fps / stride
    return source.fps or 30.0 / stride


def as_bgr_image(image: object, frame_index: int) -> np.ndarray:
    """``image`` as a BGR uint8 image ``[H, W, 3]``: itself, or a grey ``[H, W]`` one converted.

    Raises ValueError naming ``frame_index`` and what came, for anything else (another dtype or shape, an
    empty array, not an array)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or not (
            image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)) or min(image.shape[:2]) < 1:
        what = (f"a {image.dtype} array of shape {tuple(image.shape)}" if isinstance(image, np.ndarray)
                else f"a {type(image).__name__}")
        raise ValueError(f"frame {frame_index}: expected a BGR uint8 image [H, W, 3] (or grey [H, W]), got {what}")
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image


class SourceOpenError(ValueError):
    """A stream or camera that could not be opened: the message names it and what was tried."""


def _redact(url: str) -> str:
    """``rtsp://user:secret@host/x`` -> ``rtsp://***@host/x``: credentials stay out of messages and names."""
    return re.sub(r"^([A-Za-z][A-Za-z0-9+.-]*://)[^/@]*@", r"\1***@", url)


def _stream_name(url: str) -> str:
    """A file-name-safe short name for a stream: the last path element's stem, else the host."""
    rest = _redact(url).split("://", 1)[-1].split("?", 1)[0].split("#", 1)[0]
    host, _, path = rest.partition("/")
    last = Path(path).stem if path.strip("/") else ""
    name = last or host.split("@")[-1]
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "stream"


# the waits between a lost live source's reopening attempts (then the last, again): a camera reboot takes 10-60 s
RECONNECT_DELAYS_S: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0, 5.0)


class LiveSource(FrameSource):
    """A network stream (``rtsp://``, ``http://``, ...) or a camera, read with ``cv2.VideoCapture`` as frames come.

    Opening reads the first frame, so a source that cannot deliver fails here, with :class:`SourceOpenError`,
    before anything else is set up. ``num_frames`` is ``None`` (a live source has no length); ``fps`` is
    ``CAP_PROP_FPS`` when the stream or camera gives one. Frames count from 1; the source is read once (a second
    iteration raises ValueError). Iteration ends when the stream ends or a read fails (a timeout included) --
    unless ``reconnect_s`` > 0: then a source that stops delivering (a network drop, a camera reboot) is opened
    again, after :data:`RECONNECT_DELAYS_S`, for up to ``reconnect_s`` seconds (``math.inf``: as long as it takes),
    and the frame numbers go on; ``on_reconnect`` is told each step (a line of text). An ``http://`` URL of a
    file would start over on a reconnect: reconnecting is for live sources.

    By default every frame is yielded in order: a source faster than its consumer is read ever later. With
    ``latest_only`` a reader thread takes frames as they arrive and iteration yields the newest one, skipping
    those that came while the consumer was busy (the indices then have gaps: they count every frame received).

    Attributes:
        kind: :attr:`SourceKind.STREAM` or :attr:`SourceKind.CAMERA`.
        location: the URL (credentials replaced by ``***``) or ``camera N``.
        latest_only: whether stale frames are skipped.
        skipped: frames received but skipped so far (``latest_only``).
        reconnects: the times the source was opened again after it stopped delivering.
    """

    live = True

    def __init__(self, source: str | int, open_timeout_s: float = 10.0, read_timeout_s: float = 10.0,
                 latest_only: bool = False, reconnect_s: float = 0.0,
                 on_reconnect: Callable[[str], None] | None = None) -> None:
        """Raises SourceOpenError naming the source and what was tried when it gives no frame; ValueError for a
        negative ``reconnect_s``."""
        if not reconnect_s >= 0:
            raise ValueError(f"reconnect_s: expected 0 (never) or more seconds, got {reconnect_s}")
        text = str(source).strip()
        self.latest_only = latest_only
        self.skipped = 0
        self.reconnects = 0
        self.reconnect_s = reconnect_s
        self.on_reconnect = on_reconnect
        self._text = text
        self._open_timeout_s = open_timeout_s
        self._read_timeout_s = read_timeout_s
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self.kind = SourceKind.CAMERA if isinstance(source, int) or text.isdigit() else SourceKind.STREAM
        self.fps = None
        self.num_frames = None
        self._iterated = False
        self._first: np.ndarray | None = None
        if self.kind is SourceKind.CAMERA:
            index = int(text)
            self.location = f"camera {index}"
            self.name = f"camera{index}"
            self.path = Path(f"/dev/video{index}")
            device = self.path if sys.platform.startswith("linux") else None
            tried = f"cv2.VideoCapture({index}) (OpenCV's camera backends"
            if device is not None:
                tried += f"; V4L2 device {device}: {'present' if device.exists() else 'no such device'}"
            tried += ")"
        else:
            self.location = _redact(text)
            self.name = _stream_name(text)
            self.path = Path(self.name)
            tried = (
                f"cv2.VideoCapture with OpenCV's FFmpeg backend ({open_timeout_s:g} s to open, "
                f"{read_timeout_s:g} s per frame)"
            )
            if not cv2.videoio_registry.hasBackend(cv2.CAP_FFMPEG):
                raise SourceOpenError(
                    f"could not open the stream {self.location}: this OpenCV build has no FFmpeg backend, which "
                    "stream URLs need"
                )
        capture, first, (what, said) = self._open()
        if capture is None or first is None:
            raise SourceOpenError(f"{what} {self.location}: tried {tried}" + (f"; OpenCV/FFmpeg said: {said}"
                                                                              if said else ""))
        self._capture: cv2.VideoCapture | None = capture
        self._first = first
        fps = float(capture.get(cv2.CAP_PROP_FPS))
        self.fps = fps if np.isfinite(fps) and 0 < fps <= 1000 else None

    def _open(self) -> tuple[cv2.VideoCapture | None, np.ndarray | None, tuple[str, str]]:
        """Open the source and read its first frame: ``(capture, first frame, ("", ""))``, or ``(None, None, (what
        went wrong, what OpenCV / FFmpeg said))``."""
        with native_stderr_captured() as messages:
            if self.kind is SourceKind.CAMERA:
                capture = cv2.VideoCapture(int(self._text))
            else:
                capture = cv2.VideoCapture(
                    self._text, cv2.CAP_FFMPEG,
                    [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(self._open_timeout_s * 1000),
                     cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(self._read_timeout_s * 1000)],
                )
            opened = capture.isOpened()
            ok, first = capture.read() if opened else (False, None)
        if opened and ok and first is not None:
            return capture, first, ("", "")
        capture.release()
        return None, None, ("could not open" if not opened else "opened but got no frame from",
                            backend_messages(messages))

    def _tell(self, message: str) -> None:
        if self.on_reconnect is not None:
            self.on_reconnect(f"{self.location}: {message}")

    def _reopened(self, index: int) -> np.ndarray | None:
        """After a failed read at frame ``index``: the first frame of the source opened again (``reconnect_s``),
        or None when it is not to be, or did not come back in time, or the source is being closed."""
        if self.reconnect_s <= 0 or self._stop.is_set():
            return None
        span = "for as long as it takes" if self.reconnect_s == float("inf") else f"for up to {self.reconnect_s:g} s"
        self._tell(f"no frame after frame {index}: reconnecting, {span}")
        if self._capture is not None:
            self._capture.release()
            self._capture = None
        start = time.monotonic()
        attempt = 0
        while not self._stop.wait(RECONNECT_DELAYS_S[min(attempt, len(RECONNECT_DELAYS_S) - 1)]):
            attempt += 1
            capture, first, (what, said) = self._open()
            if capture is not None and first is not None:
                if self._stop.is_set():  # closed meanwhile: not this reader's to keep
                    capture.release()
                    return None
                self._capture = capture
                self.reconnects += 1
                self._tell(f"reconnected after {time.monotonic() - start:.1f} s ({attempt} attempt"
                           f"{'s' if attempt != 1 else ''}); frames go on from {index + 1}")
                return first
            if time.monotonic() - start >= self.reconnect_s:
                self._tell(f"no frame for {time.monotonic() - start:.0f} s (the last attempt {what} it"
                           + (f"; OpenCV/FFmpeg said: {said}" if said else "") + "): the source has ended")
                return None
        return None

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        if self._capture is None:
            raise ValueError(f"expected an open source, {self.location} is already closed")
        if self._iterated:
            raise ValueError(f"expected a live source to be read once, {self.location} was read already")
        self._iterated = True
        if self.latest_only:
            yield from self._newest()
            return
        index = 0
        image = self._first
        self._first = None
        while image is not None:
            index += 1
            yield index, cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image
            if self._capture is None:
                return
            ok, image = self._capture.read()
            if not ok:
                image = self._reopened(index)

    def _newest(self) -> Iterator[tuple[int, np.ndarray]]:
        """``latest_only`` iteration: a reader thread keeps the newest ``(index, image)``; yield it when new."""
        assert self._capture is not None and self._first is not None
        ready = threading.Condition()
        slot: list[tuple[int, np.ndarray]] = [(1, self._first)]
        self._first = None
        ended = threading.Event()

        def read_frames() -> None:
            index = 1
            try:
                while not self._stop.is_set():
                    capture = self._capture
                    if capture is None:
                        return
                    ok, read = capture.read()
                    image = read if ok else self._reopened(index)
                    if image is None:
                        return
                    index += 1
                    with ready:
                        if slot:
                            self.skipped += 1
                            slot.clear()
                        slot.append((index, image))
                        ready.notify()
            finally:
                ended.set()
                with ready:
                    ready.notify()

        self._reader = threading.Thread(target=read_frames, name="gsdt-live-reader", daemon=True)
        self._reader.start()
        while True:
            with ready:
                while not slot and not ended.is_set():
                    ready.wait(0.5)
                if not slot:
                    return
                index, image = slot.pop()
            yield index, cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image

    def close(self) -> None:
        """Stop the reader thread (``latest_only``), then release the capture; harmless to call twice."""
        self._stop.set()
        if self._reader is not None:
            self._reader.join(timeout=self._read_timeout_s + 2.0)
            if self._reader.is_alive():  # still inside a read: releasing under it could crash; leave it to exit
                return
            self._reader = None
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def __repr__(self) -> str:
        return f"LiveSource(location={self.location!r}, name={self.name!r}, fps={self.fps!r})"


def open_source(source: Path | str | Sequence[str | Path], open_timeout_s: float = 10.0,
                read_timeout_s: float = 10.0, latest_only: bool = False,
                on_unreadable: OnUnreadable | None = None, reconnect_s: float = 0.0,
                on_reconnect: Callable[[str], None] | None = None) -> FrameSource:
    """Open a frame source of the kind :func:`source_kind` gives.

    * a folder with a ``seqinfo.ini``: :class:`MotSequenceSource`;
    * any other folder: :class:`ImageFolderSource`;
    * a glob pattern (``frames/*.jpg``) or a list or tuple of image files: :class:`ImageFilesSource`;
    * a file: :class:`VideoFileSource`;
    * a stream URL or a camera index (a ``str``): :class:`LiveSource` (the timeouts, ``latest_only``,
      ``reconnect_s`` and ``on_reconnect`` apply to it).

    ``on_unreadable``: a folder's or sequence's image file that cannot be decoded, or a video's frame lost to damaged
    data, is skipped after telling it (:data:`OnUnreadable`), instead of raising ValueError at its frame.

    Raises:
        FileNotFoundError: ``source`` is a path where nothing exists (or a MOT sequence misses its image folder or
            frames).
        SourceOpenError: a stream or camera that gives no frame (a ValueError).
        ValueError: the input exists but holds no readable frames, or a URL of another scheme.
    """
    kind = source_kind(source)
    if kind is SourceKind.IMAGE_FILES:
        if isinstance(source, list | tuple):
            return ImageFilesSource(source, on_unreadable=on_unreadable)
        matched = glob_images(str(source))
        if not matched:  # gone since source_kind looked
            raise FileNotFoundError(f"expected image files matching the pattern {source}, found none")
        return ImageFilesSource._listed(matched, None, None, on_unreadable)
    assert isinstance(source, str | Path)
    if kind.live:
        return LiveSource(str(source), open_timeout_s=open_timeout_s, read_timeout_s=read_timeout_s,
                          latest_only=latest_only, reconnect_s=reconnect_s, on_reconnect=on_reconnect)
    path = Path(source)
    if kind is SourceKind.MOT_SEQUENCE:
        return MotSequenceSource(path, on_unreadable=on_unreadable)
    if kind is SourceKind.IMAGE_FOLDER:
        return ImageFolderSource(path, on_unreadable=on_unreadable)
    return VideoFileSource(path, on_unreadable=on_unreadable)
