"""The tracker's thresholds with the bundled model on real frames: two detection bands, the model's own
thresholds from its checkpoint, their resolution per stream and their round trip through a stream's state."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from gsdt_core.models.checkpoint import load_checkpoint, save_checkpoint, write_tracker_extras
from gsdt_core.pipeline import TRACKER_KEYS, Engine, StreamOptions, StreamState, model_tracker_defaults
from gsdt_core.tracking import TrackState
from gsdt_core.weights import default_weights_path

SAMPLE = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"


@pytest.fixture(scope="module")
def bundled() -> Engine:
    return Engine.load(None, precision="fp32")


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    paths = sorted((SAMPLE / "img1").glob("*.jpg"))[:14]
    assert len(paths) == 14
    return [cv2.imread(str(p)) for p in paths]


def _starts_and_low_continuations(engine: Engine, options: StreamOptions,
                                  frames: list[np.ndarray]) -> tuple[list[float], int]:
    """Scores of the detections that started tracks, and how many times a track was carried on by a detection
    below ``high_thresh`` (a track matched in the frame, older than it, whose latest score is below)."""
    state = engine.new_stream(options)
    starts: list[float] = []
    low_continued = 0
    for image in frames:
        engine.step(state, image)
        frame = state.tracker.frame_id
        for t in state.tracker._tracks:
            if t.start_frame == frame:
                starts.append(t.score)
            elif (t.end_frame == frame and t.state is TrackState.TRACKED
                  and t.score < float(state.options.high_thresh or 0.0)):
                low_continued += 1
    return starts, low_continued


def test_low_detections_continue_tracks_but_never_start_one(bundled: Engine, frames: list[np.ndarray]) -> None:
    two = StreamOptions(fps=25.0, det_thresh=0.2, high_thresh=0.5, new_track_thresh=0.5)
    starts, low_continued = _starts_and_low_continuations(bundled, two, frames)
    assert starts and min(starts) >= 0.5, starts
    assert low_continued > 0  # the model's 0.2-0.5 detections of real people carried tracks on
    # one band at 0.2 (as before): the same frames start tracks from detections the two bands keep from starting
    one = StreamOptions(fps=25.0, det_thresh=0.2, high_thresh=0.2, new_track_thresh=0.2)
    one_starts, one_low = _starts_and_low_continuations(bundled, one, frames)
    assert min(one_starts) < 0.5 and len(one_starts) > len(starts) and one_low == 0


def test_one_band_is_the_tracker_of_before(tmp_path: Path) -> None:
    """A checkpoint with only extras['det_thresh'] (as every one before the bands) runs as before them: the
    stream's tracker has high_thresh = new_track_thresh = det_thresh and no part suppression."""
    blob = torch.load(default_weights_path(), map_location="cpu", weights_only=True)
    extras = dict(blob["config"]["extras"])
    extras.pop("tracker", None)
    extras["det_thresh"] = 0.3
    blob["config"] = {**blob["config"], "extras": extras}
    old = tmp_path / "one_band.pt"
    torch.save(blob, old)
    engine = Engine.load(old, precision="fp32")
    state = engine.new_stream(StreamOptions(fps=25.0))
    cfg = state.tracker.config
    assert cfg.det_thresh == cfg.high_thresh == cfg.new_track_thresh == 0.3
    assert cfg.part_height_ratio == 0.0


def test_stream_thresholds_resolve_against_the_model() -> None:
    model = {"det_thresh": 0.2, "high_thresh": 0.45, "new_track_thresh": 0.5, "part_height_ratio": 0.6,
             "part_containment": 0.85, "part_similarity": -1.0}
    got = StreamOptions().resolve(model)
    assert {k: getattr(got, k) for k in TRACKER_KEYS} == model
    # a stream's det_thresh above the model's high band lifts the unset ones with it (the viewer's slider)
    got = StreamOptions(det_thresh=0.85).resolve(model)
    assert (got.det_thresh, got.high_thresh, got.new_track_thresh) == (0.85, 0.85, 0.85)
    got = StreamOptions(high_thresh=0.1).resolve(model)
    assert (got.det_thresh, got.high_thresh, got.new_track_thresh) == (0.1, 0.1, 0.5)
    got = StreamOptions(new_track_thresh=0.4).resolve(model)
    assert (got.det_thresh, got.high_thresh, got.new_track_thresh) == (0.2, 0.4, 0.4)
    with pytest.raises(ValueError, match=r"det_thresh \(0.5\) must not be above high_thresh \(0.4\)"):
        StreamOptions(det_thresh=0.5, high_thresh=0.4)
    with pytest.raises(ValueError, match="must be resolved"):
        StreamOptions(det_thresh=0.3).tracker_config()


