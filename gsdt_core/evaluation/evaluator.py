"""Score MOTChallenge tracking results against ground truth with TrackEval (HOTA, CLEAR MOT, Identity).

The files are read and checked here (:mod:`gsdt_core.io.mot`), rewritten into a temporary folder in TrackEval's
own layout, and scored by TrackEval's ``MotChallenge2DBox`` dataset class and its ``HOTA``, ``CLEAR``, ``Identity``
and ``Count`` metrics, so loading, preprocessing and the metrics are exactly those of the MOTChallenge devkit:

* ground-truth rows with ``conf = 0`` are ignored (neither matched nor counted as misses);
* only pedestrian (class 1) ground truth is scored; a prediction matched (Hungarian, IoU >= 0.5) to a box of a
  distractor class (2 person on vehicle, 7 static person, 8 distractor, 12 reflection; for MOT20 sequences also
  6 non-motorised vehicle) is removed, neither a true nor a false positive;
* MOT15 ground truth (``conf,x,y,z``, no class column) counts every row as a pedestrian, which gives the same
  numbers as TrackEval's ``BENCHMARK='MOT15'`` mode (no class preprocessing).

TrackEval (PyPI ``trackeval==1.3.0``) must be installed without its dependencies, which would pull the GUI
``opencv-python`` beside ``opencv-python-headless``: ``pip install --no-deps trackeval==1.3.0``. It needs only
numpy and scipy for this.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from gsdt_core.evaluation.pairing import SequencePair, pair_sequences
from gsdt_core.evaluation.report import COMBINED, METRIC_NAMES, EvalReport
from gsdt_core.io.mot import (
    MOT_PEDESTRIAN_CLASS,
    GroundTruthLayout,
    MotGroundTruth,
    ResultLayout,
    detect_result_layout,
    read_mot_ground_truth,
    read_mot_rows,
)

TRACKEVAL_INSTALL = "pip install --no-deps trackeval==1.3.0"
_TRACKER_NAME = "pred"
_CLASS = "pedestrian"

_HOTA_FIELDS = ("HOTA", "DetA", "AssA", "DetRe", "DetPr", "AssRe", "AssPr", "LocA")
_CLEAR_PERCENT = {"MOTA": "MOTA", "MOTP": "MOTP", "MODA": "MODA", "CLR_Re": "Recall", "CLR_Pr": "Precision"}
_CLEAR_COUNTS = {"CLR_TP": "TP", "CLR_FP": "FP", "CLR_FN": "FN", "IDSW": "IDSW", "Frag": "Frag", "MT": "MT",
                 "PT": "PT", "ML": "ML"}
_IDENTITY_PERCENT = ("IDF1", "IDR", "IDP")
_IDENTITY_COUNTS = ("IDTP", "IDFP", "IDFN")
_COUNT_FIELDS = ("GT_Dets", "GT_IDs", "Dets", "IDs", "Frames")


# What ``import trackeval`` prints (on stdout) when pycocotools, needed only by its BURST datasets, is missing.
_KNOWN_IMPORT_NOTICE = re.compile(r"^Error importing BURST due to missing underlying dependency: .*$")


def drop_known_import_notice(text: str) -> str:
    """``text`` printed while importing TrackEval, less the one known BURST notice (any other line is kept)."""
    kept = [line for line in text.splitlines(keepends=True) if not _KNOWN_IMPORT_NOTICE.match(line.rstrip("\n"))]
    return "".join(kept)


def import_trackeval() -> ModuleType:
    """Import TrackEval without the notice it prints about BURST's optional pycocotools dependency.

    Only that one line is dropped: anything else the import prints is passed on to stdout, and errors raise.

    Raises:
        ImportError: TrackEval is not installed (the message gives the install command).
    """
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            import trackeval
    except ImportError as err:
        raise ImportError(
            f"expected the TrackEval package for evaluation, could not import it ({err}); install it with "
            f"'{TRACKEVAL_INSTALL}' (no-deps keeps the single headless OpenCV)"
        ) from err
    finally:
        rest = drop_known_import_notice(printed.getvalue())
        if rest:
            sys.stdout.write(rest)
    return trackeval


def _benchmark_for(name: str) -> str:
    """TrackEval's preprocessing rules for a sequence: MOT20 adds class 6 to the distractors."""
    return "MOT20" if name.upper().startswith("MOT20") else "MOT17"


def _num(value: float) -> str:
    """Shortest text that parses back to the same float (TrackEval reads with ``float()``)."""
    as_float = float(value)
    return str(int(as_float)) if as_float.is_integer() and abs(as_float) < 2**53 else repr(as_float)


