"""Pairing ground truth with predictions by sequence name, over the real test sequences."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from gsdt_core.evaluation.pairing import SequencePair, list_gt_sequences, pair_sequences

DATA = Path(__file__).resolve().parents[2] / "data"
SEQUENCES = ("MOT17-02-FRCNN", "MOT17-05-FRCNN", "TUD-Stadtmitte")


@pytest.fixture()
def gt_root(tmp_path: Path) -> Path:
    root = tmp_path / "gt"
    for name in SEQUENCES:
        (root / name / "gt").mkdir(parents=True)
        shutil.copyfile(DATA / name / "seqinfo.ini", root / name / "seqinfo.ini")
        shutil.copyfile(DATA / name / "gt" / "gt.txt", root / name / "gt" / "gt.txt")
    (root / "README.md").write_text("not a sequence")
    return root


def test_folder_of_sequences_reads_seq_lengths(gt_root: Path) -> None:
    assert list_gt_sequences(gt_root) == [
        ("MOT17-02-FRCNN", gt_root / "MOT17-02-FRCNN" / "gt" / "gt.txt", 4),
        ("MOT17-05-FRCNN", gt_root / "MOT17-05-FRCNN" / "gt" / "gt.txt", 6),
        ("TUD-Stadtmitte", gt_root / "TUD-Stadtmitte" / "gt" / "gt.txt", 179),
    ]


def test_single_sequence_folder_and_its_gt_file_name_the_sequence(gt_root: Path) -> None:
    folder = gt_root / "MOT17-05-FRCNN"
    assert list_gt_sequences(folder) == [("MOT17-05-FRCNN", folder / "gt" / "gt.txt", 6)]
    assert list_gt_sequences(folder / "gt" / "gt.txt") == [("MOT17-05-FRCNN", folder / "gt" / "gt.txt", 6)]


def test_plain_file_is_named_after_its_stem_and_has_no_length(tmp_path: Path) -> None:
    gt = tmp_path / "clip7.txt"
    shutil.copyfile(DATA / "MOT17-05-FRCNN" / "gt" / "gt.txt", gt)
    assert list_gt_sequences(gt) == [("clip7", gt, None)]
    assert list_gt_sequences(tmp_path) == [("clip7", gt, None)]


def test_prediction_folder_matches_by_name_and_ignores_extras(gt_root: Path, tmp_path: Path) -> None:
    pred = tmp_path / "pred"
    pred.mkdir()
    for name in (*SEQUENCES, "PETS-unrelated"):
        (pred / f"{name}.txt").write_text("")
    pairs = pair_sequences(gt_root, pred)
    assert [p.name for p in pairs] == list(SEQUENCES)
    assert pairs[2] == SequencePair(
        name="TUD-Stadtmitte",
        gt_file=gt_root / "TUD-Stadtmitte" / "gt" / "gt.txt",
        pred_file=pred / "TUD-Stadtmitte.txt",
        seq_length=179,
    )


def test_single_ground_truth_pairs_with_a_prediction_folder(gt_root: Path, tmp_path: Path) -> None:
    pred = tmp_path / "pred"
    pred.mkdir()
    (pred / "MOT17-05-FRCNN.txt").write_text("")
    pairs = pair_sequences(gt_root / "MOT17-05-FRCNN", pred)
    assert [(p.name, p.pred_file.name) for p in pairs] == [("MOT17-05-FRCNN", "MOT17-05-FRCNN.txt")]


def test_missing_predictions_are_all_listed(gt_root: Path, tmp_path: Path) -> None:
    pred = tmp_path / "pred"
    pred.mkdir()
    (pred / "MOT17-05-FRCNN.txt").write_text("")
    with pytest.raises(FileNotFoundError, match="lacks 2: MOT17-02-FRCNN.txt, TUD-Stadtmitte.txt"):
        pair_sequences(gt_root, pred)


def test_missing_or_unusable_inputs(gt_root: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="ground truth at .*absent"):
        pair_sequences(tmp_path / "absent", tmp_path)
    with pytest.raises(FileNotFoundError, match="predictions at .*absent"):
        pair_sequences(gt_root, tmp_path / "absent")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="found neither"):
        pair_sequences(empty, tmp_path)