def test_checkpoint_extras_round_trip(tmp_path: Path, bundled: Engine, frames: list[np.ndarray]) -> None:
    chosen = {"det_thresh": 0.25, "high_thresh": 0.4, "new_track_thresh": 0.45, "part_height_ratio": 0.6,
              "part_containment": 0.8, "part_similarity": -1.0}
    src = default_weights_path()
    before = src.read_bytes()
    tuned = tmp_path / "tuned.pt"
    write_tracker_extras(src, tuned, chosen)
    assert src.read_bytes() == before  # the input is never changed
    engine = Engine.load(tuned, precision="fp32")
    assert engine.tracker_defaults == chosen and engine.default_det_thresh == 0.25
    assert engine.config.extras["det_thresh"] == 0.25  # what older readers take
    cfg = engine.new_stream(StreamOptions(fps=25.0)).tracker.config
    assert {k: getattr(cfg, k) for k in TRACKER_KEYS} == chosen
    # the weights are the bundled ones: the same frame gives the same tracks under the same thresholds
    a = engine.step(engine.new_stream(StreamOptions(fps=25.0)), frames[0])
    b = bundled.step(bundled.new_stream(StreamOptions(fps=25.0, **chosen)), frames[0])
    assert [(t.track_id, t.box) for t in a.tracks] == [(t.track_id, t.box) for t in b.tracks] and a.tracks
    # the checkpoint's other keys are kept, and a second tuning replaces the first
    blob = torch.load(tuned, map_location="cpu", weights_only=True)
    assert set(blob) == set(torch.load(src, map_location="cpu", weights_only=True))
    again = tmp_path / "again.pt"
    write_tracker_extras(tuned, again, {"det_thresh": 0.3})
    assert Engine.load(again).tracker_defaults["high_thresh"] == 0.3
    with pytest.raises(ValueError, match="must be a new file"):
        write_tracker_extras(tuned, tuned, chosen)


def test_checkpoints_without_tracker_extras_and_bad_ones(tmp_path: Path) -> None:
    model, _ = load_checkpoint(default_weights_path())
    plain = tmp_path / "plain.pt"
    model.config = model.config.replace(extras={})
    save_checkpoint(model, plain)
    defaults = Engine.load(plain).tracker_defaults
    assert defaults == {"det_thresh": 0.4, "high_thresh": 0.4, "new_track_thresh": 0.4, "part_height_ratio": 0.0,
                        "part_containment": 0.9, "part_similarity": -1.0}  # the paper's 0.4, one band
    with pytest.raises(ValueError, match=r"unknown settings \['high'\]"):
        model_tracker_defaults({"tracker": {"high": 0.5}})
    with pytest.raises(ValueError, match="det_thresh <= high_thresh <= new_track_thresh"):
        model_tracker_defaults({"tracker": {"det_thresh": 0.5, "high_thresh": 0.3}})
    with pytest.raises(ValueError, match=r"\['det_thresh'\]: expected a number, got 'x'"):
        model_tracker_defaults({"tracker": {"det_thresh": "x"}})


def test_stream_state_round_trip_keeps_the_thresholds(bundled: Engine, frames: list[np.ndarray]) -> None:
    options = StreamOptions(fps=25.0, det_thresh=0.2, high_thresh=0.5, part_height_ratio=0.6)
    state = bundled.new_stream(options)
    bundled.step(state, frames[0])
    restored = StreamState.from_bytes(state.to_bytes())
    assert restored.options == state.options and restored.tracker.config == state.tracker.config
    a, b = bundled.step(state, frames[1]), bundled.step(restored, frames[1])
    assert [(t.track_id, t.box) for t in a.tracks] == [(t.track_id, t.box) for t in b.tracks]


TUD = Path(__file__).resolve().parents[3] / "shared" / "data" / "TUD-Stadtmitte"


