"""Tracker behaviour on synthetic detection streams (no network)."""

import numpy as np
import pytest

from gsdt_core.tracking import Tracker, TrackerConfig, TrackOutput, TrackState, state_codec

from tracking_synth import EMB_DIM, Person, frame_detections, nearest_id, unit_vector


def run(tracker: Tracker, people: list[Person], frames: range, seed: int = 0) -> dict[int, list[TrackOutput]]:
    rng = np.random.default_rng(seed)
    return {f: tracker.update(*frame_detections(people, f, rng)) for f in frames}


def test_first_frame_confirms_at_once_later_tentative_until_second_hit():
    rng = np.random.default_rng(1)
    a = Person(unit_vector(rng), (100, 100))
    b = Person(unit_vector(rng), (300, 100))
    c = Person(unit_vector(rng), (500, 100), first=2)  # appears on frame 2
    d = Person(unit_vector(rng), (700, 100), first=2, last=2)  # a one-frame blip
    tracker = Tracker()
    out = run(tracker, [a, b, c, d], range(1, 4))
    assert [o.track_id for o in out[1]] == [1, 2]
    assert all(o.state is TrackState.TRACKED for o in out[1])
    assert [o.track_id for o in out[2]] == [1, 2]  # c and d tentative: not output
    assert [o.track_id for o in out[3]] == [1, 2, 3]  # c confirmed on its second hit
    # d was never matched again: removed at once, not kept as lost
    assert tracker.state_counts == {TrackState.TENTATIVE: 0, TrackState.TRACKED: 3, TrackState.LOST: 0,
                                    TrackState.REMOVED: 0}
    assert tracker.num_tracks == 3 and tracker.next_track_id == 5 and tracker.frame_id == 3


def test_node_tracks_include_tentative_tracks_of_the_latest_frame():
    rng = np.random.default_rng(2)
    a = Person(unit_vector(rng), (100, 100), last=2)
    b = Person(unit_vector(rng), (300, 100), first=2)
    tracker = Tracker()
    run(tracker, [a, b], range(1, 3))
    ids, boxes = tracker.node_tracks()
    assert ids.dtype == np.int64 and boxes.dtype == np.float32 and boxes.shape == (2, 4)
    np.testing.assert_array_equal(ids, [1, 2])
    np.testing.assert_allclose(boxes[1], [300, 100, 350, 220], atol=1e-3)  # new track: its detection box
    run(tracker, [a, b], range(3, 4))  # a unmatched now (lost): not a node
    ids, _ = tracker.node_tracks()
    np.testing.assert_array_equal(ids, [2])
    assert tracker.state_counts[TrackState.LOST] == 1


def test_low_score_detections_are_discarded():
    rng = np.random.default_rng(3)
    weak = Person(unit_vector(rng), (100, 100), score=0.35)
    tracker = Tracker()
    assert run(tracker, [weak], range(1, 5)) == {1: [], 2: [], 3: [], 4: []}
    assert tracker.num_tracks == 0 and tracker.next_track_id == 1


def test_output_filter_drops_small_and_wide_boxes_but_tracking_keeps_them():
    rng = np.random.default_rng(4)
    normal = Person(unit_vector(rng), (100, 100))
    small = Person(unit_vector(rng), (300, 100), size=(10, 15))  # area 150 <= 200
    wide = Person(unit_vector(rng), (500, 100), size=(100, 50))  # w / h = 2 > 1.6
    tracker = Tracker()
    out = run(tracker, [normal, small, wide], range(1, 4))
    assert all([o.track_id for o in out[f]] == [1] for f in out)
    np.testing.assert_array_equal(tracker.node_tracks()[0], [1, 2, 3])
    loose = Tracker(TrackerConfig(min_box_area=100.0, max_aspect_ratio=2.5))
    out = run(loose, [normal, small, wide], range(1, 2))
    assert [o.track_id for o in out[1]] == [1, 2, 3]


def test_two_people_crossing_keep_their_ids():
    rng = np.random.default_rng(5)
    a = Person(unit_vector(rng), (100, 100), velocity=(8, 0))
    b = Person(unit_vector(rng), (500, 110), velocity=(-8, 0))
    tracker = Tracker()
    out = run(tracker, [a, b], range(1, 51))
    overlapping = 0
    for f, outputs in out.items():
        assert len(outputs) == 2, f"frame {f}: {outputs}"
        assert nearest_id(outputs, a.box(f)) == 1, f"frame {f}"
        assert nearest_id(outputs, b.box(f)) == 2, f"frame {f}"
        ba, bb = a.box(f), b.box(f)
        overlapping += min(ba[2], bb[2]) > max(ba[0], bb[0])
    assert overlapping >= 5  # the boxes really overlap for several frames
    assert tracker.next_track_id == 3


