"""MOTChallenge text rows: tracking results and ground truth.

Every row starts ``frame,id,left,top,width,height``: frames and ids count from 1, the box is in pixels with
(left, top) its top-left corner. What follows depends on the file:

* results (what a tracker writes): ``score,-1,-1,-1`` (the last three are the MOT15 world coordinates, unused);
* MOT15 ground truth: ``conf,x,y,z`` (world coordinates, -1 when unknown), no class column, all pedestrians;
* MOT16/17/20 ground truth: ``conf,class,visibility``; ``conf=0`` marks a row the evaluation ignores, class 1 is
  a pedestrian (2 person on vehicle, 3 car, 4 bicycle, 5 motorbike, 6 non-motorised vehicle, 7 static person,
  8 distractor, 9 occluder, 10 occluder on the ground, 11 occluder full, 12 reflection, 13 crowd).

Fields may be separated by commas or by white space.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

from gsdt_core.io.result_file import ResultFile

MOT_PEDESTRIAN_CLASS = 1

_SPLIT = re.compile(r"[,\s]+")


class GroundTruthLayout(str, Enum):
    """Which columns follow the box in a ground-truth file."""

    MOT15 = "mot15"  # conf,x,y,z (10 columns): no class, all pedestrians
    MOT17 = "mot17"  # conf,class,visibility (9 columns; 8 without visibility)
    PLAIN = "plain"  # 6 or 7 columns (box, optionally conf): all pedestrians


@dataclass(frozen=True)
class MotTracks:
    """Tracking results, one entry per row, sorted as read.

    Attributes:
        frames: int64 ``[N]``, frame numbers from 1.
        ids: int64 ``[N]``, track ids.
        boxes: float64 ``[N, 4]``, ``left, top, width, height`` in pixels.
        scores: float64 ``[N]``, confidence (1.0 where a file has no score column).
    """

    frames: np.ndarray
    ids: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.frames.shape[0])


@dataclass(frozen=True)
class MotGroundTruth:
    """Ground-truth rows with the columns after the box made uniform across MOT15 and MOT17 files.

    Attributes:
        frames: int64 ``[N]``, frame numbers from 1.
        ids: int64 ``[N]``, object ids.
        boxes: float64 ``[N, 4]``, ``left, top, width, height`` in pixels.
        conf: float64 ``[N]``, the ``conf`` column: 0 marks a row to ignore (1.0 where the file has none).
        classes: int64 ``[N]``, MOTChallenge class ids; all 1 (pedestrian) for MOT15 and plain files.
        visibility: float64 ``[N]``, visible fraction in [0, 1]; 1.0 where the file has none.
        layout: the column layout the file was read with.
    """

    frames: np.ndarray
    ids: np.ndarray
    boxes: np.ndarray
    conf: np.ndarray
    classes: np.ndarray
    visibility: np.ndarray
    layout: GroundTruthLayout

    def __len__(self) -> int:
        return int(self.frames.shape[0])


def read_mot_rows(path: Path | str) -> np.ndarray:
    """Read a MOTChallenge text file as a float64 array ``[N, C]`` (``[0, 0]`` for a file with no rows).

    Blank lines are skipped; fields are separated by commas and/or white space.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a field is not a number, rows differ in length, or a row has fewer than 6 fields.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"expected a MOTChallenge text file at {path}, found none")
    rows: list[list[float]] = []
    width: int | None = None
    with path.open("r", encoding="utf-8") as handle:
        for line_number, line in enumerate(handle, start=1):
            text = line.strip().strip(",")
            if not text:
                continue
            fields = _SPLIT.split(text)
            try:
                values = [float(field) for field in fields]
            except ValueError:
                raise ValueError(
                    f"{path}:{line_number}: expected numbers 'frame,id,left,top,width,height,...', got {line.strip()!r}"
                ) from None
            if len(values) < 6:
                raise ValueError(
                    f"{path}:{line_number}: expected at least 6 fields 'frame,id,left,top,width,height', "
                    f"got {len(values)}: {line.strip()!r}"
                )
            if width is None:
                width = len(values)
            elif len(values) != width:
                raise ValueError(
                    f"{path}:{line_number}: expected {width} fields like the rows before, got {len(values)}"
                )
            rows.append(values)
    if not rows:
        return np.zeros((0, 0), dtype=np.float64)
    table = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(table[:, :6])):
        bad = int(np.flatnonzero(~np.all(np.isfinite(table[:, :6]), axis=1))[0])
        raise ValueError(f"{path}: expected finite frame, id and box values, row {bad + 1} has {table[bad, :6]}")
    return table