def _inside(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(area of a & b / area of a, height of a / height of b) of two x1, y1, x2, y2 boxes."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    return ix * iy / ((a[2] - a[0]) * (a[3] - a[1])), (a[3] - a[1]) / (b[3] - b[1])


@pytest.mark.skipif(not TUD.is_dir(), reason="needs ../shared/data/TUD-Stadtmitte (frames 96-105)")
def test_part_boxes_of_the_bundled_model_on_real_frames(bundled: Engine, tmp_path: Path) -> None:
    """TUD-Stadtmitte frames 96-105 (the bundled model's training frames, pairs of people partly in front of each
    other), the model's detections plus a head-to-waist box inside each detected person: the detections the
    tracker gets are labelled with the ground truth (IoU >= 0.5); every part (a detection of no person lying inside
    a higher-scoring detection of one, >= 0.9 of its area, at most half its height) is flagged by part_boxes at
    the settings the suppression is used with, and no detection of a person overlapping another (two people, one
    partly in front of the other) is."""
    from gsdt_core.io.sources import open_source
    from gsdt_core.tracking.boxes import iou_matrix
    from gsdt_core.tracking.track import normalise
    from gsdt_core.tracking.tracker import part_boxes
    from gsdt_core.training.subsequence import make_subsequence

    seq = make_subsequence(TUD, 96, 105, tmp_path)
    gt = np.loadtxt(seq / "gt" / "gt.txt", delimiter=",")
    state = bundled.new_stream(StreamOptions(fps=25.0, det_thresh=0.2))  # one band, no suppression
    seen: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    update = state.tracker.update

    def recording(boxes: np.ndarray, scores: np.ndarray, embeddings: np.ndarray) -> list:
        seen[state.tracker.frame_id + 1] = (np.asarray(boxes), np.asarray(scores), np.asarray(embeddings))
        return update(boxes, scores, embeddings)

    state.tracker.update = recording  # type: ignore[method-assign]
    with open_source(seq) as source:
        for _, image in source:
            bundled.step(state, image)
    parts, overlapping = 0, 0
    for frame, (model_boxes, model_scores, model_embeddings) in seen.items():
        rows = gt[gt[:, 0] == frame]
        people = np.c_[rows[:, 2:4], rows[:, 2:4] + rows[:, 4:6]]
        iou = iou_matrix(model_boxes, people)
        person = np.nonzero(iou.max(axis=1) >= 0.5)[0]
        # Beside the model's own detections, a head-to-waist box inside each detected person (as the earlier
        # bundled model gave: top 45% of the body, 80% of its width, a lower score, the body's embedding).
        body = model_boxes[person]
        w, h = body[:, 2] - body[:, 0], body[:, 3] - body[:, 1]
        head = np.c_[body[:, 0] + 0.1 * w, body[:, 1], body[:, 2] - 0.1 * w, body[:, 1] + 0.45 * h]
        boxes = np.r_[model_boxes, head]
        scores = np.r_[model_scores, 0.6 * model_scores[person]]
        embeddings = np.r_[model_embeddings, model_embeddings[person]]
        who = np.r_[np.where(iou.max(axis=1) >= 0.5, iou.argmax(axis=1), -1), np.full(len(person), -1)]
        flagged = part_boxes(boxes, scores, normalise(embeddings), containment=0.9, height_ratio=0.6)
        for p in range(len(boxes)):
            for q in range(len(boxes)):
                if p == q or scores[q] <= scores[p]:
                    continue
                containment, height = _inside(boxes[p], boxes[q])
                if who[p] < 0 <= who[q] and containment >= 0.9 and height <= 0.5:
                    parts += 1
                    assert flagged[p], f"frame {95 + frame}: part {boxes[p]} ({scores[p]:.2f}) of {boxes[q]} kept"
                if who[p] >= 0 and who[q] >= 0 and who[p] != who[q] and containment >= 0.5:
                    overlapping += 1
        for p in np.nonzero(who >= 0)[0]:  # a detection of a person is never suppressed
            assert not flagged[p], f"frame {95 + frame}: person {boxes[p]} ({scores[p]:.2f}) suppressed"
    assert parts >= 10 and overlapping >= 2, (parts, overlapping)
    # the whole stream with the suppression on: no output track is a part of another
    on = bundled.new_stream(StreamOptions(fps=25.0, det_thresh=0.2, part_height_ratio=0.6, part_containment=0.9))
    with open_source(seq) as source:
        for _, image in source:
            result = bundled.step(on, image)
    boxes = np.array([t.box for t in result.tracks]).reshape(-1, 4)
    for a in range(len(boxes)):
        for b in range(len(boxes)):
            if a != b:
                containment, height = _inside(boxes[a], boxes[b])
                assert not (containment >= 0.9 and height <= 0.5), (boxes[a], boxes[b])
