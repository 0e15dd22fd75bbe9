"""A small randomly initialised engine that finds people: what the step tests of gsdt_core run on."""

from __future__ import annotations

import torch

from gsdt_core.config import light_config
from gsdt_core.pipeline import Engine


def detecting_engine(seed: int, name: str = "test-small") -> Engine:
    """The light network at 320x256 with 2 GNN layers, random weights from ``seed``, its heads turned so that it
    reports boxes the tracker keeps.

    Random heads predict boxes of size ~0; every layer's size head gets a person-like prior (8 x 16 cells, i.e.
    32 x 64 input pixels) so that detections survive the tracker's box checks. Scaled heatmap logits spread the
    scores away from the threshold, so that float noise between batch compositions (a Linear over more tracklet
    rows rounds differently) does not flip a detection."""
    cfg = light_config().replace(input_width=320, input_height=256, num_gnn_layers=2, name=name)
    engine = Engine.from_config(cfg, seed=seed)
    with torch.no_grad():
        for heads in engine.model.heads:
            heads.wh[2].bias.copy_(torch.tensor([8.0, 16.0]))
            heads.hm[2].weight.mul_(100.0)
            heads.hm[2].bias.fill_(-0.6)
    return engine