def _integer_column(table: np.ndarray, column: int, what: str, path: Path) -> np.ndarray:
    values = table[:, column]
    as_int = np.round(values).astype(np.int64)
    if not np.array_equal(as_int, values):
        bad = int(np.flatnonzero(as_int != values)[0])
        raise ValueError(f"{path}: expected whole numbers in the {what} column, row {bad + 1} has {values[bad]}")
    return as_int


def _frames_and_ids(table: np.ndarray, path: Path) -> tuple[np.ndarray, np.ndarray]:
    frames = _integer_column(table, 0, "frame", path)
    ids = _integer_column(table, 1, "id", path)
    if frames.size and frames.min() < 1:
        bad = int(np.argmin(frames))
        raise ValueError(f"{path}: expected frame numbers from 1, row {bad + 1} has frame {frames[bad]}")
    return frames, ids


def read_mot_results(path: Path | str) -> MotTracks:
    """Read tracking results ``frame,id,left,top,width,height[,score,...]`` (see :class:`MotTracks`).

    Raises:
        FileNotFoundError: no such file.
        ValueError: malformed rows (see :func:`read_mot_rows`), non-integer or non-positive frames, non-integer ids.
    """
    path = Path(path)
    table = read_mot_rows(path)
    if table.shape[0] == 0:
        return MotTracks(
            frames=np.zeros(0, dtype=np.int64),
            ids=np.zeros(0, dtype=np.int64),
            boxes=np.zeros((0, 4), dtype=np.float64),
            scores=np.zeros(0, dtype=np.float64),
        )
    frames, ids = _frames_and_ids(table, path)
    scores = table[:, 6].copy() if table.shape[1] > 6 else np.ones(table.shape[0], dtype=np.float64)
    return MotTracks(frames=frames, ids=ids, boxes=table[:, 2:6].copy(), scores=scores)


def detect_ground_truth_layout(num_columns: int) -> GroundTruthLayout:
    """The layout of a ground-truth file from its number of columns (10: MOT15, 8-9: MOT17, 6-7: plain).

    Raises:
        ValueError: any other number of columns.
    """
    if num_columns == 10:
        return GroundTruthLayout.MOT15
    if num_columns in (8, 9):
        return GroundTruthLayout.MOT17
    if num_columns in (6, 7):
        return GroundTruthLayout.PLAIN
    raise ValueError(
        "expected a ground-truth row of 6-7 (box[,conf]), 8-9 (MOT17 conf,class[,visibility]) or "
        f"10 (MOT15 conf,x,y,z) columns, got {num_columns}"
    )


class ResultLayout(str, Enum):
    """What the columns after ``frame,id,left,top,width,height,score`` of a result (prediction) file mean."""

    WORLD = "world"  # 10 columns ``score,x,y,z``: MOT15-style world coordinates (-1 when unknown), no class
    CLASS = "class"  # ``score,class,...``: TrackEval's reading of column 8 as the class id (1 or -1: pedestrian)
    GROUND_TRUTH = "mot17-gt"  # 8-9 columns ``conf,class[,visibility]``: a MOT16/17/20 ground-truth file
    PLAIN = "plain"  # 6-7 columns: box[,score]


