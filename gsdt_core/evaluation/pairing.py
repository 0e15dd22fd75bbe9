"""Pairing ground-truth and prediction files by sequence name.

Ground truth (``gt``) may be:

* a file (``<seq>/gt/gt.txt`` is named after ``<seq>`` and uses ``<seq>/seqinfo.ini``; any other file after its stem);
* a MOTChallenge sequence folder (holding ``gt/gt.txt``);
* a folder of sequence folders (``<seq>/gt/gt.txt``, ``<seq>/seqinfo.ini``);
* a folder of ``<seq>.txt`` files.

Predictions (``pred``) may be a file or a folder of ``<seq>.txt`` result files, matched by sequence name.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from gsdt_core.io.seqinfo import SEQINFO_FILENAME, read_seqinfo

GT_RELATIVE_PATH = Path("gt") / "gt.txt"


@dataclass(frozen=True)
class SequencePair:
    """One sequence to score.

    Attributes:
        name: sequence name.
        gt_file: its ground-truth file.
        pred_file: its prediction (tracking result) file.
        seq_length: number of frames from ``seqinfo.ini``, or ``None`` when there is none (then the largest frame
            number in either file is used).
    """

    name: str
    gt_file: Path
    pred_file: Path
    seq_length: int | None


def _gt_file_sequence(gt_file: Path) -> tuple[str, int | None]:
    """Name and seqLength of a single ground-truth file."""
    if gt_file.name == GT_RELATIVE_PATH.name and gt_file.parent.name == GT_RELATIVE_PATH.parent.name:
        sequence_dir = gt_file.parent.parent
        if (sequence_dir / SEQINFO_FILENAME).is_file():
            info = read_seqinfo(sequence_dir / SEQINFO_FILENAME)
            return sequence_dir.name, info.seq_length
        return sequence_dir.name, None
    return gt_file.stem, None


def _sequence_dir(folder: Path) -> tuple[str, Path, int | None]:
    seq_length = None
    if (folder / SEQINFO_FILENAME).is_file():
        seq_length = read_seqinfo(folder / SEQINFO_FILENAME).seq_length
    return folder.name, folder / GT_RELATIVE_PATH, seq_length


def list_gt_sequences(gt: Path | str) -> list[tuple[str, Path, int | None]]:
    """The ground-truth sequences under ``gt`` as ``(name, gt_file, seq_length or None)``, sorted by name.

    Raises:
        FileNotFoundError: ``gt`` does not exist.
        ValueError: a folder holding neither sequence folders with ``gt/gt.txt`` nor ``.txt`` files.
    """
    gt = Path(gt)
    if gt.is_file():
        name, seq_length = _gt_file_sequence(gt)
        return [(name, gt, seq_length)]
    if not gt.is_dir():
        raise FileNotFoundError(
            f"expected ground truth at {gt} (a gt.txt file, a MOT sequence folder, or a folder of sequences), "
            "found nothing"
        )
    if (gt / GT_RELATIVE_PATH).is_file():
        return [_sequence_dir(gt)]
    sequences = [_sequence_dir(child) for child in sorted(gt.iterdir()) if (child / GT_RELATIVE_PATH).is_file()]
    if sequences:
        return sequences
    files: list[tuple[str, Path, int | None]] = [
        (child.stem, child, None) for child in sorted(gt.iterdir()) if child.is_file() and child.suffix == ".txt"
    ]
    if files:
        return files
    raise ValueError(
        f"expected {gt} to hold MOT sequence folders (<seq>/gt/gt.txt) or <seq>.txt ground-truth files, found neither"
    )


def pair_sequences(gt: Path | str, pred: Path | str) -> list[SequencePair]:
    """Match every ground-truth sequence with its prediction file, sorted by sequence name.

    A prediction folder must hold ``<seq>.txt`` for every ground-truth sequence (as the MOTChallenge devkit
    requires); other files in it are ignored. A single prediction file pairs with a single ground-truth sequence.

    Raises:
        FileNotFoundError: ``gt`` or ``pred`` does not exist, or a prediction file is missing for a sequence.
        ValueError: a single prediction file given for several ground-truth sequences, or an unusable ``gt`` folder.
    """
    gt = Path(gt)
    pred = Path(pred)
    sequences = list_gt_sequences(gt)
    if pred.is_file():
        if len(sequences) != 1:
            names = ", ".join(name for name, _, _ in sequences)
            raise ValueError(
                f"expected a folder of <seq>.txt predictions for the {len(sequences)} ground-truth sequences in {gt} "
                f"({names}), got the single file {pred}"
            )
        name, gt_file, seq_length = sequences[0]
        return [SequencePair(name=name, gt_file=gt_file, pred_file=pred, seq_length=seq_length)]
    if not pred.is_dir():
        raise FileNotFoundError(
            f"expected predictions at {pred} (a result file or a folder of <seq>.txt), found nothing"
        )
    pairs = []
    missing = []
    for name, gt_file, seq_length in sequences:
        pred_file = pred / f"{name}.txt"
        if pred_file.is_file():
            pairs.append(SequencePair(name=name, gt_file=gt_file, pred_file=pred_file, seq_length=seq_length))
        else:
            missing.append(pred_file.name)
    if missing:
        raise FileNotFoundError(
            f"expected a prediction file for every ground-truth sequence, {pred} lacks {len(missing)}: "
            + ", ".join(missing)
        )
    return pairs
