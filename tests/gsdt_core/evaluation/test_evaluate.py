"""``evaluate`` on real ground truth, checked against TrackEval's own standard path (Evaluator + MotChallenge2DBox).

Predictions are built from the ground truth: an exact copy must score 100, a perturbed copy (shifted boxes,
dropped rows, swapped identities, false positives, boxes on ignored objects) must give exactly the numbers the
official TrackEval run gives on the same files laid out as the MOTChallenge devkit expects.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gsdt_core.evaluation import COMBINED, EvalReport, evaluate, import_trackeval
from gsdt_core.io.mot import MotGroundTruth, MotTracks, read_mot_ground_truth, write_mot_results

DATA = Path(__file__).resolve().parents[2] / "data"
TUD = DATA / "TUD-Stadtmitte"
MOT17_02 = DATA / "MOT17-02-FRCNN"
MOT17_05 = DATA / "MOT17-05-FRCNN"

# (our key, TrackEval metric, TrackEval field, scale): HOTA-family fields are averaged over the alpha thresholds.
METRIC_MAP: list[tuple[str, str, str, float]] = [
    ("HOTA", "HOTA", "HOTA", 100.0),
    ("DetA", "HOTA", "DetA", 100.0),
    ("AssA", "HOTA", "AssA", 100.0),
    ("LocA", "HOTA", "LocA", 100.0),
    ("MOTA", "CLEAR", "MOTA", 100.0),
    ("MOTP", "CLEAR", "MOTP", 100.0),
    ("Recall", "CLEAR", "CLR_Re", 100.0),
    ("Precision", "CLEAR", "CLR_Pr", 100.0),
    ("IDSW", "CLEAR", "IDSW", 1.0),
    ("FP", "CLEAR", "CLR_FP", 1.0),
    ("FN", "CLEAR", "CLR_FN", 1.0),
    ("TP", "CLEAR", "CLR_TP", 1.0),
    ("MT", "CLEAR", "MT", 1.0),
    ("Frag", "CLEAR", "Frag", 1.0),
    ("IDF1", "Identity", "IDF1", 100.0),
    ("IDP", "Identity", "IDP", 100.0),
    ("IDR", "Identity", "IDR", 100.0),
    ("GT_Dets", "Count", "GT_Dets", 1.0),
    ("Dets", "Count", "Dets", 1.0),
]


def _copy_sequences(target: Path, *sequences: Path) -> Path:
    """Copy seqinfo.ini and gt/gt.txt of each sequence folder into ``target/<seq>/``."""
    for sequence in sequences:
        (target / sequence.name / "gt").mkdir(parents=True)
        shutil.copyfile(sequence / "seqinfo.ini", target / sequence.name / "seqinfo.ini")
        shutil.copyfile(sequence / "gt" / "gt.txt", target / sequence.name / "gt" / "gt.txt")
    return target


def _tracks(gt: MotGroundTruth, rows: np.ndarray, ids: np.ndarray | None = None) -> MotTracks:
    return MotTracks(
        frames=gt.frames[rows],
        ids=gt.ids[rows] if ids is None else ids,
        boxes=gt.boxes[rows].copy(),
        scores=np.ones(rows.shape[0]),
    )


def _concat(*parts: MotTracks) -> MotTracks:
    return MotTracks(
        frames=np.concatenate([p.frames for p in parts]),
        ids=np.concatenate([p.ids for p in parts]),
        boxes=np.concatenate([p.boxes for p in parts]),
        scores=np.concatenate([p.scores for p in parts]),
    )


def _pedestrians(gt: MotGroundTruth) -> np.ndarray:
    return np.flatnonzero((gt.conf != 0) & (gt.classes == 1))


def _perturbed(gt: MotGroundTruth, seed: int) -> MotTracks:
    """A plausible imperfect tracker output built from the ground truth."""
    rng = np.random.default_rng(seed)
    rows = _pedestrians(gt)
    rows = rows[np.arange(rows.shape[0]) % 9 != 4]  # misses
    tracks = _tracks(gt, rows)
    boxes = tracks.boxes
    shift = rng.uniform(-0.25, 0.25, size=(boxes.shape[0], 2)) * boxes[:, 2:4]
    boxes[:, :2] += shift  # some IoUs fall below 0.5 -> FP + FN pairs, all lower the localisation
    boxes[:, 2:4] *= rng.uniform(0.9, 1.1, size=(boxes.shape[0], 2))
    ids = tracks.ids.copy()
    first, second = np.unique(ids)[:2]
    late = tracks.frames > np.median(gt.frames)
    ids[late & (tracks.ids == first)] = second  # identity swap half way
    ids[late & (tracks.ids == second)] = first
    false = rng.choice(rows, size=max(3, rows.shape[0] // 15), replace=False)
    clutter = _tracks(gt, false, ids=np.arange(false.shape[0]) + 1000)
    clutter.boxes[:, 0] += clutter.boxes[:, 2] * 1.5  # beside a person: false positives
    ignored = np.flatnonzero(gt.conf == 0)  # boxes on ignored objects: removed if distractors, else FP
    on_ignored = _tracks(gt, ignored, ids=np.arange(ignored.shape[0]) + 2000)
    return _concat(MotTracks(frames=tracks.frames, ids=ids, boxes=boxes, scores=tracks.scores), clutter, on_ignored)


def _official(root: Path, benchmark: str, sequences: list[Path], preds: dict[str, Path]) -> dict[str, Any]:
    """Run TrackEval's standard path on the MOTChallenge devkit layout; ``{seq or COMBINED_SEQ: {metric: res}}``."""
    trackeval = import_trackeval()
    split = f"{benchmark}-train"
    gt_root = root / "gt"
    for sequence in sequences:
        (gt_root / split / sequence.name / "gt").mkdir(parents=True)
        shutil.copyfile(sequence / "seqinfo.ini", gt_root / split / sequence.name / "seqinfo.ini")
        shutil.copyfile(sequence / "gt" / "gt.txt", gt_root / split / sequence.name / "gt" / "gt.txt")
    (gt_root / "seqmaps").mkdir()
    (gt_root / "seqmaps" / f"{split}.txt").write_text("name\n" + "".join(s.name + "\n" for s in sequences))
    tracker_data = root / "trackers" / split / "mytracker" / "data"
    tracker_data.mkdir(parents=True)
    for name, pred in preds.items():
        shutil.copyfile(pred, tracker_data / f"{name}.txt")
    evaluator = trackeval.Evaluator(
        {
            "USE_PARALLEL": False,
            "BREAK_ON_ERROR": True,
            "LOG_ON_ERROR": None,
            "PRINT_RESULTS": False,
            "PRINT_CONFIG": False,
            "TIME_PROGRESS": False,
            "OUTPUT_SUMMARY": False,
            "OUTPUT_DETAILED": False,
            "PLOT_CURVES": False,
        }
    )
    dataset = trackeval.datasets.MotChallenge2DBox(
        {
            "GT_FOLDER": str(gt_root),
            "TRACKERS_FOLDER": str(root / "trackers"),
            "BENCHMARK": benchmark,
            "SPLIT_TO_EVAL": "train",
            "TRACKERS_TO_EVAL": ["mytracker"],
            "PRINT_CONFIG": False,
        }
    )
    metrics = [
        trackeval.metrics.HOTA(),
        trackeval.metrics.CLEAR({"PRINT_CONFIG": False}),
        trackeval.metrics.Identity({"PRINT_CONFIG": False}),
    ]
    results, messages = evaluator.evaluate([dataset], metrics)
    assert messages["MotChallenge2DBox"]["mytracker"] == "Success"
    by_seq = results["MotChallenge2DBox"]["mytracker"]
    return {seq: res["pedestrian"] for seq, res in by_seq.items()}


