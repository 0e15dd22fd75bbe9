"""CenterNet targets: a known box, the CornerNet radius, ignore regions, batching, real MOT17 frames."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from gsdt_core.training.augment import AugmentSettings, PairAugmenter, PairSource
from gsdt_core.training.datasets import MOTDataset
from gsdt_core.training.targets import (
    TargetSettings,
    build_image_targets,
    build_targets,
    gaussian_radius,
    gaussian_sigma,
)


def test_gaussian_radius_hand_computed() -> None:
    # 10 x 10 box, min_overlap 0.7: roots (20 + sqrt(400 - 4 * 30 / 1.7)) / 2 = 19.075,
    # (40 + sqrt(1600 - 480)) / 2 = 36.733, (-28 + sqrt(784 + 336)) / 2 = 2.7332; the smallest wins.
    assert gaussian_radius(10, 10, 0.7) == pytest.approx(2.7332, abs=1e-4)
    # A 40 x 100 box: (-196 + sqrt(196^2 + 4 * 2.8 * 1200)) / 2 = 15.8596.
    assert gaussian_radius(40, 100, 0.7) == pytest.approx(15.8596, abs=1e-3)
    assert gaussian_radius(0, 10) == 0.0
    assert gaussian_sigma(3) == pytest.approx(7 / 6)


def test_known_box_peak_size_offset_index() -> None:
    # Box 60 x 100 px centred at (122, 110): on the stride-4 map centre (30.5, 27.5), peak at floor = (30, 27).
    box = np.array([[92.0, 60.0, 152.0, 160.0]])
    t = build_image_targets(box, np.array([7]), np.zeros((0, 4)), (384, 256))
    hm = t["hm"][0]
    assert hm.shape == (64, 96)
    assert hm[27, 30] == 1.0
    assert np.unravel_index(np.argmax(hm), hm.shape) == (27, 30)
    assert np.count_nonzero(hm == 1.0) == 1
    assert t["ind"][0] == 27 * 96 + 30
    assert t["mask"][0] and not t["mask"][1:].any()
    np.testing.assert_allclose(t["wh"][0], [15.0, 25.0])
    np.testing.assert_allclose(t["reg"][0], [0.5, 0.5])
    assert t["ids"][0] == 7 and (t["ids"][1:] == -1).all()
    # Gaussian: radius from the feature-map box size, sigma = (2r + 1) / 6, value exp(-d^2 / 2 sigma^2).
    radius = int(gaussian_radius(25.0, 15.0, 0.7))  # (-56 + sqrt(56^2 + 4 * 2.8 * 112.5)) / 2 = 5.15
    assert radius == 5
    sigma = (2 * radius + 1) / 6
    assert hm[27, 31] == pytest.approx(math.exp(-1 / (2 * sigma**2)), rel=1e-5)
    assert hm[29, 32] == pytest.approx(math.exp(-8 / (2 * sigma**2)), rel=1e-5)
    assert hm[27, 30 + radius] > 0 and hm[27, 30 + radius + 1] == 0
    assert hm[27 - radius, 30] > 0 and hm[27 - radius - 1, 30] == 0
    assert not t["hm_ignore"].any()


def test_overlapping_people_keep_their_peaks_and_slots_cap_at_k() -> None:
    boxes = np.array([[40.0, 40.0, 80.0, 140.0], [50.0, 44.0, 90.0, 144.0], [200.0, 10.0, 220.0, 60.0]])
    t = build_image_targets(boxes, np.array([1, 2, -1]), np.zeros((0, 4)), (256, 256), TargetSettings(max_objects=2))
    hm = t["hm"][0]
    for x1, y1, x2, y2 in boxes:  # every peak is drawn, even the one beyond K
        assert hm[int((y1 + y2) / 8), int((x1 + x2) / 8)] == 1.0
    assert hm.max() == 1.0
    assert t["mask"].tolist() == [True, True]
    assert t["ids"].tolist() == [1, 2]


def test_ignore_region_marks_cells_but_not_people_inside_it() -> None:
    person = np.array([[100.0, 100.0, 120.0, 160.0]])
    ignore = np.array([[0.0, 0.0, 200.0, 200.0], [240.0, 220.0, 250.0, 250.0]])
    t = build_image_targets(person, np.array([0]), ignore, (256, 256))
    hm, ign = t["hm"][0], t["hm_ignore"][0]
    assert ign[5, 5] and ign[49, 49] and not ign[50, 50]  # cells of [0, 200) are cells 0..49
    assert ign[58, 61] and not ign[54, 61] and not ign[58, 63]  # second box: rows 55..62, cols 60..62
    assert not ign[hm > 0].any()  # the person's Gaussian keeps its loss
    assert ign[hm == 0].sum() == 50 * 50 + 8 * 3 - np.count_nonzero(hm[:50, :50])


def test_batch_layout_and_dtypes() -> None:
    boxes = [np.array([[10.0, 10.0, 50.0, 90.0]]), np.zeros((0, 4))]
    out = build_targets(boxes, [np.array([3]), np.zeros(0, np.int64)], [np.zeros((0, 4))] * 2, (128, 96))
    assert out["hm"].shape == (2, 1, 24, 32) and out["hm"].dtype == torch.float32
    assert out["hm_ignore"].shape == (2, 1, 24, 32) and out["hm_ignore"].dtype == torch.bool
    assert out["ind"].shape == (2, 256) and out["ind"].dtype == torch.int64
    assert out["mask"].dtype == torch.bool and out["mask"].sum().item() == 1
    assert out["wh"].shape == (2, 256, 2) and out["reg"].shape == (2, 256, 2)
    assert out["ids"].dtype == torch.int64 and out["ids"][0, 0] == 3 and (out["ids"][1] == -1).all()
    assert out["hm"][1].max() == 0
    with pytest.raises(ValueError, match="one id per box"):
        build_image_targets(boxes[0], np.zeros(2, np.int64), np.zeros((0, 4)), (128, 96))
    with pytest.raises(ValueError, match="multiple of down_ratio"):
        build_image_targets(boxes[0], np.zeros(1, np.int64), np.zeros((0, 4)), (130, 96))


def test_real_mot17_frame_targets(shared_data: Path) -> None:
    """MOT17-02 frame 1 letterboxed to 768x576: every kept person has a peak of 1 where ``ind`` says, and the
    low-visibility / non-pedestrian rows become ignored cells."""
    seq = MOTDataset([shared_data / "MOT17-mini" / "train" / "MOT17-02-FRCNN"]).sequences[0]
    rec = seq.frames[0]
    assert len(rec.boxes) > 5 and len(rec.ignore) > 0
    augment = PairAugmenter(AugmentSettings(output_size=(768, 576), train=False))
    pair = augment([PairSource(rec, rec)], np.random.default_rng(0))
    t = build_targets([pair.boxes], [pair.ids], [pair.ignore], (768, 576))
    n = int(t["mask"].sum())
    assert n == len(pair.boxes) == len(rec.boxes)
    flat = t["hm"][0, 0].flatten()
    assert torch.all(flat[t["ind"][0, :n]] == 1.0)
    assert t["hm_ignore"].any()
    assert not (t["hm_ignore"] & (t["hm"] > 0)).any()
    np.testing.assert_allclose(t["wh"][0, :n].numpy(), (pair.boxes[:, 2:] - pair.boxes[:, :2]) / 4, rtol=1e-5)
