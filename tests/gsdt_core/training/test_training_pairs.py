"""Training pairs: frames and boxes stay in sync under augmentation (painted real frames), letterbox padding,
tracklet simulation, determinism and batching on real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gsdt_core.training.augment import AugmentSettings, PairAugmenter, PairSource
from gsdt_core.training.collate import PairCollator
from gsdt_core.training.datasets import ConcatTrackingDataset, FrameRange, MOTDataset, find_mot_sequences
from gsdt_core.training.pairs import PairDataset, PairSettings, simulate_tracklets

GEOMETRY_ONLY = dict(colour_prob=0.0, blur_prob=0.0, jpeg_prob=0.0)
NO_NOISE = PairSettings(max_frame_gap=2, jitter_scale=0.0, jitter_shift=0.0, drop_prob=0.0, spurious_max=0)


def _magenta(image: torch.Tensor) -> np.ndarray:
    """``[3, H, W]`` RGB -> ``[H, W] bool`` pixels that are the painted magenta."""
    r, g, b = image.numpy()
    return (r > 0.8) & (g < 0.25) & (b > 0.8)


def _region(shape: tuple[int, int], box: np.ndarray, grow: float) -> np.ndarray:
    """Pixels whose centres lie inside ``box`` grown by ``grow`` pixels on each side."""
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    x1, y1, x2, y2 = box
    return (xs > x1 - grow) & (xs < x2 + grow) & (ys > y1 - grow) & (ys < y2 + grow)


def _assert_box_is_painted(image: torch.Tensor, box: np.ndarray, check_outside: bool = True) -> None:
    paint = _magenta(image)
    inner = _region(paint.shape, box, -1.0)
    assert inner.sum() >= 4, f"box {box} too small to check"
    assert paint[inner].mean() > 0.97, f"box {box}: only {paint[inner].mean():.2f} of its inside is painted"
    if check_outside:
        ring = _region(paint.shape, box, 3.0) & ~_region(paint.shape, box, 1.0)
        assert paint[ring].mean() < 0.03, f"box {box}: paint leaks {paint[ring].mean():.2f} outside it"


def test_pair_frames_and_boxes_stay_in_sync(painted_sequence: Path) -> None:
    ds = PairDataset(
        MOTDataset([painted_sequence]),
        PairAugmenter(AugmentSettings(output_size=(256, 224), **GEOMETRY_ONLY)),
        NO_NOISE,
        seed=3,
    )
    flips = 0
    for epoch in range(4):
        ds.set_epoch(epoch)
        for item in range(len(ds)):
            pair = ds[item]
            assert len(pair.boxes) == 1 and len(pair.prev_boxes) == 1
            _assert_box_is_painted(pair.image, pair.boxes[0])
            _assert_box_is_painted(pair.prev_image, pair.prev_boxes[0])
            h = pair.boxes[0, 3] - pair.boxes[0, 1]
            assert 40 - 1e-3 <= h <= 150 + 1e-3  # the median (only) person is rescaled to 40..150 px
            # The painted box moves right between frames: after a flip it moves left.
            dx = (pair.boxes[0, 0] - pair.prev_boxes[0, 0]) * (1 if item else -1)
            flips += dx < 0
    assert 0 < flips < 4 * len(ds)  # both orientations were drawn


def test_aspect_jitter_draws_people_wider_or_narrower_with_boxes_in_sync(painted_sequence: Path) -> None:
    ds = PairDataset(
        MOTDataset([painted_sequence]),
        PairAugmenter(AugmentSettings(output_size=(320, 288), aspect_range=(0.7, 1.4), **GEOMETRY_ONLY)),
        NO_NOISE,
        seed=5,
    )
    recorded = 60 / 160  # the painted boxes' width / height (the fixture's)
    factors = []
    for epoch in range(4):
        ds.set_epoch(epoch)
        for item in range(len(ds)):
            pair = ds[item]
            _assert_box_is_painted(pair.image, pair.boxes[0])
            _assert_box_is_painted(pair.prev_image, pair.prev_boxes[0])
            inside = [bool(b[0] > 0.5 and b[1] > 0.5 and b[2] < 319.5 and b[3] < 287.5)  # not cut by the crop
                      for b in (pair.boxes[0], pair.prev_boxes[0])]
            if not all(inside):
                continue
            (x1, y1, x2, y2), (px1, py1, px2, py2) = pair.boxes[0], pair.prev_boxes[0]
            assert 40 - 1e-3 <= y2 - y1 <= 150 + 1e-3  # heights as without the jitter
            factors.append(float((x2 - x1) / (y2 - y1)) / recorded)
            assert abs(float((px2 - px1) / (py2 - py1)) / recorded - factors[-1]) < 1e-4  # both frames, one map
    assert len(factors) >= 8
    assert min(factors) >= 0.7 - 1e-4 and max(factors) <= 1.4 + 1e-4
    assert min(factors) < 0.9 and max(factors) > 1.1  # drawn across the range, not fixed
    plain = PairAugmenter(AugmentSettings(output_size=(320, 288), **GEOMETRY_ONLY))
    box = np.array([[200.0, 100.0, 260.0, 260.0]])
    for seed in range(5):  # the default keeps the recorded aspect ratio
        plan = plain.plan(box, (640, 480), (320, 288), np.random.default_rng(seed))
        out = plan.apply_boxes(box)[0]
        assert plan.aspect == 1.0
        assert abs(float((out[2] - out[0]) / (out[3] - out[1])) - recorded) < 1e-6
    with pytest.raises(ValueError, match="aspect_range must satisfy 0 < low <= high"):
        AugmentSettings(aspect_range=(1.2, 0.8))


def test_mosaic_tiles_keep_their_own_tracklets(painted_sequence: Path) -> None:
    ds = PairDataset(
        MOTDataset([painted_sequence]),
        PairAugmenter(AugmentSettings(output_size=(320, 320), mosaic_prob=1.0, **GEOMETRY_ONLY)),
        NO_NOISE,
        seed=5,
    )
    counts = []
    for item in range(len(ds)):
        pair = ds[item]
        counts.append(len(pair.boxes))
        assert len(pair.boxes) <= 4 and len(pair.prev_boxes) <= 4
        for box in pair.boxes:
            _assert_box_is_painted(pair.image, box, check_outside=False)
        for box in pair.prev_boxes:
            _assert_box_is_painted(pair.prev_image, box, check_outside=False)
        assert (pair.boxes[:, [0, 2]] <= 320).all() and (pair.boxes >= 0).all()
    assert max(counts) >= 2


def test_letterbox_without_training_augmentation(shared_data: Path) -> None:
    rec = MOTDataset([shared_data / "TUD-Stadtmitte"], keep=FrameRange(1, 2)).sequences[0].frames[0]
    aug = PairAugmenter(AugmentSettings(output_size=(256, 256), train=False))
    pair = aug([PairSource(rec, rec)], np.random.default_rng(0))
    # 640x480 fits as 256x192, centred: 32 rows of padding above and below, exactly 0.5.
    assert torch.all(pair.image[:, :32] == 0.5) and torch.all(pair.image[:, 224:] == 0.5)
    assert pair.image[:, 33:223].std() > 0.1
    np.testing.assert_allclose(pair.boxes, rec.boxes * 0.4 + np.array([0, 32, 0, 32]), atol=1e-4)
    assert pair.image.dtype == torch.float32 and pair.image.shape == (3, 256, 256)
    assert 0.0 <= pair.image.min() and pair.image.max() <= 1.0


def test_simulated_tracklets() -> None:
    rng = np.random.default_rng(0)
    boxes = np.array([[100, 100, 140, 200], [300, 50, 330, 130], [10, 10, 40, 90]], dtype=np.float32)
    ids = np.array([4, 5, 6])
    same, same_ids = simulate_tracklets(boxes, ids, (640, 480), NO_NOISE, rng)
    np.testing.assert_array_equal(same, boxes)
    np.testing.assert_array_equal(same_ids, ids)
    only_spurious = PairSettings(drop_prob=1.0, spurious_max=3)
    n_spurious = [len(simulate_tracklets(boxes, ids, (640, 480), only_spurious, rng)[0]) for _ in range(50)]
    assert set(n_spurious) <= {0, 1, 2, 3} and len(set(n_spurious)) > 1
    noisy = PairSettings(jitter_scale=0.1, jitter_shift=0.1, drop_prob=0.3, spurious_max=2)
    dropped = spurious = 0
    for _ in range(100):
        t, t_ids = simulate_tracklets(boxes, ids, (640, 480), noisy, rng)
        assert (t[:, [0, 2]] >= 0).all() and (t[:, [0, 2]] <= 640).all() and (t[:, [1, 3]] <= 480).all()
        spurious += int((t_ids == -1).sum())
        dropped += 3 - int((t_ids >= 0).sum())
        for box, i in zip(t[t_ids >= 0], t_ids[t_ids >= 0], strict=True):
            gt = boxes[list(ids).index(i)]
            inter = np.prod(np.clip(np.minimum(box[2:], gt[2:]) - np.maximum(box[:2], gt[:2]), 0, None))
            union = np.prod(box[2:] - box[:2]) + np.prod(gt[2:] - gt[:2]) - inter
            assert inter / union > 0.3
    assert 45 <= dropped <= 135 and 50 <= spurious <= 150  # expected 90 and 100


def test_real_pairs_are_deterministic_and_batch(shared_data: Path) -> None:
    tud = MOTDataset([shared_data / "TUD-Stadtmitte"], keep=FrameRange(1, 20), name="tud")
    mot = MOTDataset(find_mot_sequences(shared_data / "MOT17-mini"), name="mot17")
    ds = PairDataset(
        ConcatTrackingDataset([tud, mot]), PairAugmenter(AugmentSettings(mosaic_prob=0.5)), PairSettings(), seed=7
    )
    assert ds.num_identities == tud.num_identities + mot.num_identities
    assert len(ds) == 20 + 39
    rng = np.random.default_rng(1)
    for item in range(len(ds)):
        src = ds.pair_source(item, rng)
        assert src.prev.image_path.parent == src.cur.image_path.parent
        assert 1 <= abs(src.prev.frame - src.cur.frame) <= 3
    picks = [3, 25, 40, 58]
    a = [ds[i] for i in picks]
    b = [ds[i] for i in picks]
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x.image, y.image) and torch.equal(x.prev_image, y.prev_image)
        np.testing.assert_array_equal(x.prev_boxes, y.prev_boxes)
    ds.set_epoch(1)
    assert not torch.equal(ds[picks[0]].image, a[0].image)
    batch = PairCollator()(a)
    assert batch["image"].shape == (4, 3, 384, 384) and batch["prev_image"].shape == (4, 3, 384, 384)
    assert batch["hm"].shape == (4, 1, 96, 96)
    assert [len(t) for t in batch["prev_boxes"]] == [len(x.prev_boxes) for x in a]
    assert all(t.dtype == torch.float32 and t.shape[1] == 4 for t in batch["prev_boxes"])
    assert batch["mask"].sum().item() == sum(len(x.boxes) for x in a) > 0
    known = batch["ids"][batch["mask"]]
    assert ((known >= 0) & (known < ds.num_identities)).all()
    # Tracklet identities refer to the people of frame t where they are still there.
    for x in a:
        assert set(x.prev_ids[x.prev_ids >= 0].tolist()) & set(x.ids.tolist()) or len(x.ids) == 0


def test_augmenter_rejects_wrong_tile_count(shared_data: Path) -> None:
    rec = MOTDataset([shared_data / "TUD-Stadtmitte"], keep=FrameRange(1, 1)).sequences[0].frames[0]
    with pytest.raises(ValueError, match="expects 1 pair or 4"):
        PairAugmenter()([PairSource(rec, rec)] * 2, np.random.default_rng(0))


def _central(box: np.ndarray, fraction: float) -> np.ndarray:
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    hw, hh = fraction * (box[2] - box[0]) / 2, fraction * (box[3] - box[1]) / 2
    return np.array([cx - hw, cy - hh, cx + hw, cy + hh])


def test_copy_paste_adds_small_people_to_both_frames_in_sync(painted_sequence: Path) -> None:
    ds = PairDataset(
        MOTDataset([painted_sequence]),
        PairAugmenter(AugmentSettings(output_size=(320, 320), paste_prob=1.0, paste_count=(2, 2),
                                      paste_height_range=(16.0, 40.0), **GEOMETRY_ONLY)),
        NO_NOISE,
        seed=11,
    )
    pasted = 0
    for epoch in range(3):
        ds.set_epoch(epoch)
        for item in range(len(ds)):
            pair = ds[item]
            src, src_prev = pair.boxes[pair.ids >= 0], pair.prev_boxes[pair.prev_ids >= 0]
            assert len(src) == 1 and len(src_prev) == 1
            _assert_box_is_painted(pair.image, src[0], check_outside=False)
            copies, copies_prev = pair.boxes[pair.ids < 0], pair.prev_boxes[pair.prev_ids < 0]
            assert len(copies) == len(copies_prev) <= 2
            for box, box_prev in zip(copies, copies_prev, strict=True):
                pasted += 1
                h = box[3] - box[1]
                assert 16 - 1e-3 <= h <= min(40, src[0, 3] - src[0, 1]) + 1e-3
                f = h / (src[0, 3] - src[0, 1])
                # the copy moves like its source, scaled by the copy's size
                np.testing.assert_allclose(box[:2] - box_prev[:2], f * (src[0, :2] - src_prev[0, :2]), atol=1e-3)
                assert not (box[0] < src[0, 2] and src[0, 0] < box[2] and box[1] < src[0, 3] and src[0, 1] < box[3])
                _assert_box_is_painted(pair.image, _central(box, 0.5), check_outside=False)
                _assert_box_is_painted(pair.prev_image, _central(box_prev, 0.5), check_outside=False)
    assert pasted >= 4