def _assert_matches_official(ours: dict[str, float | int], official: dict[str, Any]) -> None:
    for key, metric, field, scale in METRIC_MAP:
        expected = scale * float(np.mean(official[metric][field]))
        assert ours[key] == pytest.approx(expected, rel=1e-12, abs=1e-9), key


def _assert_perfect(metrics: dict[str, float | int]) -> None:
    for key in ("HOTA", "DetA", "AssA", "MOTA", "IDF1", "Recall", "Precision", "IDP", "IDR"):
        assert metrics[key] == pytest.approx(100.0), key
    for key in ("IDSW", "FP", "FN", "Frag"):
        assert metrics[key] == 0, key


def test_mot15_ground_truth_against_itself_is_perfect(tmp_path: Path) -> None:
    gt = read_mot_ground_truth(TUD / "gt" / "gt.txt")
    pred = write_mot_results(tmp_path / "TUD-Stadtmitte.txt", _tracks(gt, np.arange(len(gt))))
    report = evaluate(TUD, pred)
    assert list(report.sequences) == ["TUD-Stadtmitte"]
    _assert_perfect(report.sequences["TUD-Stadtmitte"])
    _assert_perfect(report.combined)
    assert report.combined["TP"] == 1156 and report.combined["GT_IDs"] == 10 and report.combined["Frames"] == 179
    assert report.combined["MOTP"] > 99.9  # the writer rounds TUD's 3-decimal boxes to 2 decimals


