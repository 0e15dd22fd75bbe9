"""High and low detections (ByteTrack's two bands) and part-box suppression, on synthetic detections.

The same behaviour on the bundled model's detections of real frames: tests/gsdt_core/test_pipeline_thresholds.py.
"""

import numpy as np
import pytest

from gsdt_core.tracking import Tracker, TrackerConfig, TrackState
from gsdt_core.tracking.tracker import part_boxes

from tracking_synth import EMB_DIM, unit_vector

BANDS = TrackerConfig(det_thresh=0.2, high_thresh=0.5, new_track_thresh=0.6)


def dets(*items: tuple[list[float], float, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(box x1 y1 x2 y2, score, embedding) each -> boxes [N, 4], scores [N], embeddings [N, D]."""
    if not items:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros((0, EMB_DIM), np.float32)
    return (np.array([i[0] for i in items], np.float32), np.array([i[1] for i in items], np.float32),
            np.stack([i[2] for i in items]).astype(np.float32))


def box_at(frame: int, x0: float = 100.0) -> list[float]:
    x = x0 + 4.0 * frame
    return [x, 100.0, x + 50.0, 220.0]


def test_low_detections_never_start_tracks_and_high_ones_below_new_track_thresh_neither():
    rng = np.random.default_rng(0)
    low, mid = unit_vector(rng), unit_vector(rng)
    tracker = Tracker(BANDS)
    for f in range(1, 6):
        # 0.4: low band; 0.55: high (matched in stage 1/2/3) but below new_track_thresh 0.6
        out = tracker.update(*dets((box_at(f, 100), 0.4, low), (box_at(f, 400), 0.55, mid)))
        assert out == []
    assert tracker.num_tracks == 0 and tracker.next_track_id == 1


def test_a_low_detection_continues_a_tracked_track_and_keeps_its_embedding():
    rng = np.random.default_rng(1)
    person = unit_vector(rng)
    tracker = Tracker(BANDS)
    for f in range(1, 4):
        assert [o.track_id for o in tracker.update(*dets((box_at(f), 0.9, person)))] == [1]
    learnt = tracker._tracks[0].embedding.copy()
    occluded = unit_vector(rng)  # a weak detection's appearance: mostly the occluder's
    for f in range(4, 8):
        out = tracker.update(*dets((box_at(f), 0.3, occluded)))
        assert [(o.track_id, o.state) for o in out] == [(1, TrackState.TRACKED)]
        assert out[0].score == pytest.approx(0.3)
        np.testing.assert_allclose(out[0].box, box_at(f), atol=1.5)
    np.testing.assert_array_equal(tracker._tracks[0].embedding, learnt)
    ids, _ = tracker.node_tracks()  # a track carried on by a low detection is still a graph node
    np.testing.assert_array_equal(ids, [1])
    # the same low detections with one band (det_thresh 0.2 = high_thresh): the embedding moves towards them
    one = Tracker(TrackerConfig(det_thresh=0.2, high_thresh=0.2, new_track_thresh=0.6))
    for f in range(1, 4):
        one.update(*dets((box_at(f), 0.9, person)))
    for f in range(4, 8):
        one.update(*dets((box_at(f), 0.3, occluded)))
    assert float(one._tracks[0].embedding @ learnt) < 0.99


def test_a_low_detection_does_not_refind_a_lost_track_nor_confirm_a_tentative_one():
    rng = np.random.default_rng(2)
    a, b = unit_vector(rng), unit_vector(rng)
    tracker = Tracker(BANDS)
    for f in range(1, 4):
        tracker.update(*dets((box_at(f), 0.9, a)))
    tracker.update(*dets())  # frame 4: a unmatched -> lost
    assert tracker.state_counts[TrackState.LOST] == 1
    out = tracker.update(*dets((box_at(5), 0.4, a)))  # low, same place and appearance: lost stays lost
    assert out == [] and tracker.state_counts[TrackState.LOST] == 1
    out = tracker.update(*dets((box_at(6), 0.9, a)))  # high: re-found with its id
    assert [o.track_id for o in out] == [1]
    # b starts (tentative) on frame 7, then only a low detection: not confirmed, removed
    out = tracker.update(*dets((box_at(7), 0.9, a), (box_at(7, 400), 0.9, b)))
    assert [o.track_id for o in out] == [1] and tracker.state_counts[TrackState.TENTATIVE] == 1
    out = tracker.update(*dets((box_at(8), 0.9, a), (box_at(8, 400), 0.4, b)))
    assert [o.track_id for o in out] == [1] and tracker.state_counts[TrackState.TENTATIVE] == 0
    assert tracker.num_tracks == 1


def test_high_detections_are_matched_before_low_ones():
    rng = np.random.default_rng(3)
    person = unit_vector(rng)
    tracker = Tracker(BANDS)
    for f in range(1, 4):
        tracker.update(*dets((box_at(f), 0.9, person)))
    # a low box exactly on the prediction and a high one a little off: the high one wins (stage 1/2 first)
    high_box = [v + d for v, d in zip(box_at(4), (6.0, 0.0, 6.0, 0.0), strict=True)]
    out = tracker.update(*dets((box_at(4), 0.3, person), (high_box, 0.8, person)))
    assert len(out) == 1 and out[0].score == pytest.approx(0.8)


def test_thresholds_out_of_order_are_refused_and_old_state_reads_as_one_band():
    with pytest.raises(ValueError, match="det_thresh <= high_thresh <= new_track_thresh, got 0.5 / 0.4 / 0.6"):
        TrackerConfig(det_thresh=0.5, high_thresh=0.4, new_track_thresh=0.6)
    with pytest.raises(ValueError, match="got 0.2 / 0.5 / 0.45"):
        TrackerConfig(det_thresh=0.2, high_thresh=0.5, new_track_thresh=0.45)
    with pytest.raises(ValueError, match=r"part_containment: expected a value in \(0, 1\], got 0.0"):
        TrackerConfig(part_containment=0.0)
    # a mapping written before the two bands (no high_thresh): every kept detection was high
    old = {k: v for k, v in TrackerConfig(det_thresh=0.3, high_thresh=0.3, new_track_thresh=0.3).to_dict().items()
           if k not in ("high_thresh", "part_height_ratio", "part_containment", "part_similarity")}
    restored = TrackerConfig.from_dict(old)
    assert restored.high_thresh == 0.3 and restored.part_height_ratio == 0.0
    assert TrackerConfig.from_dict(BANDS.to_dict()) == BANDS


def test_part_boxes_flags_a_smaller_box_inside_a_stronger_one_only():
    rng = np.random.default_rng(4)
    e = np.stack([unit_vector(rng) for _ in range(5)])
    boxes = np.array([
        [100, 100, 160, 280],  # 0 body, 0.8
        [115, 100, 145, 140],  # 1 its head: inside 0, 0.22 of its height, 0.5
        [105, 190, 160, 280],  # 2 its legs: inside 0, 0.5 of its height, 0.4
        [300, 100, 360, 280],  # 3 another person, 0.7
        [310, 120, 350, 260],  # 4 inside 3 but 0.78 of its height, 0.6: a person behind, kept at ratio 0.6
    ], np.float64)
    scores = np.array([0.8, 0.5, 0.4, 0.7, 0.6])
    np.testing.assert_array_equal(part_boxes(boxes, scores, e, 0.9, 0.6), [False, True, True, False, False])
    np.testing.assert_array_equal(part_boxes(boxes, scores, e, 0.9, 0.8), [False, True, True, False, True])
    # a part only of a higher-scoring box: the head scoring above the body is kept (and the body is not its part)
    swapped = scores.copy()
    swapped[1] = 0.9
    np.testing.assert_array_equal(part_boxes(boxes, swapped, e, 0.9, 0.6), [False, False, True, False, False])
    # the embedding condition: only parts whose embedding is close enough to the container's
    e2 = e.copy()
    e2[1] = e2[0]
    np.testing.assert_array_equal(part_boxes(boxes, scores, e2, 0.9, 0.6, similarity=0.99),
                                  [False, True, False, False, False])
    # through the tracker: the head and legs start no track of their own
    tracker = Tracker(TrackerConfig(det_thresh=0.3, high_thresh=0.3, new_track_thresh=0.3, part_height_ratio=0.6))
    out = tracker.update(boxes.astype(np.float32), scores.astype(np.float32), e.astype(np.float32))
    assert len(out) == 3 and tracker.num_tracks == 3
    off = Tracker(TrackerConfig(det_thresh=0.3, high_thresh=0.3, new_track_thresh=0.3))
    assert len(off.update(boxes.astype(np.float32), scores.astype(np.float32), e.astype(np.float32))) == 5
