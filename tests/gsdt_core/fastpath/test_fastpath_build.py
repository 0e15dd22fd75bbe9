"""The fused inference copy (gsdt_core.fastpath.build) computes the reference network's function in fp32, stays
close to it in bf16, needs no device value in a step, and letterbox_into gives the reference input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gsdt_core.config import light_config, paper_config
from gsdt_core.fastpath import CollapsedGNN, build_inference_net, detect, letterbox_into
from gsdt_core.letterbox import letterbox_image, prepare_frame
from gsdt_core.models.deform_conv import ModulatedDeformConv2d
from gsdt_core.models.factory import build_model
from gsdt_core.models.gsdt import TrackletBatch
from gsdt_core.precision import Precision, cpu_has_fast_bf16, resolve_precision


def _perturb_batchnorms(model: torch.nn.Module) -> None:
    """Non-trivial BN statistics and DCN offsets, so that folding and deformable sampling are really exercised."""
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.bias.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)
            if isinstance(m, ModulatedDeformConv2d):
                m.conv_offset_mask.weight.normal_(0.0, 0.02, generator=g)
                m.conv_offset_mask.bias.normal_(0.0, 0.5, generator=g)


@pytest.mark.parametrize("config", [
    light_config().replace(input_width=160, input_height=128, name="t-light"),
    paper_config().replace(input_width=128, input_height=96, num_gnn_layers=2, head_conv=32, emb_dim=16,
                           name="t-paper"),
], ids=["mobilenet", "dla34-dcn"])
def test_fused_fp32_network_equals_the_reference(config, frames: list[np.ndarray]) -> None:
    torch.manual_seed(0)
    model = build_model(config).eval()
    _perturb_batchnorms(model)
    net = build_inference_net(model, resolve_precision("fp32", torch.device("cpu")))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.backbone.modules())
    chw, _ = letterbox_image(frames[0], config.input_width, config.input_height)
    x = torch.from_numpy(chw)[None]
    boxes = torch.tensor([[30.0, 20.0, 60.0, 90.0], [80.0, 10.0, 110.0, 70.0]])
    tracklets = TrackletBatch(torch.randn(2, model.channels), boxes, torch.zeros(2, dtype=torch.long))
    with torch.inference_mode():
        ref = model(x, tracklets)
        got = net.forward_features(net.backbone(x.contiguous(memory_format=torch.channels_last)), tracklets)
    torch.testing.assert_close(got.features, ref.features, atol=2e-4, rtol=1e-3)
    assert set(got.layers) == set(ref.layers)
    for layer in ref.layers:
        for name, value in ref.layers[layer].items():
            torch.testing.assert_close(got.layers[layer][name], value, atol=5e-4, rtol=1e-3,
                                       msg=lambda m, layer=layer, name=name: f"layer {layer} {name}: {m}")


@pytest.mark.parametrize("config", [
    light_config().replace(input_width=160, input_height=128, name="t-light"),
    paper_config().replace(input_width=128, input_height=96, num_gnn_layers=1, head_conv=32, emb_dim=16,
                           name="t-paper"),
], ids=["mobilenet", "dla34-dcn"])
@pytest.mark.skipif(not cpu_has_fast_bf16(), reason="this CPU has no oneDNN bf16 convolutions (AVX-512 "
                    "BW/VL/DQ, AMX or AVX-NE-CONVERT): bf16 is refused here")
def test_bf16_network_stays_close_to_fp32(config, frames: list[np.ndarray]) -> None:
    torch.manual_seed(0)
    model = build_model(config).eval()
    _perturb_batchnorms(model)
    net = build_inference_net(model, resolve_precision("bf16", torch.device("cpu")))
    chw, _ = letterbox_image(frames[0], config.input_width, config.input_height)
    x = torch.from_numpy(chw)[None]
    with torch.inference_mode():
        ref = model(x, None, head_layers=[config.num_gnn_layers])
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = net(x.contiguous(memory_format=torch.channels_last), None, head_layers=[config.num_gnn_layers])
    assert got.features.dtype == torch.bfloat16
    outs = got.layers[config.num_gnn_layers]
    assert outs["hm"].dtype == outs["wh"].dtype == outs["reg"].dtype == torch.float32  # small heads in fp32
    for name, value in ref.layers[config.num_gnn_layers].items():
        err = (outs[name].float() - value).abs().max().item()
        scale = value.abs().max().item()
        assert err <= 0.03 * scale + 1e-4, f"{name}: max error {err} for values up to {scale}"


def test_letterbox_into_gives_the_reference_values(frames: list[np.ndarray]) -> None:
    for image, (tw, th) in ((frames[0], (320, 256)), (frames[1][:300, :200].copy(), (256, 256)),
                            (frames[2], (640, 480))):
        chw, lb = letterbox_image(image, tw, th)
        out = np.empty((th, tw, 3), dtype=np.float32)
        lb2 = letterbox_into(image, out)
        assert lb2 == lb
        np.testing.assert_array_equal(out.transpose(2, 0, 1), chw)
        # resized ahead (on a decode thread), padded and scaled in the step: the same input
        out2 = np.full_like(out, np.nan)
        assert letterbox_into(prepare_frame(image, tw, th), out2) == lb
        np.testing.assert_array_equal(out2, out)
    # prepared for a size its stream has since left (input_size "auto"): prepared again from the frame itself
    stale, fresh = np.empty((480, 640, 3), dtype=np.float32), np.empty((480, 640, 3), dtype=np.float32)
    assert letterbox_into(prepare_frame(frames[0], 320, 256), stale) == letterbox_into(frames[0], fresh)
    np.testing.assert_array_equal(stale, fresh)
    with pytest.raises(ValueError, match="prepared for a 320x256 input, the network takes 640x480"):
        letterbox_into(dataclasses.replace(prepare_frame(frames[0], 320, 256), original=None),
                       np.empty((480, 640, 3), dtype=np.float32))


@pytest.mark.parametrize("precision", ["fp32", "bf16"], ids=["collapsed-gnn", "layer-by-layer"])
@pytest.mark.parametrize("config", [
    light_config().replace(input_width=160, input_height=128, name="t-light"),
    paper_config().replace(input_width=128, input_height=96, num_gnn_layers=2, head_conv=32, emb_dim=16,
                           name="t-paper"),
], ids=["mobilenet", "dla34-dcn"])
def test_the_device_part_of_a_step_needs_no_value_from_the_device(config, precision: str) -> None:
    """What a step runs on the model's device -- backbone, graph + GNN with tracklets, heads and peak decoding,
    the tracklet crops for the next frame -- depends on the host's data only for its shapes: it runs on the
    meta device, where every operation that must read device values to go on (``.item()``, ``nonzero``,
    boolean masks, ``unique``, ``bincount``: each a device-to-host sync on a GPU) raises. The graph and RoIAlign's
    sampling grid are laid out on the host from the tracklet boxes, which the tracker keeps there."""
    torch.manual_seed(0)
    model = build_model(config).eval()
    # the precision as resolve_precision makes it, without its check of this CPU (nothing runs on it here)
    chosen = Precision("bf16", torch.bfloat16, channels_last=True) if precision == "bf16" \
        else resolve_precision(precision, torch.device("cpu"))
    net = build_inference_net(model, chosen).to("meta")
    assert isinstance(net, CollapsedGNN) == (precision == "fp32")
    meta = torch.device("meta")
    c, layer = model.channels, config.num_gnn_layers
    boxes = torch.tensor([[10.0, 8.0, 40.0, 70.0], [-20.0, 30.0, 12.0, 90.0], [90.0, 40.0, 150.0, 126.0]])
    index = torch.tensor([0, 0, 1])  # host tensors, as the pipeline hands them over
    tracklets = TrackletBatch(torch.empty(3, c, device=meta), boxes, index)
    with torch.inference_mode():
        features = net.backbone(torch.empty(2, 3, config.input_height, config.input_width, device=meta))
        maps = net.layer_maps(features, tracklets, [layer], dtype=torch.float32)
        dets = detect(net.heads[layer], maps[layer], 20, config.down_ratio)
        crops = net.crop_tracklets(features, boxes, index)
    h, w = config.input_height // config.down_ratio, config.input_width // config.down_ratio
    assert features.device == meta and tuple(features.shape) == (2, c, h, w)
    assert dets.scores.device == meta and tuple(dets.scores.shape) == (2, 20)
    assert tuple(dets.boxes.shape) == (2, 20, 4) and tuple(dets.embeddings.shape) == (2, 20, config.emb_dim)
    assert crops.device == meta and tuple(crops.shape) == (3, c)
    # and the checks bite: a data-dependent operation on the device does raise here
    with pytest.raises((NotImplementedError, RuntimeError)):
        torch.unique(dets.scores)
