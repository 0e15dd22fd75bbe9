"""The rewritten backbones (gsdt_core.fastpath.backbone)."""

from __future__ import annotations

import torch

from gsdt_core.config import light_config
from gsdt_core.fastpath import build_inference_net
from gsdt_core.models.factory import build_model
from gsdt_core.precision import resolve_precision


def test_mobilenet_input_normalisation_on_the_hwc_batch_buffer_is_exact() -> None:
    # The pipeline hands the backbone a channels-last view of its [B, H, W, 3] letterbox buffer; the fast path
    # normalises it row by row with tiled mean/std: bit for bit the reference's (x - mean) / std.
    model = build_model(light_config().replace(input_width=160, input_height=128)).eval()
    net = build_inference_net(model, resolve_precision("fp32", torch.device("cpu")))
    hwc = torch.rand(2, 128, 160, 3)
    expected = (hwc.permute(0, 3, 1, 2) - model.backbone.mean) / model.backbone.std
    for x in (hwc.permute(0, 3, 1, 2), hwc.permute(0, 3, 1, 2).contiguous()):
        got = net.backbone._normalize(x)
        assert torch.equal(got, expected)
        assert got.is_contiguous(memory_format=torch.channels_last)
