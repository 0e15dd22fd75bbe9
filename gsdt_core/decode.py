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


def window_max(heat: Tensor, kernel: int = 3) -> Tensor:
    """The maximum of every ``kernel x kernel`` window (odd ``kernel``, centred, -inf beyond the border) of
    ``heat [..., h, w]``: ``F.max_pool2d(heat, kernel, 1, kernel // 2)``, as a row pass then a column pass of
    elementwise maxima (exact; about 15x faster on the CPU than max_pool2d on a one-channel map)."""
    r = kernel // 2
    if r == 0:
        return heat
    padded = F.pad(heat, (r, r, r, r), value=float("-inf"))
    h, w = heat.shape[-2:]
    rows = padded[..., :, 0:w]
    for i in range(1, kernel):
        rows = torch.maximum(rows, padded[..., :, i:i + w])  # [..., h + 2r, w]
    out = rows[..., 0:h, :]
    for i in range(1, kernel):
        out = torch.maximum(out, rows[..., i:i + h, :])
    return out


def heatmap_nms(heat: Tensor, kernel: int = 3) -> Tensor:
    """Keep only local maxima of ``heat [B, 1, h, w]`` (others set to 0)."""
    hmax = window_max(heat, kernel)
    return heat * (hmax == heat).to(heat.dtype)


def top_peaks(hm_logits: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Scores ``[B, K]`` (float32, best first) and flat cell indices ``[B, K]`` (``y * w + x``) of the top-``k``
    local maxima of the heatmap logits ``hm_logits [B, 1, h, w]`` (sigmoid, 3x3 max-pool NMS, top-K)."""
    heat = heatmap_nms(torch.sigmoid(hm_logits.float()))
    b, _, h, w = heat.shape
    return heat.view(b, -1).topk(min(k, h * w), dim=1)


def assemble(scores: Tensor, inds: Tensor, width: int, reg: Tensor, wh: Tensor, emb: Tensor,
             down_ratio: int = 4) -> DecodedDetections:
    """Detections from the peaks ``inds [B, K]`` of a ``width``-wide map and the heads read at them
    (``reg``, ``wh`` ``[B, K, 2]``, ``emb`` ``[B, K, D]``, any float dtype).

    Box of a peak at cell (x, y): centre ``(x + reg_x, y + reg_y)``, size ``(wh_w, wh_h)``, both times the stride.
    """
    ys = (inds // width).float()
    xs = (inds % width).float()
    reg, wh = reg.float(), wh.float()
    cx, cy = xs + reg[..., 0], ys + reg[..., 1]
    half_w, half_h = wh[..., 0] / 2, wh[..., 1] / 2
    boxes = torch.stack([cx - half_w, cy - half_h, cx + half_w, cy + half_h], dim=-1) * down_ratio
    return DecodedDetections(scores=scores, boxes=boxes, embeddings=F.normalize(emb.float(), dim=-1))


def gather_cells(fmap: Tensor, inds: Tensor) -> Tensor:
    """``fmap [B, C, h, w]`` read at the flat cells ``inds [B, K]`` -> ``[B, K, C]`` (in ``fmap``'s dtype)."""
    b, c = fmap.shape[:2]
    k = inds.shape[1]
    if fmap.is_contiguous(memory_format=torch.channels_last) and not fmap.is_contiguous():
        rows = fmap.permute(0, 2, 3, 1).reshape(b, -1, c)  # a view of the channels-last map: [B, h*w, C]
        return rows.gather(1, inds.unsqueeze(2).expand(b, k, c))
    return fmap.reshape(b, c, -1).gather(2, inds.unsqueeze(1).expand(b, c, k)).permute(0, 2, 1)


def decode(out: dict[str, Tensor], k: int = 128, down_ratio: int = 4) -> DecodedDetections:
    """Top-``k`` detections from one layer's dense heads (``hm [B,1,h,w]`` logits, ``wh``, ``reg``, ``id``).

    Runs in float32 whatever the heads' dtype (decoding and association keep full precision); the K peaks are
    gathered before the cast (a cast of the whole map, e.g. a 512-channel id map, is not needed).
    """
    scores, inds = top_peaks(out["hm"], k)
    width = out["hm"].shape[-1]
    return assemble(scores, inds, width, gather_cells(out["reg"], inds), gather_cells(out["wh"], inds),
                    gather_cells(out["id"], inds), down_ratio)