def _write_gt(path: Path, gt: MotGroundTruth) -> None:
    """9-column MOT17 rows ``frame,id,left,top,width,height,conf,class,visibility``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8") as handle:
        for k in range(len(gt)):
            left, top, width, height = gt.boxes[k]
            handle.write(
                f"{int(gt.frames[k])},{int(gt.ids[k])},{_num(left)},{_num(top)},{_num(width)},{_num(height)},"
                f"{_num(gt.conf[k])},{int(gt.classes[k])},{_num(gt.visibility[k])}\n"
            )


def _prediction_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, ResultLayout]:
    """Result rows ``[N, C]`` -> (rows ``[M, C]`` to score, their class ids ``[M]`` as TrackEval reads them, layout).

    The class is -1 (pedestrian) unless column 8 is a class id (:func:`~gsdt_core.io.mot.detect_result_layout`):
    MOT15 world coordinates ``x,y,z`` in columns 8-10 are not classes. A file in the MOT16/17/20 ground-truth layout
    (``conf,class[,visibility]``) is scored on its ``conf != 0`` pedestrian rows, the boxes such ground truth asks a
    tracker to find.
    """
    layout = detect_result_layout(rows)
    if rows.shape[0] == 0 or layout in (ResultLayout.PLAIN, ResultLayout.WORLD):
        return rows, np.full(rows.shape[0], -1.0), layout
    if layout is ResultLayout.GROUND_TRUTH:
        keep = (rows[:, 6] != 0) & (rows[:, 7] == MOT_PEDESTRIAN_CLASS)
        return rows[keep], np.full(int(keep.sum()), -1.0), layout
    return rows, rows[:, 7].copy(), layout


def _write_pred(path: Path, rows: np.ndarray, classes: np.ndarray) -> None:
    """10-column result rows ``frame,id,left,top,width,height,score,class,-1,-1``.

    ``score`` is 1 where the file had no 7th column; ``classes`` ``[N]`` is what TrackEval checks is at most 1
    (pedestrian), -1 where the file has no class column (see :func:`_prediction_rows`).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8") as handle:
        for row, cls in zip(rows, classes, strict=True):
            score = row[6] if row.shape[0] > 6 else 1.0
            handle.write(
                f"{int(row[0])},{int(row[1])},{_num(row[2])},{_num(row[3])},{_num(row[4])},{_num(row[5])},"
                f"{_num(score)},{_num(cls)},-1,-1\n"
            )


def _check_frames(pair: SequencePair, gt: MotGroundTruth, pred_rows: np.ndarray) -> int:
    """The sequence length to score over; ValueError for frames outside ``1..seqLength`` or non-integer values."""
    if pred_rows.shape[0]:
        frames = pred_rows[:, 0]
        ids = pred_rows[:, 1]
        bad = np.flatnonzero((frames != np.round(frames)) | (frames < 1) | (ids != np.round(ids)) | (ids < 0))
        if bad.size:
            k = int(bad[0])
            raise ValueError(
                f"{pair.pred_file}: expected whole frame numbers from 1 and whole non-negative ids, row {k + 1} has "
                f"frame {frames[k]} id {ids[k]}"
            )
    if len(gt) and gt.ids.min() < 0:
        k = int(np.argmin(gt.ids))
        raise ValueError(f"{pair.gt_file}: expected non-negative ids, row {k + 1} has id {gt.ids[k]}")
    gt_max = int(gt.frames.max()) if len(gt) else 0
    pred_max = int(pred_rows[:, 0].max()) if pred_rows.shape[0] else 0
    if pair.seq_length is None:
        return max(gt_max, pred_max, 1)
    for file, largest in ((pair.gt_file, gt_max), (pair.pred_file, pred_max)):
        if largest > pair.seq_length:
            raise ValueError(
                f"{file}: expected frames 1..{pair.seq_length} (seqLength of sequence {pair.name}), "
                f"found frame {largest}"
            )
    return pair.seq_length


def _as_report_metrics(results: dict[str, dict[str, Any]]) -> dict[str, float | int]:
    """TrackEval's per-metric dicts (fractions, per-alpha arrays) -> flat ``{name: percent or count}``."""
    hota, clear, identity, count = results["HOTA"], results["CLEAR"], results["Identity"], results["Count"]
    out: dict[str, float | int] = {}
    for key in _HOTA_FIELDS:
        out[key] = 100.0 * float(np.mean(hota[key]))
    for key, name in _CLEAR_PERCENT.items():
        out[name] = 100.0 * float(clear[key])
    for key in _IDENTITY_PERCENT:
        out[key] = 100.0 * float(identity[key])
    for key, name in _CLEAR_COUNTS.items():
        out[name] = int(round(float(clear[key])))
    for key in _IDENTITY_COUNTS:
        out[key] = int(round(float(identity[key])))
    for key in _COUNT_FIELDS:
        out[key] = int(round(float(count[key])))
    return {name: out[name] for name in METRIC_NAMES}


