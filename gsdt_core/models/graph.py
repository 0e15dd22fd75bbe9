"""Graph construction (paper Section III-C, "Graph Construction").

Nodes: every pixel of the current feature map of every image in the batch (potential detections), then every
tracklet (features cropped from the previous frame's map). Edges join each tracklet only to the pixels of its own
s x s window centred on its box centre on the feature map, clipped at the borders (no wrap-around); there are no
edges between two pixels or between two tracklets. Edges go both ways, so with more than one layer information
travels pixel -> tracklet -> pixel (the paper's spatial-temporal argument).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from gsdt_core.transfer import to_device


@dataclass(frozen=True)
class BipartiteGraph:
    """The batched graph over ``num_pixels + num_tracklets`` nodes (pixels first).

    Attributes:
        num_pixels: B * H * W; pixel (b, y, x) is node ``b * H * W + y * W + x``.
        num_tracklets: T; tracklet t is node ``num_pixels + t``.
        tracklet: ``[E]`` int64 tracklet index (0..T-1) of each tracklet-pixel pair.
        pixel: ``[E]`` int64 pixel node index of each pair.
    """

    num_pixels: int
    num_tracklets: int
    tracklet: Tensor
    pixel: Tensor

    @property
    def num_nodes(self) -> int:
        return self.num_pixels + self.num_tracklets

    @property
    def num_pairs(self) -> int:
        return int(self.pixel.numel())

    def to(self, device: torch.device | str) -> "BipartiteGraph":
        """The same graph with its index tensors on ``device`` (from the host: pinned, non-blocking on CUDA)."""
        return BipartiteGraph(self.num_pixels, self.num_tracklets, to_device(self.tracklet, device),
                              to_device(self.pixel, device))

    def directed_edges(self) -> tuple[Tensor, Tensor]:
        """``(src [2E], dst [2E])`` node indices: messages tracklet -> pixel, then pixel -> tracklet."""
        t_node = self.tracklet + self.num_pixels
        src = torch.cat([t_node, self.pixel])
        dst = torch.cat([self.pixel, t_node])
        return src, dst


def tracklet_centres(boxes: Tensor, down_ratio: int) -> Tensor:
    """Integer feature-map cells ``[T, 2]`` (x, y) of box centres; ``boxes [T, 4]`` x1, y1, x2, y2 input pixels."""
    cx = (boxes[:, 0] + boxes[:, 2]) * 0.5 / down_ratio
    cy = (boxes[:, 1] + boxes[:, 3]) * 0.5 / down_ratio
    return torch.stack([cx.floor(), cy.floor()], dim=1).long()


def build_graph(centres: Tensor, batch_idx: Tensor, batch: int, height: int, width: int,
                window: int) -> BipartiteGraph:
    """Edges between tracklets and the pixels of their windows.

    Args:
        centres: ``[T, 2]`` int64 (x, y) feature-map cell of each tracklet (may lie outside the map).
        batch_idx: ``[T]`` int64 image of each tracklet.
        batch, height, width: B, H, W of the feature map.
        window: s, odd side of the window.
    """
    device = centres.device
    t = centres.shape[0]
    r = window // 2
    d = torch.arange(-r, r + 1, device=device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    xs = centres[:, 0:1] + dx.reshape(1, -1)  # [T, s*s]
    ys = centres[:, 1:2] + dy.reshape(1, -1)
    inside = (xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)
    pix = batch_idx.view(-1, 1) * (height * width) + ys * width + xs
    trk = torch.arange(t, device=device).view(-1, 1).expand_as(pix)
    return BipartiteGraph(
        num_pixels=batch * height * width,
        num_tracklets=t,
        tracklet=trk[inside],
        pixel=pix[inside],
    )