def test_mot17_ground_truth_against_itself_is_perfect(tmp_path: Path) -> None:
    gt_dir = _copy_sequences(tmp_path / "gt", MOT17_02, MOT17_05)
    pred_dir = tmp_path / "pred"
    for sequence in (MOT17_02, MOT17_05):
        gt = read_mot_ground_truth(sequence / "gt" / "gt.txt")
        write_mot_results(pred_dir / f"{sequence.name}.txt", _tracks(gt, _pedestrians(gt)))
    report = evaluate(gt_dir, pred_dir)
    assert list(report.sequences) == ["MOT17-02-FRCNN", "MOT17-05-FRCNN"]
    for metrics in (*report.sequences.values(), report.combined):
        _assert_perfect(metrics)
        assert metrics["MOTP"] == pytest.approx(100.0)
    assert report.sequences["MOT17-02-FRCNN"]["TP"] == 88
    assert report.sequences["MOT17-05-FRCNN"]["TP"] == 45
    assert report.combined["TP"] == 133 and report.combined["GT_IDs"] == 22 + 9


def test_perturbed_mot15_matches_official_trackeval(tmp_path: Path) -> None:
    gt = read_mot_ground_truth(TUD / "gt" / "gt.txt")
    pred = write_mot_results(tmp_path / "pred" / "TUD-Stadtmitte.txt", _perturbed(gt, seed=3))
    report = evaluate(TUD / "gt" / "gt.txt", pred)
    official = _official(tmp_path / "official", "MOT15", [TUD], {"TUD-Stadtmitte": pred})
    ours = report.sequences["TUD-Stadtmitte"]
    _assert_matches_official(ours, official["TUD-Stadtmitte"])
    _assert_matches_official(report.combined, official["COMBINED_SEQ"])
    # the perturbation must hurt every family of metrics, or the comparison proves little
    assert 20.0 < ours["HOTA"] < 95.0 and 20.0 < ours["AssA"] < 95.0
    assert ours["IDSW"] > 0 and ours["FP"] > 0 and ours["FN"] > 0 and ours["MOTA"] < 95.0 and ours["IDF1"] < 95.0