def detect_result_layout(table: np.ndarray) -> ResultLayout:
    """The layout of a result file from its rows ``[N, C]`` (see :class:`ResultLayout`).

    * 6-7 columns: plain;
    * 8-9 columns: MOT16/17/20 ground truth (``conf,class[,visibility]``);
    * 10 columns: MOT15 world coordinates ``x,y,z`` when column 9 or 10 holds anything but -1 or column 8 holds a
      non-whole number (a MOT15 ground-truth file such as TUD-Stadtmitte's); otherwise column 8 is a class id,
      as TrackEval reads it (a tracker's ``score,-1,-1,-1`` or ``score,1,-1,-1``);
    * more than 10 columns: column 8 is a class id.
    """
    num_columns = table.shape[1] if table.ndim == 2 else 0
    if num_columns <= 7:
        return ResultLayout.PLAIN
    if num_columns <= 9:
        return ResultLayout.GROUND_TRUTH
    if num_columns == 10:
        col8 = table[:, 7]
        if np.any(table[:, 8:10] != -1) or np.any(col8 != np.round(col8)):
            return ResultLayout.WORLD
    return ResultLayout.CLASS


def read_mot_ground_truth(path: Path | str, layout: GroundTruthLayout | str | None = None) -> MotGroundTruth:
    """Read a MOTChallenge ground-truth file (see :class:`MotGroundTruth`).

    Args:
        path: the ``gt.txt`` file.
        layout: force a column layout; ``None`` detects it from the number of columns
            (see :func:`detect_ground_truth_layout`).

    Raises:
        FileNotFoundError: no such file.
        ValueError: malformed rows, a column count that does not fit the layout, or (MOT17) class ids that are
            not whole numbers.
    """
    path = Path(path)
    table = read_mot_rows(path)
    forced = GroundTruthLayout(layout) if layout is not None else None
    if table.shape[0] == 0:
        empty_f = np.zeros(0, dtype=np.float64)
        empty_i = np.zeros(0, dtype=np.int64)
        return MotGroundTruth(
            frames=empty_i,
            ids=empty_i.copy(),
            boxes=np.zeros((0, 4), dtype=np.float64),
            conf=empty_f,
            classes=empty_i.copy(),
            visibility=empty_f.copy(),
            layout=forced or GroundTruthLayout.PLAIN,
        )
    num_rows, num_columns = table.shape
    try:
        detected = detect_ground_truth_layout(num_columns)
    except ValueError as err:
        if forced is None:
            raise ValueError(f"{path}: {err}") from None
        detected = forced
    chosen = forced or detected
    if chosen is GroundTruthLayout.MOT17 and num_columns < 8:
        raise ValueError(f"{path}: expected at least 8 columns for MOT17 ground truth (conf,class), got {num_columns}")
    if chosen is GroundTruthLayout.MOT15 and num_columns < 7:
        raise ValueError(f"{path}: expected at least 7 columns for MOT15 ground truth (conf,...), got {num_columns}")
    frames, ids = _frames_and_ids(table, path)
    conf = table[:, 6].copy() if num_columns > 6 else np.ones(num_rows, dtype=np.float64)
    if chosen is GroundTruthLayout.MOT17:
        classes = _integer_column(table, 7, "class", path)
        visibility = table[:, 8].copy() if num_columns > 8 else np.ones(num_rows, dtype=np.float64)
    else:
        classes = np.full(num_rows, MOT_PEDESTRIAN_CLASS, dtype=np.int64)
        visibility = np.ones(num_rows, dtype=np.float64)
    return MotGroundTruth(
        frames=frames,
        ids=ids,
        boxes=table[:, 2:6].copy(),
        conf=conf,
        classes=classes,
        visibility=visibility,
        layout=chosen,
    )


