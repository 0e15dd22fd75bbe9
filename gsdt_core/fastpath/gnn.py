"""The collapsed GNN: a GraphConv residual folded into the root weight (``ResidualGraphConv``), and the last layer's
map computed on the tracklet windows' subgraph, the rest of the frame through the layers' composed affine map
(``CollapsedGNN``)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdt_core.config import ModelConfig
from gsdt_core.models.gnn_layers import GraphConv
from gsdt_core.models.graph import BipartiteGraph
from gsdt_core.models.gsdt import GSDT, TrackletBatch
from gsdt_core.transfer import to_device


class ResidualGraphConv(nn.Module):
    """``x + GraphConv(x)`` (``ModelConfig.gnn_residual``) with the identity folded into rho1's weight: one
    matrix product over every node instead of a product and a full-map add. fp32 only (in bf16 the folded
    diagonal ``1 + w`` would lose the residual's precision). Shares the layer's rho2 and aggregation.
    """

    weight: Tensor  # buffer

    def __init__(self, conv: GraphConv) -> None:
        super().__init__()
        self.conv = conv
        root = conv.lin_root.weight.detach().float()
        self.register_buffer("weight", root + torch.eye(root.shape[0], device=root.device), persistent=False)

    def forward(self, x: Tensor, src: Tensor, dst: Tensor) -> Tensor:
        out = F.linear(x, self.weight.to(x.dtype), self.conv.lin_rel.bias.to(x.dtype))  # [N, C]
        return self.conv.add_neighbours(out, x, src, dst)


def _no_edge_affine(layer: nn.Module) -> tuple[Tensor, Tensor]:
    """``(W [C, C], b [C])`` with ``layer(x)`` = ``x W^T + b`` at a node without edges (GraphConv's rho1)."""
    if isinstance(layer, ResidualGraphConv):
        return layer.weight.detach(), layer.conv.lin_rel.bias.detach()
    if isinstance(layer, GraphConv):
        return layer.lin_root.weight.detach(), layer.lin_rel.bias.detach()
    raise TypeError(f"{type(layer).__name__} is not a GraphConv")


def _window_subgraph(graph: BipartiteGraph) -> tuple[Tensor, Tensor, Tensor]:
    """``(window [M], src [2E], dst [2E])``: the pixel nodes with edges (sorted) and the graph's directed edges
    renumbered over the subgraph of those pixels (0..M-1) then the tracklets (M..M+T-1)."""
    window = torch.unique(graph.pixel)  # [M]
    m, p, t = window.numel(), graph.num_pixels, graph.num_tracklets
    slot = torch.full((p + t,), -1, dtype=torch.long, device=window.device)
    slot[window] = torch.arange(m, device=window.device)
    slot[p:] = torch.arange(m, m + t, device=window.device)
    src, dst = graph.directed_edges()
    return window, slot[src], slot[dst]


class CollapsedGNN(GSDT):
    """A GSDT whose GNN layers are all GraphConv (residual, if any, folded in: ``ResidualGraphConv``) and whose
    inference reads the last layer only.

    A pixel outside every tracklet window has no edges, so each layer maps it by the same affine function
    ``x -> x W_l^T + b_l`` whatever the frame; and such a pixel sends nothing, so no other node depends on it.
    The last layer's map is then one affine map of those pixels (the layers' product, composed once here) and,
    for the window pixels and the tracklets, the layers run on their subgraph alone: one ``[P, C] x [C, C]``
    product over the frame instead of L, and the L layers over a few thousand rows. The same function (up to
    fp32 rounding of the composed weight); other requests (intermediate layers) take GSDT's layer-by-layer path.
    """

    far_weight: Tensor  # buffers
    far_bias: Tensor

    def __init__(self, backbone: nn.Module, gnn: nn.ModuleList, heads: nn.ModuleList, config: ModelConfig) -> None:
        super().__init__(backbone, gnn, heads, config)
        if config.gnn_residual or not len(gnn) \
                or not all(isinstance(layer, (GraphConv, ResidualGraphConv)) for layer in gnn):
            raise ValueError("CollapsedGNN needs GraphConv layers (a residual folded in: ResidualGraphConv)")
        weight = torch.eye(self.channels, dtype=torch.float64)
        bias = torch.zeros(self.channels, dtype=torch.float64)
        for layer in gnn:  # x W1^T + b1 -> (x W1^T + b1) W2^T + b2 -> ...: composed in float64, kept in fp32
            w, b = (t.double() for t in _no_edge_affine(layer))
            weight = weight @ w.t()
            bias = bias @ w.t() + b
        self.register_buffer("far_weight", weight.float().contiguous(), persistent=False)  # [C, C], x @ it
        self.register_buffer("far_bias", bias.float(), persistent=False)

    def layer_maps(self, features: Tensor, tracklets: TrackletBatch | None,
                   layers: Sequence[int], dtype: torch.dtype | None = None) -> dict[int, Tensor]:
        last = self.num_layers
        if set(layers) != {last}:
            return super().layer_maps(features, tracklets, layers, dtype)
        b, c, h, w = features.shape
        p = b * h * w
        dtype = dtype or features.dtype
        pixels = features.permute(0, 2, 3, 1).reshape(p, c)  # NHWC rows, a view when channels-last
        out = torch.addmm(self.far_bias.to(dtype), pixels.to(dtype), self.far_weight.to(dtype))  # [P, C]
        if tracklets is not None and tracklets.num:
            # The subgraph's indices on the host (data-dependent sizes: no device sync), then one copy each.
            window, sub_src, sub_dst = (to_device(i, features.device)
                                        for i in _window_subgraph(self.host_graph(features.shape, tracklets)))
            m = window.numel()
            x = torch.cat([pixels[window].to(dtype), tracklets.features.to(dtype)], dim=0)  # [M + T, C]
            for layer in self.gnn:
                x = layer(x, sub_src, sub_dst)
            out[window] = x[:m]
        return {last: out.view(b, h, w, c).permute(0, 3, 1, 2)}  # [B, C, h, w], channels-last strides