def test_perturbed_mot17_matches_official_trackeval_per_sequence_and_combined(tmp_path: Path) -> None:
    gt_dir = _copy_sequences(tmp_path / "gt", MOT17_02, MOT17_05)
    preds = {}
    for seed, sequence in enumerate((MOT17_02, MOT17_05)):
        gt = read_mot_ground_truth(sequence / "gt" / "gt.txt")
        preds[sequence.name] = write_mot_results(tmp_path / "pred" / f"{sequence.name}.txt", _perturbed(gt, seed))
    report = evaluate(gt_dir, tmp_path / "pred")
    official = _official(tmp_path / "official", "MOT17", [MOT17_02, MOT17_05], preds)
    for name in preds:
        _assert_matches_official(report.sequences[name], official[name])
        assert report.sequences[name]["IDSW"] > 0 and report.sequences[name]["FP"] > 0
        assert report.sequences[name]["FN"] > 0 and report.sequences[name]["HOTA"] < 95.0
    _assert_matches_official(report.combined, official["COMBINED_SEQ"])
    assert report.combined["HOTA"] != report.sequences["MOT17-02-FRCNN"]["HOTA"]


def test_ground_truth_folder_of_txt_files_scores_like_sequence_folders(tmp_path: Path) -> None:
    gt = read_mot_ground_truth(MOT17_05 / "gt" / "gt.txt")
    pred = write_mot_results(tmp_path / "pred" / "MOT17-05-FRCNN.txt", _perturbed(gt, seed=11))
    flat = tmp_path / "flat"
    flat.mkdir()
    shutil.copyfile(MOT17_05 / "gt" / "gt.txt", flat / "MOT17-05-FRCNN.txt")
    from_flat = evaluate(flat, tmp_path / "pred")
    from_sequence = evaluate(MOT17_05, pred)
    assert from_flat.sequences == from_sequence.sequences
    assert from_flat.combined == from_sequence.combined


def test_predictions_on_distractors_are_neither_true_nor_false_positives(tmp_path: Path) -> None:
    gt = read_mot_ground_truth(MOT17_02 / "gt" / "gt.txt")
    people = _tracks(gt, _pedestrians(gt))
    distractor_rows = np.flatnonzero(np.isin(gt.classes, [2, 7, 8]))  # person on vehicle, static person, distractor
    assert distractor_rows.shape[0] == 12 + 28 + 8
    on_distractors = _tracks(gt, distractor_rows, ids=np.arange(distractor_rows.shape[0]) + 500)
    on_distractors.boxes[:, 0] += 0.05 * on_distractors.boxes[:, 2]  # not exact: IoU ~0.9 still matches
    pred = write_mot_results(tmp_path / "with_distractors.txt", _concat(people, on_distractors))
    metrics = evaluate(MOT17_02, pred).sequences["MOT17-02-FRCNN"]
    _assert_perfect(metrics)
    assert metrics["TP"] == 88 and metrics["Dets"] == 88  # the 48 distractor predictions were removed

    static_only = np.flatnonzero(gt.classes == 7)
    pred = write_mot_results(tmp_path / "static.txt", _tracks(gt, static_only, ids=np.arange(28) + 500))
    metrics = evaluate(MOT17_02, pred).sequences["MOT17-02-FRCNN"]
    assert metrics["FP"] == 0 and metrics["TP"] == 0 and metrics["FN"] == 88 and metrics["Dets"] == 0


def test_predictions_on_other_ignored_classes_are_false_positives(tmp_path: Path) -> None:
    gt = read_mot_ground_truth(MOT17_02 / "gt" / "gt.txt")
    people = _tracks(gt, _pedestrians(gt))
    other_rows = np.flatnonzero(np.isin(gt.classes, [4, 9]))  # bicycle, occluder: ignored in gt, not distractors
    on_other = _tracks(gt, other_rows, ids=np.arange(other_rows.shape[0]) + 500)
    pred = write_mot_results(tmp_path / "MOT17-02-FRCNN.txt", _concat(people, on_other))
    metrics = evaluate(MOT17_02, pred).sequences["MOT17-02-FRCNN"]
    assert metrics["TP"] == 88 and metrics["FN"] == 0
    assert metrics["FP"] == 12 + 8
    assert metrics["MOTA"] == pytest.approx(100.0 * (1 - 20 / 88))


