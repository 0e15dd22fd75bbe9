"""Decoding the heads into detections (CenterNet): sigmoid, 3x3 max-pool NMS, top-K, boxes, embeddings."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class DecodedDetections:
    """Top-K peaks of every image of a batch, best first.

    Attributes:
        scores: ``[B, K]`` float32 in [0, 1].
        boxes: ``[B, K, 4]`` float32 x1, y1, x2, y2 in network-input pixels.
        embeddings: ``[B, K, D]`` float32, L2-normalised.
    """

    scores: Tensor
    boxes: Tensor
    embeddings: Tensor


def heatmap_nms(heat: Tensor, kernel: int = 3) -> Tensor:
    """Keep only local maxima of ``heat [B, 1, h, w]`` (others set to 0)."""
    hmax = F.max_pool2d(heat, kernel, stride=1, padding=kernel // 2)
    return heat * (hmax == heat).to(heat.dtype)


def decode(out: dict[str, Tensor], k: int = 128, down_ratio: int = 4) -> DecodedDetections:
    """Top-``k`` detections from one layer's heads (``hm [B,1,h,w]`` logits, ``wh``, ``reg``, ``id``).

    Box of a peak at cell (x, y): centre ``(x + reg_x, y + reg_y)``, size ``(wh_w, wh_h)``, both times the stride.
    Runs in float32 whatever the heads' dtype (decoding and association keep full precision).
    """
    heat = heatmap_nms(torch.sigmoid(out["hm"].float()))
    b, _, h, w = heat.shape
    k = min(k, h * w)
    scores, inds = heat.view(b, -1).topk(k, dim=1)  # [B, K]
    ys = (inds // w).float()
    xs = (inds % w).float()

    def at(name: str) -> Tensor:
        # Gather the K peaks first, then cast: a cast of the whole map (e.g. a 512-channel id map) is not needed.
        src = out[name]
        c = src.shape[1]
        if src.dim() == 4 and src.is_contiguous(memory_format=torch.channels_last) and not src.is_contiguous():
            rows = src.permute(0, 2, 3, 1).reshape(b, -1, c)  # a view of the channels-last map: [B, h*w, C]
            return rows.gather(1, inds.unsqueeze(2).expand(b, k, c)).float()  # [B, K, C]
        t = src.reshape(b, c, -1)
        return t.gather(2, inds.unsqueeze(1).expand(b, c, k)).permute(0, 2, 1).float()  # [B, K, C]

    reg, wh = at("reg"), at("wh")
    cx, cy = xs + reg[..., 0], ys + reg[..., 1]
    half_w, half_h = wh[..., 0] / 2, wh[..., 1] / 2
    boxes = torch.stack([cx - half_w, cy - half_h, cx + half_w, cy + half_h], dim=-1) * down_ratio
    emb = F.normalize(at("id"), dim=-1)
    return DecodedDetections(scores=scores, boxes=boxes, embeddings=emb)