def _hidden_run(gap: int, frame_rate: float) -> tuple[int | None, Tracker]:
    """A walker hidden for ``gap`` frames after frame 20 (plus a bystander); id seen after its return."""
    rng = np.random.default_rng(6)
    walker = Person(unit_vector(rng), (100, 100), velocity=(2, 0), hidden=frozenset(range(21, 21 + gap)))
    bystander = Person(unit_vector(rng), (600, 300))
    tracker = Tracker(frame_rate=frame_rate)
    back = 21 + gap
    out = run(tracker, [walker, bystander], range(1, back + 3))
    assert [o.track_id for o in out[20]] == [1, 2]
    assert [o.track_id for o in out[back - 1]] == [2]
    return nearest_id([o for o in out[back + 2] if o.track_id != 2], walker.box(back + 2)), tracker


def test_person_hidden_20_frames_returns_with_same_id():
    walker_id, tracker = _hidden_run(20, 30.0)
    assert walker_id == 1
    assert tracker.next_track_id == 3


def test_person_hidden_40_frames_at_30fps_gets_new_id():
    walker_id, tracker = _hidden_run(40, 30.0)
    assert tracker.max_lost_frames == 30
    assert walker_id == 3
    assert tracker.num_tracks == 2  # the old track was removed and forgotten


def test_person_hidden_40_frames_at_60fps_is_bridged():
    walker_id, tracker = _hidden_run(40, 60.0)
    assert tracker.max_lost_frames == 60
    assert walker_id == 1


def test_lost_track_expires_after_max_lost_frames_and_is_forgotten():
    rng = np.random.default_rng(7)
    p = Person(unit_vector(rng), (100, 100), last=5)
    tracker = Tracker(TrackerConfig(track_buffer=10))
    run(tracker, [p], range(1, 16))  # frames 6..15: lost for 10 frames
    assert tracker.state_counts[TrackState.LOST] == 1
    run(tracker, [p], range(16, 17))
    assert tracker.num_tracks == 0


def test_two_trackers_number_ids_independently_from_one():
    rng = np.random.default_rng(8)
    people = [Person(unit_vector(rng), (100 + 200 * i, 100), first=1 + i) for i in range(3)]
    first, second = Tracker(), Tracker()
    det_rng = np.random.default_rng(0)
    for f in range(1, 5):  # interleaved: stream 1 sees three people, stream 2 only the last two
        out1 = first.update(*frame_detections(people, f, det_rng))
        out2 = second.update(*frame_detections(people[1:], f, det_rng))
    assert [o.track_id for o in out1] == [1, 2, 3]
    assert [o.track_id for o in out2] == [1, 2]
    assert first.next_track_id == 4 and second.next_track_id == 3


