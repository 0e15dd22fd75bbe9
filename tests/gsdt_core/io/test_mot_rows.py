"""MOTChallenge row reading and writing on real ground truth (TUD-Stadtmitte MOT15, MOT17-05 MOT17)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gsdt_core.io.mot import (
    GroundTruthLayout,
    MotResultWriter,
    MotTracks,
    ResultLayout,
    detect_result_layout,
    format_mot_row,
    read_mot_ground_truth,
    read_mot_results,
    read_mot_rows,
    write_mot_results,
)

DATA = Path(__file__).resolve().parents[2] / "data"
TUD_GT = DATA / "TUD-Stadtmitte" / "gt" / "gt.txt"
MOT17_05_GT = DATA / "MOT17-05-FRCNN" / "gt" / "gt.txt"


def test_mot15_ground_truth_reads_as_all_pedestrians() -> None:
    gt = read_mot_ground_truth(TUD_GT)
    assert gt.layout is GroundTruthLayout.MOT15
    assert len(gt) == 1156
    assert np.unique(gt.ids).tolist() == list(range(1, 11))
    assert gt.frames.min() == 1 and gt.frames.max() == 179
    assert np.all(gt.classes == 1)
    assert np.all(gt.visibility == 1.0)
    # first row of the file: 1,1,88,99,61.08,218.56,1,4.4852,5.5016,0
    assert gt.boxes[0].tolist() == [88.0, 99.0, 61.08, 218.56]
    assert gt.conf[0] == 1.0
    assert gt.frames.dtype == np.int64 and gt.boxes.shape == (1156, 4)


def test_mot17_ground_truth_keeps_conf_class_visibility() -> None:
    gt = read_mot_ground_truth(MOT17_05_GT)
    assert gt.layout is GroundTruthLayout.MOT17
    assert len(gt) == 73
    classes, counts = np.unique(gt.classes, return_counts=True)
    assert dict(zip(classes.tolist(), counts.tolist(), strict=True)) == {1: 45, 2: 2, 3: 12, 4: 2, 8: 6, 9: 6}
    # every pedestrian row has conf 1, every other class conf 0 in this sequence
    assert np.all(gt.conf[gt.classes == 1] == 1) and np.all(gt.conf[gt.classes != 1] == 0)
    assert gt.visibility.min() >= 0.0 and gt.visibility.max() <= 1.0
    assert gt.visibility.min() < 1.0


def test_forced_layout_overrides_detection() -> None:
    gt = read_mot_ground_truth(MOT17_05_GT, layout="plain")
    assert gt.layout is GroundTruthLayout.PLAIN
    assert np.all(gt.classes == 1)


def test_round_trip_through_writer_and_reader(tmp_path: Path) -> None:
    gt = read_mot_ground_truth(TUD_GT)
    rng = np.random.default_rng(7)
    scores = rng.uniform(0.0, 1.0, len(gt))
    tracks = MotTracks(frames=gt.frames, ids=gt.ids, boxes=gt.boxes, scores=scores)
    out = write_mot_results(tmp_path / "sub" / "TUD-Stadtmitte.txt", tracks)
    first = out.read_text().splitlines()[0]
    assert first == f"1,1,88.00,99.00,61.08,218.56,{scores[0]:.4f},-1,-1,-1"

    back = read_mot_results(out)
    assert len(back) == len(gt)
    order = np.lexsort((gt.ids, gt.frames))  # the writer sorts by frame, then id
    assert np.array_equal(back.frames, gt.frames[order])
    assert np.array_equal(back.ids, gt.ids[order])
    assert np.max(np.abs(back.boxes - gt.boxes[order])) <= 0.005 + 1e-9
    assert np.max(np.abs(back.scores - scores[order])) <= 0.00005 + 1e-12
    assert read_mot_rows(out).shape == (1156, 10)


def test_streaming_writer_matches_batch_writer(tmp_path: Path) -> None:
    gt = read_mot_ground_truth(MOT17_05_GT)
    streamed = tmp_path / "streamed.txt"
    with MotResultWriter(streamed) as writer:
        for frame in range(1, 8):  # frame 7 has no rows: nothing is written for it
            rows = np.flatnonzero(gt.frames == frame)
            rows = rows[np.argsort(gt.ids[rows])]
            writer.write_frame(frame, gt.ids[rows], gt.boxes[rows], gt.visibility[rows])
    assert writer.rows_written == 73
    batch = write_mot_results(
        tmp_path / "batch.txt", MotTracks(frames=gt.frames, ids=gt.ids, boxes=gt.boxes, scores=gt.visibility)
    )
    assert streamed.read_text() == batch.read_text()
    with pytest.raises(ValueError, match="closed"):
        writer.write_frame(1, np.array([1]), np.zeros((1, 4)), np.ones(1))


def test_writer_rejects_mismatched_arrays(tmp_path: Path) -> None:
    with MotResultWriter(tmp_path / "x.txt") as writer:
        with pytest.raises(ValueError, match="one length"):
            writer.write_frame(1, np.array([1, 2]), np.zeros((1, 4)), np.ones(2))
        with pytest.raises(ValueError, match=r"\[K, 4\]"):
            writer.write_frame(1, np.array([1]), np.zeros((1, 5)), np.ones(1))


@pytest.mark.parametrize(
    ("frame", "box", "score", "message"),
    [
        (0, (1, 2, 3, 4), 0.5, "frame number from 1"),
        (1.5, (1, 2, 3, 4), 0.5, "frame number from 1"),
        (1, (1, 2, -3, 4), 0.5, "non-negative width"),
        (1, (1, 2, 3), 0.5, "4 finite numbers"),
        (1, (1, float("nan"), 3, 4), 0.5, "4 finite numbers"),
        (1, (1, 2, 3, 4), float("inf"), "finite score"),
    ],
)
def test_format_row_rejects_bad_values(frame: float, box: tuple, score: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        format_mot_row(frame, 1, box, score)  # type: ignore[arg-type]


def test_format_row_layout() -> None:
    assert format_mot_row(12, 3, (10.004, 20.5, 30.125, 40), 0.87654) == "12,3,10.00,20.50,30.12,40.00,0.8765,-1,-1,-1"


def test_whitespace_separated_file_reads_like_comma_file(tmp_path: Path) -> None:
    text = MOT17_05_GT.read_text()
    spaced = tmp_path / "spaced.txt"
    spaced.write_text("\n" + text.replace(",", " \t") + "\n\n")
    assert np.array_equal(read_mot_rows(spaced), read_mot_rows(MOT17_05_GT))


def test_six_column_results_get_unit_scores(tmp_path: Path) -> None:
    path = tmp_path / "six.txt"
    path.write_text("1,4,10,20,30,40\n2,4,11,21,30,40\n")
    tracks = read_mot_results(path)
    assert tracks.scores.tolist() == [1.0, 1.0]
    assert tracks.ids.tolist() == [4, 4] and tracks.frames.tolist() == [1, 2]


def test_empty_file_gives_empty_arrays(tmp_path: Path) -> None:
    path = tmp_path / "empty.txt"
    path.write_text("")
    tracks = read_mot_results(path)
    assert len(tracks) == 0 and tracks.boxes.shape == (0, 4)
    assert len(read_mot_ground_truth(path)) == 0


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("1,1,10,20,30,40,1\n2,1,10,20,30\n", r"bad\.txt:2: expected at least 6 fields"),
        ("1,1,10,20,30,40,1\n2,1,10,20,30,40\n", r"bad\.txt:2: expected 7 fields"),
        ("1,1,10,20,30,forty,1\n", r"bad\.txt:1: expected numbers"),
        ("1.5,1,10,20,30,40,1\n", "whole numbers in the frame column"),
        ("0,1,10,20,30,40,1\n", "frame numbers from 1"),
        ("1,2.5,10,20,30,40,1\n", "whole numbers in the id column"),
    ],
)
def test_malformed_results_are_rejected(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        read_mot_results(path)


def test_ground_truth_with_unknown_column_count_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "gt11.txt"
    path.write_text("1,1,10,20,30,40,1,1,1,0,0\n")
    with pytest.raises(ValueError, match="got 11"):
        read_mot_ground_truth(path)


def test_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nothere.txt"):
        read_mot_results(tmp_path / "nothere.txt")


def test_result_layout_tells_world_coordinates_from_a_class_column() -> None:
    tud = read_mot_rows(DATA / "TUD-Stadtmitte" / "gt" / "gt.txt")  # 1,1,88,99,61.08,218.56,1,4.4852,5.5016,0
    assert tud.shape[1] == 10 and detect_result_layout(tud) is ResultLayout.WORLD
    mot17 = read_mot_rows(DATA / "MOT17-05-FRCNN" / "gt" / "gt.txt")  # conf,class,visibility
    assert detect_result_layout(mot17) is ResultLayout.GROUND_TRUTH
    tracker = np.array([[1, 1, 10, 20, 30, 40, 0.9, -1, -1, -1], [1, 2, 10, 20, 30, 40, 0.8, 3, -1, -1]])
    assert detect_result_layout(tracker) is ResultLayout.CLASS
    assert detect_result_layout(tracker[:, :7]) is ResultLayout.PLAIN
    world_x_only = tracker.copy()
    world_x_only[:, 7] = 4.25  # a world x that is not a whole number, y and z unknown
    assert detect_result_layout(world_x_only) is ResultLayout.WORLD