def test_conf_zero_pedestrian_rows_are_ignored(tmp_path: Path) -> None:
    lines = (MOT17_05 / "gt" / "gt.txt").read_text().splitlines()
    ignored_id = 117
    edited = []
    for line in lines:
        fields = line.split(",")
        if int(fields[1]) == ignored_id:
            fields[6] = "0"
        edited.append(",".join(fields))
    gt_file = tmp_path / "MOT17-05-FRCNN.txt"
    gt_file.write_text("\n".join(edited) + "\n")
    gt = read_mot_ground_truth(gt_file)
    people = _pedestrians(gt)
    assert people.shape[0] == 45 - 6

    pred = write_mot_results(tmp_path / "pred" / "MOT17-05-FRCNN.txt", _tracks(gt, people))
    metrics = evaluate(gt_file, pred).combined
    _assert_perfect(metrics)
    assert metrics["GT_Dets"] == 39

    on_ignored = _tracks(gt, np.flatnonzero(gt.ids == ignored_id))
    pred = write_mot_results(tmp_path / "pred" / "MOT17-05-FRCNN.txt", _concat(_tracks(gt, people), on_ignored))
    metrics = evaluate(gt_file, pred).combined
    assert metrics["FP"] == 6 and metrics["TP"] == 39  # a pedestrian is no distractor: the devkit counts FPs


def test_mot20_sequences_also_treat_non_motorised_vehicles_as_distractors(tmp_path: Path) -> None:
    gt_text = (MOT17_05 / "gt" / "gt.txt").read_text()
    relabelled = "\n".join(
        ",".join(f[:7] + ["6" if f[7] == "3" else f[7]] + f[8:]) for f in (line.split(",") for line in gt_text.split())
    )
    gt_dir = tmp_path / "gt"
    gt_dir.mkdir()
    for name in ("MOT20-05", "MOT17-05"):
        (gt_dir / f"{name}.txt").write_text(relabelled + "\n")
    gt = read_mot_ground_truth(gt_dir / "MOT20-05.txt")
    vehicles = np.flatnonzero(gt.classes == 6)
    assert vehicles.shape[0] == 12
    pred = _concat(_tracks(gt, _pedestrians(gt)), _tracks(gt, vehicles, ids=np.arange(12) + 500))
    for name in ("MOT20-05", "MOT17-05"):
        write_mot_results(tmp_path / "pred" / f"{name}.txt", pred)
    report = evaluate(gt_dir, tmp_path / "pred")
    assert report.sequences["MOT20-05"]["FP"] == 0
    assert report.sequences["MOT17-05"]["FP"] == 12


def test_missing_prediction_file_is_named(tmp_path: Path) -> None:
    gt_dir = _copy_sequences(tmp_path / "gt", MOT17_02, MOT17_05)
    (tmp_path / "pred").mkdir()
    shutil.copyfile(MOT17_05 / "gt" / "gt.txt", tmp_path / "pred" / "MOT17-05-FRCNN.txt")
    with pytest.raises(FileNotFoundError, match="MOT17-02-FRCNN.txt"):
        evaluate(gt_dir, tmp_path / "pred")


def test_prediction_beyond_seq_length_is_rejected(tmp_path: Path) -> None:
    pred = tmp_path / "late.txt"
    pred.write_text("1,1,10,20,30,40,1,-1,-1,-1\n7,1,10,20,30,40,1,-1,-1,-1\n")
    with pytest.raises(ValueError, match=r"frames 1\.\.6 .*found frame 7"):
        evaluate(MOT17_05, pred)


def test_duplicate_id_in_a_frame_is_rejected(tmp_path: Path) -> None:
    pred = tmp_path / "dup.txt"
    pred.write_text("1,1,10,20,30,40,1,-1,-1,-1\n1,1,50,20,30,40,1,-1,-1,-1\n")
    with pytest.raises(ValueError, match="MOT17-05-FRCNN.*TrackEval rejected"):
        evaluate(MOT17_05, pred)