def test_memory_stays_bounded_over_10000_frames():
    rng = np.random.default_rng(9)
    embeddings = [unit_vector(rng) for _ in range(64)]
    tracker = Tracker()
    lanes, life, every = 8, 50, 10
    zero = np.zeros((0, 4), np.float32)
    max_tracks = 0
    for f in range(1, 10_001):
        born = range(max(0, (f - life) // every), f // every + 1)
        boxes, embs = [], []
        for k in born:  # person k appears on frame k * every + 1 and lives `life` frames
            t = f - (k * every + 1)
            if 0 <= t < life:
                x = 20.0 + 3.0 * t
                y = 10.0 + 130.0 * (k % lanes)
                boxes.append([x, y, x + 40.0, y + 100.0])
                embs.append(embeddings[k % len(embeddings)])
        if boxes:
            tracker.update(np.array(boxes, np.float32), np.full(len(boxes), 0.9, np.float32), np.stack(embs))
        else:
            tracker.update(zero, np.zeros(0, np.float32), np.zeros((0, EMB_DIM), np.float32))
        max_tracks = max(max_tracks, tracker.num_tracks)
    assert tracker.frame_id == 10_000
    assert tracker.next_track_id > 990, tracker.next_track_id  # about 1000 people came and went, each with its own id
    assert max_tracks <= life // every + 30 // every + 4  # alive + lost for 30 frames + slack


def test_duplicate_removal_drops_the_new_tracked_track_over_an_older_lost_one():
    rng = np.random.default_rng(10)
    a = Person(unit_vector(rng), (100, 100), last=10)
    b = Person(unit_vector(rng), (100, 100), first=12)  # same place, other appearance
    tracker = Tracker()
    run(tracker, [a, b], range(1, 12))
    assert tracker.state_counts[TrackState.LOST] == 1 and tracker.num_tracks == 1
    run(tracker, [a, b], range(12, 13))
    # b's new track (history 0) duplicates a's lost track (history 9): b's goes
    assert tracker.num_tracks == 1 and tracker.state_counts[TrackState.LOST] == 1
    assert tracker.next_track_id == 3  # id 2 was given, then its track removed
    assert tracker.node_tracks()[0].size == 0


def test_duplicate_removal_drops_the_lost_track_with_shorter_history():
    rng = np.random.default_rng(11)
    a = Person(unit_vector(rng), (100, 100), last=3)
    b = Person(unit_vector(rng), (101, 100))  # nearly the same box, seen throughout
    far = Person(unit_vector(rng), (500, 100), last=3)  # control: lost, no duplicate
    tracker = Tracker()
    run(tracker, [a, b, far], range(1, 4))
    assert tracker.num_tracks == 3
    out = run(tracker, [a, b, far], range(4, 5))
    assert [o.track_id for o in out[4]] == [2]
    # a (lost, history 2) overlaps b (tracked, history 3): a is removed; far stays lost
    assert tracker.num_tracks == 2 and tracker.state_counts[TrackState.LOST] == 1
    assert tracker.state_counts[TrackState.TRACKED] == 1


def test_state_round_trip_gives_identical_results():
    rng = np.random.default_rng(12)
    people = [
        Person(unit_vector(rng), (100, 100), velocity=(6, 0)),
        Person(unit_vector(rng), (400, 105), velocity=(-6, 0)),
        Person(unit_vector(rng), (200, 400), velocity=(1, -1), hidden=frozenset(range(15, 30))),
        Person(unit_vector(rng), (700, 300), first=10, last=40),
    ]
    original = Tracker(TrackerConfig(embedding_thresh=0.6), frame_rate=25.0)
    run(original, people, range(1, 21), seed=1)
    blob = original.to_bytes()
    restored = Tracker.from_bytes(blob)
    assert restored.to_bytes() == blob
    assert (restored.frame_id, restored.num_tracks, restored.next_track_id) == (20, original.num_tracks,
                                                                                 original.next_track_id)
    assert restored.config == original.config and restored.frame_rate == 25.0
    assert restored.state_counts == original.state_counts
    assert original.state_counts[TrackState.LOST] >= 1  # mid-stream state includes a lost track
    out_a = run(original, people, range(21, 61), seed=2)
    out_b = run(restored, people, range(21, 61), seed=2)
    assert out_a == out_b
    assert sum(len(v) for v in out_a.values()) > 60
    ids_a, boxes_a = original.node_tracks()
    ids_b, boxes_b = restored.node_tracks()
    np.testing.assert_array_equal(ids_a, ids_b)
    assert boxes_a.tobytes() == boxes_b.tobytes()
    assert original.to_bytes() == restored.to_bytes()


def test_from_bytes_rejects_malformed_state():
    with pytest.raises(ValueError, match="expected msgpack bytes"):
        Tracker.from_bytes(b"\xc1not msgpack")
    with pytest.raises(ValueError, match="expected format 'gsdt.tracker'"):
        import msgpack
        Tracker.from_bytes(msgpack.packb({"format": "other"}))
    with pytest.raises(ValueError, match="expected bytes"):
        Tracker.from_bytes("text")  # type: ignore[arg-type]


def test_update_rejects_inconsistent_inputs():
    tracker = Tracker()
    boxes = np.array([[0, 0, 10, 20]], np.float32)
    with pytest.raises(ValueError, match=r"expected scores of shape \[1\], got \[2\]"):
        tracker.update(boxes, np.array([0.9, 0.8], np.float32), np.ones((1, EMB_DIM), np.float32))
    with pytest.raises(ValueError, match=r"expected boxes of shape \[N, 4\]"):
        tracker.update(np.zeros((1, 5), np.float32), np.array([0.9], np.float32), np.ones((1, 8), np.float32))
    with pytest.raises(ValueError, match="finite boxes"):
        tracker.update(np.array([[0, 0, np.nan, 20]], np.float32), np.array([0.9], np.float32),
                       np.ones((1, 8), np.float32))
    tracker.update(boxes, np.array([0.9], np.float32), np.ones((1, 8), np.float32))
    with pytest.raises(ValueError, match="expected embeddings of size D=8"):
        tracker.update(boxes, np.array([0.9], np.float32), np.ones((1, 4), np.float32))
    with pytest.raises(ValueError, match="frame_rate"):
        Tracker(frame_rate=0.0)


def test_config_validation_and_dict_round_trip():
    cfg = TrackerConfig(embedding_thresh=0.4, track_buffer=60)
    assert TrackerConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match=r"det_thresh: expected a value in \[0, 1\], got 1.5"):
        TrackerConfig(det_thresh=1.5)
    with pytest.raises(ValueError, match="unknown settings"):
        TrackerConfig.from_dict({"nope": 1})
    with pytest.raises(TypeError, match="track_buffer: expected an int"):
        TrackerConfig(track_buffer=3.5)  # type: ignore[arg-type]


def stored_tracks(tracker: Tracker) -> list[dict]:
    """The tracks as stored by ``to_bytes`` (arrays decoded)."""
    state = state_codec.loads(tracker.to_bytes())
    tracks = []
    for t in state["tracks"]:
        t = dict(t)
        for key in ("mean", "covariance", "embedding"):
            t[key] = state_codec.unpack_array(t[key])
        tracks.append(t)
    return tracks


def test_embedding_is_an_exponential_moving_average():
    e1, e2 = np.eye(EMB_DIM, dtype=np.float32)[:2]
    box = np.array([[100, 100, 150, 220]], np.float32)
    score = np.array([0.9], np.float32)
    tracker = Tracker()
    tracker.update(box, score, e1[None])
    tracker.update(box, score, (0.8 * e1 + 0.6 * e2)[None])  # cosine distance 0.2: matched
    (stored,) = stored_tracks(tracker)
    expected = 0.9 * e1 + 0.1 * (0.8 * e1 + 0.6 * e2)
    np.testing.assert_allclose(stored["embedding"], expected / np.linalg.norm(expected), rtol=1e-6)
    assert (stored["hits"], stored["start_frame"], stored["end_frame"], stored["state"]) == (2, 1, 2, "tracked")


def test_lost_track_keeps_its_height_while_predicted():
    rng = np.random.default_rng(13)
    emb = unit_vector(rng)
    tracker = Tracker()
    for f in range(1, 11):  # the box grows by 2 px a frame
        tracker.update(np.array([[100, 100, 150, 200 + 2 * f]], np.float32), np.array([0.9], np.float32), emb[None])
    (before,) = stored_tracks(tracker)
    assert before["mean"][7] > 0.5  # the filter learnt the height velocity
    for _ in range(10):
        tracker.update(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros((0, EMB_DIM), np.float32))
    (after,) = stored_tracks(tracker)
    assert after["state"] == "lost"
    assert after["mean"][3] == pytest.approx(before["mean"][3] + before["mean"][7])  # one step, then frozen
    assert after["mean"][0] == pytest.approx(before["mean"][0] + 10 * before["mean"][4])  # centre still moves


def test_clear_forgets_the_tracks_but_not_the_ids_or_the_frame_count():
    rng = np.random.default_rng(11)
    a = Person(unit_vector(rng), (100, 100))
    b = Person(unit_vector(rng), (300, 100))
    tracker = Tracker()
    run(tracker, [a, b], range(1, 3))
    assert tracker.num_tracks == 2 and tracker.next_track_id == 3
    tracker.clear()
    assert tracker.num_tracks == 0 and tracker.next_track_id == 3 and tracker.frame_id == 2
    out = run(tracker, [a, b], range(3, 5))
    assert out[3] == []  # new tracks after a clear are tentative, as on any frame after the first
    assert [o.track_id for o in out[4]] == [3, 4]  # confirmed on their second hit, with ids never used before
    assert tracker.frame_id == 4


def test_a_camera_jump_keeps_ids_where_the_tracks_follow_the_camera():
    """The camera pans 90 px between frames 3 and 4: every person jumps at once, beyond the Kalman gate and any
    box overlap. Told of the camera's motion (``apply_camera_motion``), the tracker keeps the ids; without it the
    same detections start new tracks."""
    rng = np.random.default_rng(7)
    people = [Person(unit_vector(rng), (100, 100)), Person(unit_vector(rng), (300, 100))]
    pan = np.array([[1.0, 0.0, -90.0], [0.0, 1.0, 0.0]])  # the image content moves 90 px left

    def run_with(follow: bool) -> list[int]:
        tracker = Tracker()
        det_rng = np.random.default_rng(0)
        for f in range(1, 4):
            tracker.update(*frame_detections(people, f, det_rng))
        if follow:
            tracker.apply_camera_motion(pan)
        for f in (4, 5):  # seen from where the camera points now
            boxes, scores, embs = frame_detections(people, f, det_rng)
            out = tracker.update(boxes - np.array([90, 0, 90, 0], dtype=np.float32), scores, embs)
        return sorted(o.track_id for o in out)

    assert run_with(follow=True) == [1, 2]
    assert run_with(follow=False) == [3, 4]  # the old tracks are lost, new ones confirmed
