"""The person prior: where a box reads the maps, the frozen module, the backbones' taps, and what the engine does
with it on real frames (the bundled model carries one)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from gsdt_core.config import BackboneType, ModelConfig, light_config, paper_config
from gsdt_core.fastpath.backbone import FastMobileNetV2
from gsdt_core.letterbox import letterbox_image
from gsdt_core.models.backbones.mobilenet import MobileNetV2Backbone
from gsdt_core.models.factory import build_model
from gsdt_core.models.person_prior import PersonPrior, box_prior
from gsdt_core.pipeline import Engine, StreamOptions, model_prior_thresh

SAMPLE = Path(__file__).resolve().parents[3] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"


def _frames(count: int) -> list[np.ndarray]:
    paths = sorted((SAMPLE / "img1").glob("*.jpg"))[:count]
    images = [cv2.imread(str(p)) for p in paths]
    assert all(img is not None for img in images)
    return images


def test_a_box_reads_the_3x3_cells_around_its_centre_at_both_strides() -> None:
    p16 = torch.zeros(1, 6, 8)  # a 128x96 input
    p32 = torch.zeros(1, 3, 4)
    p16[0, 2, 3] = 0.8  # the cell of x 48..64, y 32..48
    p32[0, 0, 3] = 0.6
    boxes = torch.tensor([[[40.0, 20.0, 60.0, 70.0],     # centre (50, 45): cell (2, 3) itself
                           [56.0, 40.0, 72.0, 56.0],     # centre (64, 48): cell (3, 4), a diagonal neighbour
                           [80.0, 60.0, 120.0, 90.0],    # centre (100, 75): cell (4, 6), two cells away
                           [100.0, 0.0, 140.0, 20.0]]])  # centre (120, 10): outside the stride-16 peak,
    #                                                       next to the stride-32 one (row 0, col 3)
    got = box_prior(p16, p32, boxes)
    assert got.shape == (1, 4)
    assert got[0].tolist() == pytest.approx([0.8, 0.8, 0.0, 0.6])
    assert box_prior(p16, p32, torch.zeros(1, 0, 4)).shape == (1, 0)
    # far outside the map: clamped to the border cells, no index error
    assert box_prior(p16, p32, torch.tensor([[[500.0, 500.0, 600.0, 700.0]]])).shape == (1, 1)


def test_the_prior_is_frozen_and_stays_in_eval_mode() -> None:
    prior = PersonPrior()
    assert not any(p.requires_grad for p in prior.parameters())
    model = build_model(light_config().replace(person_prior=True))
    model.train()
    assert model.backbone.training and model.person_prior is not None and not model.person_prior.training
    p16, p32 = prior(torch.rand(2, 96, 6, 8), torch.rand(2, 320, 3, 4))
    assert p16.shape == (2, 6, 8) and p32.shape == (2, 3, 4)
    assert float(p16.min()) >= 0.0 and float(p16.max()) <= 1.0


def test_only_the_mobilenet_backbone_takes_a_prior() -> None:
    with pytest.raises(ValueError, match="person_prior reads the MobileNetV2 encoder"):
        paper_config().replace(person_prior=True)
    assert ModelConfig(backbone=BackboneType.MOBILENET_V2, person_prior=True).person_prior
    assert "person_prior.expand16.0.weight" in build_model(light_config().replace(person_prior=True)).state_dict()
    assert not any(k.startswith("person_prior") for k in build_model(light_config()).state_dict())


def test_every_backbone_copy_hands_back_the_same_taps_as_the_original() -> None:
    torch.manual_seed(0)
    backbone = MobileNetV2Backbone(64).eval()
    x = torch.rand(1, 3, 128, 160)
    with torch.no_grad():
        out, t16, t32 = backbone.forward_with_taps(x)
        assert torch.equal(out, backbone(x))
        assert t16.shape == (1, 96, 8, 10) and t32.shape == (1, 320, 4, 5)
        fast = FastMobileNetV2(backbone, torch.float32, True, False)
        f_out, f16, f32 = fast.forward_with_taps(x)
    torch.testing.assert_close(f_out, out, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(f16, t16, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(f32, t32, atol=1e-4, rtol=1e-4)


def test_the_int8_backbone_hands_back_its_taps_dequantized_near_the_float_ones() -> None:
    engine = Engine.load(None, precision="int8")
    net = engine.network()
    image = _frames(1)[0]
    chw, _ = letterbox_image(image, 768, 576)
    x = torch.from_numpy(chw)[None]
    with torch.no_grad():
        out, t16, t32 = net.backbone.forward_with_taps(x)
        _, r16, r32 = engine.model.backbone.forward_with_taps(x)
    assert torch.equal(out, net.backbone(x))
    assert t16.dtype == torch.float32 and not t16.is_quantized
    for got, ref in ((t16, r16), (t32, r32)):
        rel = float((got - ref).norm() / ref.norm())
        assert rel < 0.15, rel


def test_the_bundled_model_carries_a_prior_and_its_threshold() -> None:
    engine = Engine.load(None, precision="fp32")
    assert engine.model.person_prior is not None
    assert engine.prior_default == model_prior_thresh(engine.config.extras) > 0
    assert engine.new_stream().options.prior_thresh == engine.prior_default
    assert engine.new_stream(StreamOptions(prior_thresh=0.0)).options.prior_thresh == 0.0


def test_a_high_prior_threshold_drops_exactly_the_detections_the_prior_does_not_support() -> None:
    engine = Engine.load(None, precision="fp32", input_size=(768, 576))
    frames = _frames(6)
    off = engine.new_stream(StreamOptions(prior_thresh=0.0))
    strict = engine.new_stream(StreamOptions(prior_thresh=0.9))
    net = engine.network()
    kept_off = kept_strict = 0
    for image in frames:
        per_off, _, _, _ = engine._detect([off], [image])
        per_strict, lbs, _, _ = engine._detect([strict], [image])
        layer = engine.model.num_layers
        sc_off, boxes, _ = per_off[layer]
        sc_strict, boxes_strict, _ = per_strict[layer]
        np.testing.assert_array_equal(boxes, boxes_strict)  # the same peaks; only their scores differ
        chw, _ = letterbox_image(image, 768, 576)
        with torch.no_grad():
            _, t16, t32 = net.backbone.forward_with_taps(torch.from_numpy(chw)[None])
            support = box_prior(*net.person_prior(t16, t32), torch.from_numpy(boxes)).numpy()[0]
        vetoed = support < 0.9
        assert np.all(sc_strict[0][vetoed] == 0.0)
        np.testing.assert_array_equal(sc_strict[0][~vetoed], sc_off[0][~vetoed])
        kept_off += int((sc_off[0] > 0.15).sum())
        kept_strict += int((sc_strict[0] > 0.15).sum())
    assert 0 < kept_strict < kept_off  # the walking people stay, the weakest-supported boxes go


def test_the_default_prior_keeps_every_track_of_the_held_out_street_frames() -> None:
    """On the street trained on, the model's false positives are parts of people, which the prior supports: the
    bundled threshold changes no track there (the model card's held-out rows, measured the same way)."""
    engine = Engine.load(None, precision="fp32", input_size=(768, 576))
    off = engine.new_stream(StreamOptions(prior_thresh=0.0))
    on = engine.new_stream()
    for image in _frames(12):
        a, b = engine.step(off, image), engine.step(on, image)
        assert [(t.track_id, t.box) for t in a.tracks] == [(t.track_id, t.box) for t in b.tracks]
        assert "person_prior" in b.timings_ms and "person_prior" not in a.timings_ms


def test_a_model_without_a_prior_refuses_a_prior_threshold() -> None:
    engine = Engine(build_model(light_config()), precision="fp32")
    assert engine.prior_default == 0.0
    assert engine.new_stream().options.prior_thresh == 0.0
    with pytest.raises(ValueError, match="this model has no person prior"):
        engine.new_stream(StreamOptions(prior_thresh=0.2))
    with pytest.raises(ValueError, match=r"prior_thresh must be in \[0, 1\]"):
        StreamOptions(prior_thresh=1.5)


def test_a_checkpoints_prior_threshold_is_checked() -> None:
    assert model_prior_thresh({}) == 0.0
    assert model_prior_thresh({"tracker": {"det_thresh": 0.2, "prior_thresh": 0.3}}) == 0.3
    for bad in (1.2, -0.1, "0.3", True):
        with pytest.raises(ValueError, match="expected a number in"):
            model_prior_thresh({"tracker": {"prior_thresh": bad}})
