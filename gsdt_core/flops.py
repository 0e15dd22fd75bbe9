"""Parameter and FLOP counts of a network at a given input size."""

from __future__ import annotations

from typing import cast

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from gsdt_core.models.gsdt import GSDT, TrackletBatch
from gsdt_core.models.heads import HeadSet


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_flops(model: GSDT, width: int, height: int, num_tracklets: int = 0,
                head_layers: list[int] | None = None, sparse_heads_k: int | None = None) -> int:
    """FLOPs (multiply and add counted apart) of one inference forward on one ``width x height`` frame.

    Counted by PyTorch's operator-level counter (convolutions, matrix products), so the plain-PyTorch
    deformable convolutions and the GNN's linear layers are included; element-wise work is not.
    ``sparse_heads_k``: count the heads as the inference fast path runs them (``FusedHeadSet.detect``): the
    heatmap head on the whole map, the box-size, offset and identity heads on that many peak cells only.
    """
    device = next(model.parameters()).device
    x = torch.zeros(1, 3, height, width, device=device)
    tracklets = None
    if num_tracklets:
        boxes = torch.tensor([[width * 0.4, height * 0.3, width * 0.5, height * 0.7]] * num_tracklets,
                             device=device)
        tracklets = TrackletBatch(torch.zeros(num_tracklets, model.channels, device=device), boxes,
                                  torch.zeros(num_tracklets, dtype=torch.long, device=device))
    layers = [model.num_layers] if head_layers is None else head_layers
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        maps = model.layer_maps(model.backbone(x), tracklets, layers)
        for layer, fmap in maps.items():
            heads = cast(HeadSet, model.heads[layer])
            if sparse_heads_k is None:
                heads(fmap)
            else:
                heads.hm(fmap)
    total = int(counter.get_total_flops())
    if sparse_heads_k is not None:
        cells = min(sparse_heads_k, maps[layers[0]].shape[-1] * maps[layers[0]].shape[-2]) if maps else 0
        for layer in maps:
            for name in ("wh", "reg", "id"):
                head = getattr(model.heads[layer], name)
                first, last = head[0], head[2]
                per_cell = first.weight.numel() + last.weight.numel()  # multiply-adds at one cell
                total += 2 * cells * per_cell
    return total
