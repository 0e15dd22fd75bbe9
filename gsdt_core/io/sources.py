"""Frame sources: a video file, a folder of images, or a MOTChallenge sequence folder.

Every source is iterable over ``(frame_index, image)`` with ``frame_index`` counting from 1 and ``image`` a BGR
uint8 array ``[H, W, 3]``, and is a context manager that releases what it holds::

    with open_source("/data/TUD-Stadtmitte") as source:
        for frame_index, image in source:
            ...
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from gsdt_core.io.seqinfo import SEQINFO_FILENAME, SequenceInfo, read_seqinfo

IMAGE_EXTENSIONS: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".bmp")

_DIGITS = re.compile(r"(\d+)")


def _natural_key(path: Path) -> tuple[tuple[int, int | str], ...]:
    """Sort key that orders ``frame2`` before ``frame10`` (zero-padded names sort as plain text would)."""
    return tuple((0, int(part)) if part.isdigit() else (1, part.lower()) for part in _DIGITS.split(path.name) if part)


def _read_image(path: Path) -> np.ndarray:
    """Decode one image file as BGR uint8 ``[H, W, 3]``; ValueError naming the file when it cannot be decoded."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"expected a decodable image (jpg/png/bmp) at {path}, OpenCV could not read it")
    return image


class FrameSource(ABC):
    """A finite stream of frames ``(frame_index_from_1, BGR uint8 image [H, W, 3])``.

    Attributes:
        name: a short name for the stream (the sequence, folder or file stem).
        fps: frames per second when known, else ``None``.
        num_frames: number of frames when known, else ``None``.
        path: where the frames come from.
    """

    name: str
    fps: float | None
    num_frames: int | None
    path: Path

    @abstractmethod
    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(frame_index, image)`` from the first frame; ``frame_index`` counts from 1."""

    def close(self) -> None:  # noqa: B027 - an optional hook: sources that hold nothing inherit the no-op
        """Release held resources (a video capture); harmless to call twice."""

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


class ImageFolderSource(FrameSource):
    """Every ``.jpg/.jpeg/.png/.bmp`` image in a folder (not recursive), in natural name order, frames from 1."""

    def __init__(self, folder: Path | str, fps: float | None = None) -> None:
        """Raises FileNotFoundError for a missing folder, ValueError for a folder without images."""
        self.path = Path(folder)
        if not self.path.is_dir():
            raise FileNotFoundError(f"expected a folder of images at {self.path}, found none")
        self.files: list[Path] = sorted(
            (p for p in self.path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
            key=_natural_key,
        )
        if not self.files:
            raise ValueError(
                f"expected image files with extensions {', '.join(IMAGE_EXTENSIONS)} in {self.path}, found none"
            )
        self.name = self.path.name
        self.fps = fps
        self.num_frames = len(self.files)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for index, file in enumerate(self.files, start=1):
            yield index, _read_image(file)


class MotSequenceSource(FrameSource):
    """A MOTChallenge sequence folder: ``seqinfo.ini`` plus ``<imDir>/000001<imExt> ...``.

    Frames ``1..seqLength`` are read from ``<imDir>/{index:06d}<imExt>``; when the file gives no ``seqLength``,
    every image in ``imDir`` is used in name order.

    Attributes:
        info: the parsed ``seqinfo.ini``.
    """

    def __init__(self, folder: Path | str) -> None:
        """Raises FileNotFoundError (no folder, no seqinfo.ini, no image folder, missing frames) or ValueError
        (malformed seqinfo.ini, no images)."""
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
        expected = (self.info.im_height, self.info.im_width)
        for index, file in enumerate(self.files, start=1):
            image = _read_image(file)
            if None not in expected and image.shape[:2] != expected:
                raise ValueError(
                    f"expected {self.info.im_width}x{self.info.im_height} images (imWidth x imHeight in "
                    f"{SEQINFO_FILENAME}), {file} is {image.shape[1]}x{image.shape[0]}"
                )
            yield index, image


class VideoFileSource(FrameSource):
    """A video file decoded with ``cv2.VideoCapture``; frames from 1.

    ``fps`` is ``CAP_PROP_FPS`` and ``num_frames`` is ``CAP_PROP_FRAME_COUNT`` (container metadata, which can be
    approximate); each is ``None`` when the container does not say. Each iteration starts again from the first
    frame.
    """

    def __init__(self, file: Path | str) -> None:
        """Raises FileNotFoundError for a missing file, ValueError when OpenCV cannot open or decode it."""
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

    def _open(self) -> cv2.VideoCapture:
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            capture.release()
            raise ValueError(f"expected a video file OpenCV can open (e.g. mp4, avi), could not open {self.path}")
        return capture

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        if self._capture is None:
            raise ValueError(f"expected an open source, {self.path} is already closed")
        self._capture.release()  # rewind by reopening: seeking is unreliable for some codecs
        self._capture = self._open()
        index = 0
        while self._capture is not None:
            ok, image = self._capture.read()
            if not ok:
                return
            index += 1
            if image.ndim == 2:
                image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            yield index, image

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


def open_source(path: Path | str) -> FrameSource:
    """Open a frame source, choosing its kind from what ``path`` is.

    * a folder with a ``seqinfo.ini``: :class:`MotSequenceSource`;
    * any other folder: :class:`ImageFolderSource`;
    * a file: :class:`VideoFileSource`.

    Raises:
        FileNotFoundError: ``path`` does not exist (or a MOT sequence misses its image folder or frames).
        ValueError: the input exists but holds no readable frames.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"expected a video file, an image folder or a MOTChallenge sequence folder at {path}, found nothing"
        )
    if path.is_dir():
        if (path / SEQINFO_FILENAME).is_file():
            return MotSequenceSource(path)
        return ImageFolderSource(path)
    return VideoFileSource(path)
