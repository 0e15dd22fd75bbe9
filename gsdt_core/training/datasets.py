"""Training datasets: annotated video frames grouped into sequences, from MOTChallenge folders or JDE label lists.

Every dataset here exposes the same small surface (``TrackingSource``): ``name``, ``sequences`` (a list of
``SequenceRecord``, each an ordered tuple of ``FrameRecord``) and ``num_identities`` (identity indices inside the
dataset run over ``0 .. num_identities - 1``; -1 means an unknown identity). ``ConcatTrackingDataset`` joins several
of them, shifting each one's identity indices by the sum of the ones before, so identities never collide.

Box format everywhere: ``[N, 4] float32`` rows ``x1, y1, x2, y2`` in image pixels (for the JDE format the records
keep the file's normalised values, ``normalised=True``, and ``load_frame`` turns them into pixels once it knows the
image size). MOT boxes are taken as written: ``x1 = left, y1 = top, x2 = left + width, y2 = top + height``.

Images are decoded with OpenCV and stay BGR ``uint8 [H, W, 3]`` until the augmentation makes network tensors.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from gsdt_core.io.mot import MOT_PEDESTRIAN_CLASS, GroundTruthLayout, read_mot_ground_truth
from gsdt_core.io.seqinfo import read_seqinfo
from gsdt_core.training.image_cache import ImageCache

_EMPTY_BOXES = np.zeros((0, 4), dtype=np.float32)
_EMPTY_IDS = np.zeros((0,), dtype=np.int64)


def _empty_boxes() -> np.ndarray:
    return _EMPTY_BOXES.copy()


@dataclass(frozen=True)
class FrameRange:
    """Inclusive range of 1-based frame numbers, ``first <= frame <= last``."""

    first: int
    last: int

    def __post_init__(self) -> None:
        if self.first < 1 or self.last < self.first:
            raise ValueError(f"FrameRange expects 1 <= first <= last, got first={self.first}, last={self.last}")

    def __contains__(self, frame: object) -> bool:
        return isinstance(frame, (int, np.integer)) and self.first <= int(frame) <= self.last


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """One annotated image, not yet decoded.

    Attributes:
        image_path: the image file.
        frame: 1-based frame number in its sequence (for JDE lists: position in its folder).
        boxes: ``[N, 4] float32`` x1, y1, x2, y2 of the people to detect (pixels; normalised [0, 1] when
            ``normalised``).
        ids: ``[N] int64`` identity index inside the dataset, -1 = unknown identity.
        ignore: ``[M, 4] float32`` regions with no loss at all (crowds, occluded or non-pedestrian rows), same
            format as ``boxes``.
        image_size: ``(width, height)`` when known without decoding (MOT seqinfo.ini), else None.
        normalised: boxes and ignore regions are fractions of the image width/height.
    """

    image_path: Path
    frame: int
    boxes: np.ndarray = field(default_factory=_empty_boxes)
    ids: np.ndarray = field(default_factory=lambda: _EMPTY_IDS.copy())
    ignore: np.ndarray = field(default_factory=_empty_boxes)
    image_size: tuple[int, int] | None = None
    normalised: bool = False

    def __post_init__(self) -> None:
        if self.boxes.ndim != 2 or self.boxes.shape[1] != 4:
            raise ValueError(f"FrameRecord.boxes must be [N, 4], got {self.boxes.shape} for {self.image_path}")
        if self.ids.shape != (self.boxes.shape[0],):
            raise ValueError(
                f"FrameRecord.ids must be [{self.boxes.shape[0]}] (one per box), got {self.ids.shape} "
                f"for {self.image_path}"
            )
        if self.ignore.ndim != 2 or self.ignore.shape[1] != 4:
            raise ValueError(f"FrameRecord.ignore must be [M, 4], got {self.ignore.shape} for {self.image_path}")


@dataclass(frozen=True)
class SequenceRecord:
    """Frames of one video (or one still image: a sequence of length 1), ordered by frame number."""

    name: str
    frames: tuple[FrameRecord, ...]
    frame_rate: float | None = None

    def __len__(self) -> int:
        return len(self.frames)


@dataclass(frozen=True, eq=False)
class LoadedFrame:
    """A decoded frame, boxes in pixels of ``image``.

    Attributes:
        image: ``[H, W, 3] uint8`` BGR.
        boxes: ``[N, 4] float32`` x1, y1, x2, y2 pixels.
        ids: ``[N] int64`` identity index (dataset offset applied by the caller), -1 = unknown.
        ignore: ``[M, 4] float32`` x1, y1, x2, y2 pixels.
    """

    image: np.ndarray
    boxes: np.ndarray
    ids: np.ndarray
    ignore: np.ndarray


class TrackingSource(Protocol):
    """What the pair sampler needs from a dataset."""

    name: str
    sequences: list[SequenceRecord]
    num_identities: int


_REDUCED_FLAGS = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                  8: cv2.IMREAD_REDUCED_COLOR_8}


def load_frame(
    record: FrameRecord, id_offset: int = 0, reduction: int = 1, cache: ImageCache | None = None
) -> LoadedFrame:
    """Decode ``record``'s image and return it with its boxes in pixels of the decoded image.

    Args:
        record: the frame.
        id_offset: added to every known identity (``ids >= 0``); unknown identities stay -1.
        reduction: 1, 2, 4 or 8: decode at 1/reduction size (OpenCV's fast reduced JPEG decoding); the boxes are
            scaled to the decoded image.
        cache: decoded images to reuse (the returned image is then read-only).

    Raises:
        ValueError: ``reduction`` not in {1, 2, 4, 8}, or the image cannot be decoded.
    """
    if reduction not in _REDUCED_FLAGS:
        raise ValueError(f"reduction must be one of {sorted(_REDUCED_FLAGS)}, got {reduction}")
    image = cache.get(record.image_path, reduction) if cache is not None else None
    if image is None:
        image = cv2.imread(str(record.image_path), _REDUCED_FLAGS[reduction])
        if image is None:
            raise ValueError(f"could not decode an image from {record.image_path}")
        if cache is not None:
            cache.put(record.image_path, reduction, image)
    h, w = image.shape[:2]
    if record.normalised:
        scale = np.array([w, h, w, h], dtype=np.float32)
    else:
        full_w, full_h = record.image_size if record.image_size is not None else (w * reduction, h * reduction)
        scale = np.array([w / full_w, h / full_h, w / full_w, h / full_h], dtype=np.float32)
    ids = record.ids.copy()
    ids[ids >= 0] += id_offset
    return LoadedFrame(
        image=image,
        boxes=(record.boxes * scale).astype(np.float32),
        ids=ids,
        ignore=(record.ignore * scale).astype(np.float32),
    )


# ----------------------------------------------------------------------------------------------- MOTChallenge


def find_mot_sequences(root: Path) -> list[Path]:
    """Every folder under ``root`` (itself included) holding ``seqinfo.ini`` and ``gt/gt.txt``, sorted."""
    root = Path(root)
    found = sorted({p.parent for p in root.rglob("seqinfo.ini") if (p.parent / "gt" / "gt.txt").is_file()})
    if not found:
        raise FileNotFoundError(f"expected MOT sequence folders (seqinfo.ini + gt/gt.txt) under {root}, found none")
    return found


class MOTDataset:
    """MOTChallenge sequence folders (``seqinfo.ini``, ``img1/``, ``gt/gt.txt``).

    People to detect: in MOT16/17/20 ground truth (9 columns ``...,conf,class,visibility``) the rows with class 1
    (pedestrian), conf 1 and visibility >= ``min_visibility``; every other row of a class in ``ignore_classes``,
    or with conf 0, or a pedestrian below ``min_visibility``, becomes an ignore region. In MOT15 ground truth
    (10 columns ``...,conf,x,y,z``, no class) every row is a person.

    Identities are renumbered ``0 .. num_identities - 1`` over all sequences (only the people kept count).

    Args:
        sequence_dirs: sequence folders (see ``find_mot_sequences``).
        min_visibility: MOT17 pedestrians less visible than this are ignore regions (setting; 0.3 by default).
        ignore_classes: MOT17 classes whose rows are ignore regions; None = every class but pedestrian. Rows of
            other classes are plain background.
        keep: only frames in this range (e.g. ``FrameRange(1, 140)`` to train on TUD-Stadtmitte's first 140).
        exclude: frames in any of these ranges are left out (e.g. ``[FrameRange(141, 179)]``).
        name: a label for logs.
    """

    def __init__(
        self,
        sequence_dirs: Iterable[Path],
        min_visibility: float = 0.3,
        ignore_classes: Collection[int] | None = None,
        keep: FrameRange | None = None,
        exclude: Sequence[FrameRange] = (),
        name: str = "mot",
    ) -> None:
        if not 0.0 <= min_visibility <= 1.0:
            raise ValueError(f"min_visibility must be in [0, 1], got {min_visibility}")
        self.name = name
        self.min_visibility = float(min_visibility)
        self.ignore_classes = None if ignore_classes is None else frozenset(int(c) for c in ignore_classes)
        self.keep = keep
        self.exclude = tuple(exclude)
        self.sequences: list[SequenceRecord] = []
        self._identity_of: dict[tuple[str, int], int] = {}
        for seq_dir in sequence_dirs:
            self.sequences.append(self._load_sequence(Path(seq_dir)))
        if not self.sequences:
            raise ValueError(f"MOTDataset {name!r}: expected at least one sequence folder, got none")
        self.num_identities = len(self._identity_of)

    def _frame_wanted(self, frame: int) -> bool:
        if self.keep is not None and frame not in self.keep:
            return False
        return not any(frame in r for r in self.exclude)

    def _is_ignored_class(self, cls: int) -> bool:
        return cls != MOT_PEDESTRIAN_CLASS if self.ignore_classes is None else cls in self.ignore_classes

    def _load_sequence(self, seq_dir: Path) -> SequenceRecord:
        info = read_seqinfo(seq_dir)
        im_dir = seq_dir / info.im_dir
        if info.seq_length is not None:
            length = info.seq_length
        else:
            length = len(list(im_dir.glob(f"*{info.im_ext}")))
        size = (info.im_width, info.im_height) if info.im_width and info.im_height else None
        gt = read_mot_ground_truth(seq_dir / "gt" / "gt.txt")
        mot17 = gt.layout is GroundTruthLayout.MOT17
        per_frame_boxes: dict[int, list[np.ndarray]] = {}
        per_frame_ids: dict[int, list[int]] = {}
        per_frame_ignore: dict[int, list[np.ndarray]] = {}
        for k in range(len(gt)):
            frame = int(gt.frames[k])
            if frame > length or not self._frame_wanted(frame):
                continue
            left, top, w, h = gt.boxes[k]
            if w <= 0 or h <= 0:
                continue
            box = np.array([left, top, left + w, top + h], dtype=np.float32)
            if mot17:
                cls = int(gt.classes[k])
                visible = gt.visibility[k] >= self.min_visibility
                person = cls == MOT_PEDESTRIAN_CLASS and gt.conf[k] > 0 and visible
                hidden_pedestrian = cls == MOT_PEDESTRIAN_CLASS and not person
                ignored = not person and (hidden_pedestrian or self._is_ignored_class(cls))
            else:  # MOT15 and plain files: every row is a person
                person, ignored = True, False
            if person:
                ident = self._identity_of.setdefault((info.name, int(gt.ids[k])), len(self._identity_of))
                per_frame_boxes.setdefault(frame, []).append(box)
                per_frame_ids.setdefault(frame, []).append(ident)
            elif ignored:
                per_frame_ignore.setdefault(frame, []).append(box)
        frames: list[FrameRecord] = []
        for frame in range(1, length + 1):
            if not self._frame_wanted(frame):
                continue
            path = im_dir / f"{frame:06d}{info.im_ext}"
            if not path.is_file():
                raise FileNotFoundError(f"{seq_dir}: expected {length} frames, so {path}, found no such file")
            boxes = per_frame_boxes.get(frame)
            ignore = per_frame_ignore.get(frame)
            frames.append(
                FrameRecord(
                    image_path=path,
                    frame=frame,
                    boxes=np.stack(boxes) if boxes else _empty_boxes(),
                    ids=np.array(per_frame_ids.get(frame, []), dtype=np.int64),
                    ignore=np.stack(ignore) if ignore else _empty_boxes(),
                    image_size=size,
                )
            )
        return SequenceRecord(name=info.name, frames=tuple(frames), frame_rate=info.frame_rate)


# ------------------------------------------------------------------------------------------ JDE / FairMOT lists


def jde_label_path(image_path: Path) -> Path:
    """The JDE label file of an image: ``.../images/...`` -> ``.../labels_with_ids/...``, extension ``.txt``.

    Raises:
        ValueError: the path has no ``images`` folder in it.
    """
    parts = list(image_path.parts)
    if "images" not in parts:
        raise ValueError(f"JDE image paths must contain an 'images' folder, got {image_path}")
    idx = len(parts) - 1 - parts[::-1].index("images")
    parts[idx] = "labels_with_ids"
    return Path(*parts).with_suffix(".txt")


class JDEDataset:
    """The JDE/FairMOT label-list format.

    The list file holds one image path a line (relative to ``root``); each image's label file
    (``jde_label_path``) holds rows ``class id xc yc w h`` with the box normalised by the image size, id -1 for an
    unknown identity. A missing label file means an image with no people. Rows of classes other than
    ``person_class`` are ignored regions.

    Sequences: with ``sequential=True`` (video datasets: MOT, Caltech, CityPersons sequences...) images in the same
    folder form one sequence, ordered by file name; with ``sequential=False`` (still-image datasets such as
    CrowdHuman, ETHZ) every image is a sequence of its own (the pair sampler then pairs it with itself).

    Identities are renumbered ``0 .. num_identities - 1`` in order of first appearance (the file's ids are already
    unique inside one JDE dataset).
    """

    def __init__(
        self,
        list_file: Path,
        root: Path | None = None,
        sequential: bool = True,
        person_class: int = 0,
        name: str | None = None,
    ) -> None:
        list_file = Path(list_file)
        if not list_file.is_file():
            raise FileNotFoundError(f"expected a JDE image list file at {list_file}, found none")
        self.root = Path(root) if root is not None else list_file.parent
        self.name = name or list_file.stem
        self.sequential = sequential
        self.person_class = person_class
        self._identity_of: dict[int, int] = {}
        lines = [ln.strip() for ln in list_file.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        if not lines:
            raise ValueError(f"{list_file}: expected image paths, one a line, found none")
        groups: dict[Path, list[Path]] = {}
        for ln in lines:
            path = Path(ln) if Path(ln).is_absolute() else self.root / ln
            groups.setdefault(path.parent if sequential else path, []).append(path)
        self.sequences: list[SequenceRecord] = []
        for key in sorted(groups):
            paths = sorted(groups[key])
            frames = tuple(self._load_frame_record(p, i + 1) for i, p in enumerate(paths))
            label = key.relative_to(self.root) if key.is_relative_to(self.root) else key
            self.sequences.append(SequenceRecord(name=str(label), frames=frames))
        self.num_identities = len(self._identity_of)

    def _load_frame_record(self, image_path: Path, frame: int) -> FrameRecord:
        label_path = jde_label_path(image_path)
        boxes: list[list[float]] = []
        ids: list[int] = []
        ignore: list[list[float]] = []
        if label_path.is_file():
            for n, line in enumerate(label_path.read_text().splitlines(), start=1):
                if not line.strip():
                    continue
                fields_ = line.split()
                if len(fields_) != 6:
                    raise ValueError(
                        f"{label_path}:{n}: expected 6 values 'class id xc yc w h', got {len(fields_)}: {line!r}"
                    )
                cls, raw_id = int(float(fields_[0])), int(float(fields_[1]))
                xc, yc, w, h = (float(v) for v in fields_[2:])
                if w <= 0 or h <= 0:
                    continue
                box = [xc - w / 2, yc - h / 2, xc + w / 2, yc + h / 2]
                if cls != self.person_class:
                    ignore.append(box)
                    continue
                boxes.append(box)
                ids.append(-1 if raw_id < 0 else self._identity_of.setdefault(raw_id, len(self._identity_of)))
        return FrameRecord(
            image_path=image_path,
            frame=frame,
            boxes=np.array(boxes, dtype=np.float32).reshape(-1, 4),
            ids=np.array(ids, dtype=np.int64),
            ignore=np.array(ignore, dtype=np.float32).reshape(-1, 4),
            normalised=True,
        )


# ---------------------------------------------------------------------------------------------- several at once


@dataclass(frozen=True)
class SourceSequence:
    """A sequence of a ``ConcatTrackingDataset`` with the identity offset of the dataset it came from."""

    source: str
    sequence: SequenceRecord
    id_offset: int


class ConcatTrackingDataset:
    """Several datasets as one, with identity offsets so identities never collide.

    Dataset ``k``'s identity ``i`` becomes ``id_offsets[k] + i``, ``id_offsets[k] = sum(num_identities[:k])``;
    ``num_identities`` is the total (the size of the identity classifier).
    """

    def __init__(self, sources: Sequence[TrackingSource]) -> None:
        if not sources:
            raise ValueError("ConcatTrackingDataset expects at least one dataset, got none")
        self.sources = list(sources)
        self.id_offsets: list[int] = []
        self.sequences: list[SourceSequence] = []
        offset = 0
        for src in self.sources:
            self.id_offsets.append(offset)
            self.sequences.extend(SourceSequence(src.name, seq, offset) for seq in src.sequences if len(seq) > 0)
            offset += int(src.num_identities)
        self.num_identities = offset
        self.name = "+".join(src.name for src in self.sources)

    @property
    def num_frames(self) -> int:
        return sum(len(s.sequence) for s in self.sequences)