def evaluate(gt: Path | str, pred: Path | str) -> EvalReport:
    """Score MOTChallenge results against ground truth (see the module docstring for the rules).

    Args:
        gt: a ground-truth file, a MOT sequence folder, a folder of MOT sequences (``<seq>/gt/gt.txt`` with
            ``seqinfo.ini``), or a folder of ``<seq>.txt`` ground-truth files.
        pred: a result file (``frame,id,left,top,width,height,score,...``) or a folder of ``<seq>.txt`` files
            matched to the ground truth by sequence name.

    Returns:
        Per-sequence and combined metrics; rates in percent (0-100), counts as integers.

    Raises:
        FileNotFoundError: missing inputs (see :func:`~gsdt_core.evaluation.pairing.pair_sequences`).
        ValueError: malformed files, frames beyond ``seqLength``, duplicate ids within a frame, or predictions of
            a non-pedestrian class.
        ImportError: TrackEval is not installed.
    """
    pairs = pair_sequences(gt, pred)
    trackeval = import_trackeval()
    notes: list[str] = []
    if Path(pred).is_dir():
        used = {p.pred_file.name for p in pairs}
        extra = sorted(f.name for f in Path(pred).iterdir() if f.suffix == ".txt" and f.name not in used)
        if extra:
            notes.append(f"ignored prediction files without ground truth: {', '.join(extra)}")

    metrics = [
        trackeval.metrics.HOTA(),
        trackeval.metrics.CLEAR({"THRESHOLD": 0.5, "PRINT_CONFIG": False}),
        trackeval.metrics.Identity({"THRESHOLD": 0.5, "PRINT_CONFIG": False}),
        trackeval.metrics.Count(),
    ]
    raw_results: dict[str, dict[str, dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory(prefix="gsdt-eval-") as tmp:
        root = Path(tmp)
        groups: dict[str, dict[str, int]] = {}
        for pair in pairs:
            gt_data = read_mot_ground_truth(pair.gt_file)
            pred_rows, pred_classes, pred_layout = _prediction_rows(read_mot_rows(pair.pred_file))
            seq_length = _check_frames(pair, gt_data, pred_rows)
            benchmark = _benchmark_for(pair.name)
            _write_gt(root / benchmark / "gt" / pair.name / "gt" / "gt.txt", gt_data)
            _write_pred(
                root / benchmark / "trackers" / _TRACKER_NAME / "data" / f"{pair.name}.txt", pred_rows, pred_classes
            )
            groups.setdefault(benchmark, {})[pair.name] = seq_length
            if gt_data.layout is not GroundTruthLayout.MOT17:
                notes.append(f"{pair.name}: {gt_data.layout.value} ground truth, every row counted as a pedestrian")
            if pred_layout is ResultLayout.WORLD:
                notes.append(f"{pair.name}: predictions' columns 8-10 read as MOT15 world coordinates x,y,z, no class")
            elif pred_layout is ResultLayout.GROUND_TRUTH:
                notes.append(
                    f"{pair.name}: predictions in the MOT17 ground-truth layout (conf,class,visibility): "
                    f"scored their {pred_rows.shape[0]} conf != 0 pedestrian rows"
                )

        for benchmark, seq_info in groups.items():
            dataset = trackeval.datasets.MotChallenge2DBox(
                {
                    "GT_FOLDER": str(root / benchmark / "gt"),
                    "TRACKERS_FOLDER": str(root / benchmark / "trackers"),
                    "OUTPUT_FOLDER": str(root / benchmark / "out"),
                    "TRACKERS_TO_EVAL": [_TRACKER_NAME],
                    "CLASSES_TO_EVAL": [_CLASS],
                    "BENCHMARK": benchmark,
                    "SKIP_SPLIT_FOL": True,
                    "SEQ_INFO": dict(seq_info),
                    "DO_PREPROC": True,
                    "PRINT_CONFIG": False,
                }
            )
            for name in seq_info:
                pair = next(p for p in pairs if p.name == name)
                try:
                    raw = dataset.get_raw_seq_data(_TRACKER_NAME, name)
                    data = dataset.get_preprocessed_seq_data(raw, _CLASS)
                except trackeval.utils.TrackEvalException as err:
                    raise ValueError(
                        f"sequence {name} ({pair.gt_file} vs {pair.pred_file}): TrackEval rejected the data: {err}"
                    ) from None
                raw_results[name] = {metric.get_name(): metric.eval_sequence(data) for metric in metrics}

    names = sorted(raw_results)
    combined_raw = {
        metric.get_name(): metric.combine_sequences({n: raw_results[n][metric.get_name()] for n in names})
        for metric in metrics
    }
    combined_raw["Count"]["Frames"] = sum(int(raw_results[n]["Count"]["Frames"]) for n in names)
    sequences = {n: _as_report_metrics(raw_results[n]) for n in names}
    if COMBINED in sequences:
        raise ValueError(f"expected no sequence named {COMBINED} (reserved for the combined row)")
    return EvalReport(
        sequences=sequences,
        combined=_as_report_metrics(combined_raw),
        gt=str(gt),
        pred=str(pred),
        notes=notes,
    )