def format_mot_row(frame: int, track_id: int, box_ltwh: np.ndarray | tuple[float, ...], score: float) -> str:
    """One result row ``frame,id,left,top,width,height,score,-1,-1,-1`` (box with 2 decimals, score with 4).

    Raises:
        ValueError: frame below 1, a box that is not 4 finite numbers or has negative width/height, or a
            non-finite score.
    """
    if int(frame) != frame or frame < 1:
        raise ValueError(f"expected a whole frame number from 1, got {frame!r}")
    if int(track_id) != track_id:
        raise ValueError(f"expected a whole track id, got {track_id!r}")
    box = np.asarray(box_ltwh, dtype=np.float64).reshape(-1)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise ValueError(f"expected a box of 4 finite numbers left,top,width,height, got {box_ltwh!r}")
    if box[2] < 0 or box[3] < 0:
        raise ValueError(f"expected a box with non-negative width and height, got {box.tolist()}")
    if not np.isfinite(score):
        raise ValueError(f"expected a finite score, got {score!r}")
    left, top, width, height = (float(v) for v in box)
    return f"{int(frame)},{int(track_id)},{left:.2f},{top:.2f},{width:.2f},{height:.2f},{float(score):.4f},-1,-1,-1"


class MotResultWriter(ResultFile):
    """Write tracking results frame by frame to a MOTChallenge result file (a context manager).

    Example::

        with MotResultWriter("out/TUD-Stadtmitte.txt") as writer:
            writer.write_frame(1, ids, boxes_ltwh, scores)
    """

    def __init__(self, path: Path | str) -> None:
        """Open (create or truncate) ``path``; its parent folders are created."""
        super().__init__(path)
        self.rows_written = 0

    def write_frame(self, frame: int, ids: np.ndarray, boxes_ltwh: np.ndarray, scores: np.ndarray) -> None:
        """Write the tracks of one frame.

        Args:
            frame: frame number from 1.
            ids: ``[K]`` integer track ids.
            boxes_ltwh: ``[K, 4]`` boxes ``left, top, width, height`` in pixels.
            scores: ``[K]`` confidences.

        Raises:
            ValueError: the writer is closed, the arrays disagree in length, or a row is invalid
                (see :func:`format_mot_row`).
        """
        if self._handle is None:
            raise ValueError(f"expected an open writer, {self.path} is already closed")
        ids_arr = np.asarray(ids).reshape(-1)
        boxes_arr = np.asarray(boxes_ltwh, dtype=np.float64)
        if boxes_arr.size == 0:
            boxes_arr = boxes_arr.reshape(0, 4)
        if boxes_arr.ndim != 2 or boxes_arr.shape[1] != 4:
            raise ValueError(f"expected boxes [K, 4] left,top,width,height, got shape {boxes_arr.shape}")
        scores_arr = np.asarray(scores, dtype=np.float64).reshape(-1)
        if not (ids_arr.shape[0] == boxes_arr.shape[0] == scores_arr.shape[0]):
            raise ValueError(
                f"expected ids [K], boxes [K,4] and scores [K] of one length, got {ids_arr.shape[0]}, "
                f"{boxes_arr.shape[0]} and {scores_arr.shape[0]}"
            )
        rows = zip(ids_arr.tolist(), boxes_arr, scores_arr.tolist(), strict=True)
        lines = [format_mot_row(frame, i, b, s) for i, b, s in rows]
        if lines:
            self._write("\n".join(lines) + "\n")
            self.rows_written += len(lines)


def write_mot_results(path: Path | str, tracks: MotTracks) -> Path:
    """Write ``tracks`` as a MOTChallenge result file, rows sorted by frame then id; return the path.

    Raises:
        ValueError: the arrays disagree in length or a row is invalid (see :func:`format_mot_row`).
    """
    n = len(tracks)
    if not (tracks.ids.shape[0] == n and tracks.boxes.shape == (n, 4) and tracks.scores.shape[0] == n):
        raise ValueError(
            f"expected frames, ids, boxes [N,4] and scores of one length N={n}, got ids {tracks.ids.shape}, "
            f"boxes {tracks.boxes.shape}, scores {tracks.scores.shape}"
        )
    order = np.lexsort((tracks.ids, tracks.frames))
    lines = [
        format_mot_row(int(tracks.frames[k]), int(tracks.ids[k]), tracks.boxes[k], float(tracks.scores[k]))
        for k in order
    ]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    return path