def test_non_pedestrian_prediction_class_is_rejected(tmp_path: Path) -> None:
    pred = tmp_path / "cars.txt"
    pred.write_text("1,1,10,20,30,40,1,3,-1,-1\n")
    with pytest.raises(ValueError, match="pedestrian"):
        evaluate(MOT17_05, pred)


def test_single_prediction_file_for_several_sequences_is_rejected(tmp_path: Path) -> None:
    gt_dir = _copy_sequences(tmp_path / "gt", MOT17_02, MOT17_05)
    pred = tmp_path / "one.txt"
    pred.write_text("1,1,10,20,30,40,1,-1,-1,-1\n")
    with pytest.raises(ValueError, match="2 ground-truth sequences"):
        evaluate(gt_dir, pred)


def test_empty_prediction_counts_every_box_as_missed(tmp_path: Path) -> None:
    pred = tmp_path / "MOT17-05-FRCNN.txt"
    pred.write_text("")
    metrics = evaluate(MOT17_05, pred).combined
    assert metrics["FN"] == 45 and metrics["TP"] == 0 and metrics["FP"] == 0
    assert metrics["HOTA"] == 0.0 and metrics["MOTA"] == 0.0 and metrics["IDF1"] == 0.0


def test_report_serialises(tmp_path: Path) -> None:
    gt = read_mot_ground_truth(MOT17_05 / "gt" / "gt.txt")
    pred = write_mot_results(tmp_path / "MOT17-05-FRCNN.txt", _perturbed(gt, seed=5))
    report = evaluate(MOT17_05, pred)
    back = EvalReport.from_dict(__import__("json").loads(report.to_json()))
    assert back == report
    table = report.format_table()
    assert "MOT17-05-FRCNN" in table and COMBINED in table and "HOTA" in table
    assert f"{report.combined['HOTA']:.3f}" in table


SHARED_TUD = Path("/work/shared/data/TUD-Stadtmitte")


@pytest.mark.parametrize(
    "gt_file",
    [TUD / "gt" / "gt.txt", SHARED_TUD / "gt" / "gt.txt"],
    ids=["tests-data", "shared"],
)
def test_raw_mot15_ground_truth_file_as_prediction_is_perfect(gt_file: Path) -> None:
    """Columns 8-10 of TUD-Stadtmitte's gt are world coordinates (e.g. 4.4852,5.5016,0), not a class (16)."""
    if not gt_file.is_file():
        pytest.skip(f"{gt_file} is not on this machine")
    report = evaluate(gt_file.parent.parent, gt_file)
    _assert_perfect(report.combined)
    assert report.combined["TP"] == 1156 and report.combined["MOTP"] == pytest.approx(100.0)
    assert any("world coordinates" in note for note in report.notes)


def test_raw_mot17_ground_truth_file_as_prediction_scores_its_pedestrian_rows(tmp_path: Path) -> None:
    gt_dir = _copy_sequences(tmp_path / "gt", MOT17_05)
    report = evaluate(gt_dir / MOT17_05.name, MOT17_05 / "gt" / "gt.txt")
    _assert_perfect(report.combined)
    assert report.combined["TP"] == 45
    assert any("ground-truth layout" in note and "45" in note for note in report.notes)


def test_tracker_rows_with_a_class_in_column_8_are_still_checked(tmp_path: Path) -> None:
    """``score,1,-1,-1`` is pedestrian (TrackEval reads column 8 as the class); world coordinates need y or z."""
    gt = read_mot_ground_truth(MOT17_05 / "gt" / "gt.txt")
    rows = _pedestrians(gt)
    pred = tmp_path / "MOT17-05-FRCNN.txt"
    pred.write_text("".join(
        f"{gt.frames[k]},{gt.ids[k]},{','.join(f'{v:g}' for v in gt.boxes[k])},1,1,-1,-1\n" for k in rows
    ))
    _assert_perfect(evaluate(MOT17_05, pred).combined)
