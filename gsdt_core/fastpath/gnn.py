"""The collapsed GNN: a GraphConv residual folded into the root weight (``ResidualGraphConv``), and the last layer's
map computed on the tracklet windows' subgraph, the rest of the frame through the layers' composed affine map
(``CollapsedGNN``), kept factored for the heads that read it (``AffineMap``)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdt_core.config import ModelConfig
from gsdt_core.fastpath.linear import affine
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


def _graph_conv_parts(layer: nn.Module) -> tuple[Tensor, Tensor, Tensor, bool]:
    """``(root [C, C], rel [C, C], bias [C], mean)`` of a (residual) GraphConv: ``h' = h root^T + b + a rel^T``
    with ``a`` the sum (``mean``: the mean) of the node's neighbours."""
    conv = layer.conv if isinstance(layer, ResidualGraphConv) else layer
    if not isinstance(conv, GraphConv):
        raise TypeError(f"{type(layer).__name__} is not a GraphConv")
    root, bias = _no_edge_affine(layer)
    return root, conv.lin_rel.weight.detach(), bias, conv.aggr == "mean"


DENSE_WINDOW_ENTRIES = 2**17  # T x M up to which the window matrices stay dense on the CPU (~20 tracklets)


@dataclass(frozen=True)
class _WindowGraph:
    """The windows' subgraph as two matrices: ``to_pixels`` ``[M, T]`` and ``to_tracklets`` ``[T, M]``, ones where
    tracklet t's window holds pixel ``window[m]`` (so ``to_pixels @ x_trk`` sums each pixel's tracklets and
    ``to_tracklets @ x_pix`` each tracklet's window), sparse CSR or dense (``_window_graph``); ``window`` ``[M]``
    the pixel nodes with edges (sorted); ``per_pixel`` ``[M, 1]`` / ``per_tracklet`` ``[T, 1]`` float32 neighbour
    counts (at least 1, for the mean aggregation)."""

    window: Tensor
    to_pixels: Tensor
    to_tracklets: Tensor
    per_pixel: Tensor
    per_tracklet: Tensor


def _csr_ones(rows: Tensor, cols: Tensor, shape: tuple[int, int]) -> Tensor:
    """A CSR matrix of ``shape`` with ones at the distinct ``(rows[i], cols[i])`` (int64, on the host)."""
    order = torch.argsort(rows * shape[1] + cols)  # row-major, columns sorted within a row
    crow = torch.zeros(shape[0] + 1, dtype=torch.long)
    crow[1:] = torch.cumsum(torch.bincount(rows, minlength=shape[0]), 0)
    with warnings.catch_warnings():  # "sparse CSR support is in beta": the operations used here are stable
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, cols[order], torch.ones(rows.numel()), shape)


def _window_graph(graph: BipartiteGraph, device: torch.device) -> _WindowGraph:
    """The ``_WindowGraph`` of a graph built on the host, its tensors on ``device`` (built there: no device
    sync). Why two forms: a gather and a scatter-add per layer cost ~1 ms for ~1,250 window pixels; dense
    ``[T, M]`` products are 3x faster for a few tracklets but grow as T x M (10 ms a layer for 200 tracklets),
    CSR products with the pairs (1.2 ms for 200) at a fixed cost of building them: dense up to
    ``DENSE_WINDOW_ENTRIES`` entries (and off the CPU), CSR above. ``last_map`` for 5 / 50 / 200 tracklets on a
    768x576 input, 2 cores: dense 1.6-2.0 / 10.7-12.7 / 49-51 ms, CSR 2.1-2.3 / 9.5-9.8 / 24-26 ms."""
    window, slot = torch.unique(graph.pixel, return_inverse=True)  # [M], [E]
    m, t, trk = window.numel(), graph.num_tracklets, graph.tracklet
    per_pixel = torch.bincount(slot, minlength=m).clamp_(min=1).float().unsqueeze(1)
    per_tracklet = torch.bincount(trk, minlength=t).clamp_(min=1).float().unsqueeze(1)
    if device.type == "cpu" and t * m > DENSE_WINDOW_ENTRIES:
        return _WindowGraph(window, _csr_ones(slot, trk, (m, t)), _csr_ones(trk, slot, (t, m)), per_pixel,
                            per_tracklet)
    incidence = torch.zeros((t, m))
    incidence[trk, slot] = 1.0
    window, incidence, per_pixel, per_tracklet = (to_device(x, device)
                                                  for x in (window, incidence, per_pixel, per_tracklet))
    return _WindowGraph(window, incidence.t(), incidence, per_pixel, per_tracklet)  # to_pixels: a view


@dataclass(frozen=True)
class AffineMap:
    """The last GNN layer's pixel features ``[B, C, h, w]``, factored: every pixel's row is the backbone's row
    through one affine map, ``pixels @ weight + bias``, except the ``window`` rows, which the subgraph gave.

    Attributes:
        pixels: ``[P, C]`` the backbone map's NHWC rows (P = B * h * w).
        weight, bias: ``[C, C]`` (``x @ weight``) and ``[C]``, the layers' composed map of a pixel without edges.
        window: ``[M]`` int64 rows (sorted) of the pixels with edges; ``window_rows``: ``[M, C]`` theirs.
        shape: ``(B, C, h, w)``.
    """

    pixels: Tensor
    weight: Tensor
    bias: Tensor
    window: Tensor
    window_rows: Tensor
    shape: tuple[int, int, int, int]

    def rows(self, cells: Tensor) -> Tensor:
        """The rows ``[K, C]`` of the pixels ``cells [K]`` (int64, 0..P-1)."""
        out = affine(self.pixels[cells], self.weight, self.bias)  # [K, C]
        if not self.window.numel():
            return out
        at = torch.searchsorted(self.window, cells).clamp_(max=self.window.numel() - 1)  # [K]
        inside = (self.window[at] == cells).unsqueeze(1)
        return torch.where(inside, self.window_rows[at], out)

    def dense(self) -> Tensor:
        """The map ``[B, C, h, w]`` (channels-last strides)."""
        b, c, h, w = self.shape
        out = affine(self.pixels, self.weight, self.bias)  # [P, C]
        out[self.window] = self.window_rows
        return out.view(b, h, w, c).permute(0, 3, 1, 2)


class CollapsedGNN(GSDT):
    """A GSDT whose GNN layers are all GraphConv (residual, if any, folded in: ``ResidualGraphConv``) and whose
    inference reads the last layer only.

    A pixel outside every tracklet window has no edges, so each layer maps it by the same affine function
    ``x -> x W_l^T + b_l`` whatever the frame; and such a pixel sends nothing, so no other node depends on it.
    The last layer's map is then one affine map of those pixels (the layers' product, composed once here) and,
    for the window pixels and the tracklets, the layers run on their subgraph alone: one ``[P, C] x [C, C]``
    product over the frame instead of L (or none: ``last_map`` keeps it factored for heads that fold it into
    their own first product), and the L layers over a few thousand rows. On the subgraph the messages are
    products with the tracklet-window incidence matrices (``_WindowGraph``: tracklets -> pixels and back), and
    each layer's two weights one ``[M + T, 2C] x [2C, C]`` product. The same function (up to fp32 rounding of
    the composed weight and of the sums' order); other requests (intermediate layers) take GSDT's layer-by-layer
    path.
    """

    far_weight: Tensor  # buffers
    far_bias: Tensor
    window_weight: Tensor
    window_bias: Tensor

    def __init__(self, backbone: nn.Module, gnn: nn.ModuleList, heads: nn.ModuleList, config: ModelConfig,
                 person_prior: nn.Module | None = None) -> None:
        super().__init__(backbone, gnn, heads, config, person_prior)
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
        parts = [_graph_conv_parts(layer) for layer in gnn]
        # per layer [2C, C]: [h, a] @ it = h root^T + a rel^T
        stacked = [torch.cat([root, rel], dim=1).t().float() for root, rel, _, _ in parts]
        self.register_buffer("window_weight", torch.stack(stacked).contiguous(), persistent=False)  # [L, 2C, C]
        self.register_buffer("window_bias", torch.stack([b.float() for _, _, b, _ in parts]), persistent=False)
        self.window_mean = tuple(mean for _, _, _, mean in parts)

    def last_map(self, features: Tensor, tracklets: TrackletBatch | None, dtype: torch.dtype | None = None
                 ) -> AffineMap:
        """The last layer's pixel features of ``features [B, C, h, w]`` with frame t-1's ``tracklets``, factored
        (``AffineMap``): the subgraph's layers are run, the frame's product is left to the reader."""
        b, c, h, w = features.shape
        dtype = dtype or features.dtype
        pixels = features.permute(0, 2, 3, 1).reshape(b * h * w, c).to(dtype)  # NHWC rows, a view when channels-last
        weight, bias = self.far_weight.to(dtype), self.far_bias.to(dtype)
        if tracklets is None or not tracklets.num:
            empty = torch.zeros((0,), dtype=torch.long, device=features.device)
            return AffineMap(pixels, weight, bias, empty, pixels.new_zeros((0, c)), (b, c, h, w))
        sub = _window_graph(self.host_graph(features.shape, tracklets), features.device)
        to_pixels, to_tracklets = sub.to_pixels.to(dtype), sub.to_tracklets.to(dtype)
        x_pix, x_trk = pixels[sub.window], tracklets.features.to(dtype)  # [M, C], [T, C]
        for layer_weight, layer_bias, mean in zip(self.window_weight, self.window_bias, self.window_mean,
                                                  strict=True):
            agg_pix = to_pixels @ x_trk  # [M, C] sum of each pixel's tracklets
            agg_trk = to_tracklets @ x_pix  # [T, C] sum of each tracklet's window
            if mean:
                agg_pix, agg_trk = agg_pix / sub.per_pixel.to(dtype), agg_trk / sub.per_tracklet.to(dtype)
            wl, bl = layer_weight.to(dtype), layer_bias.to(dtype)
            # addmm, not fastpath.linear: the subgraph's rows change every frame (oneDNN would prepare each shape)
            x_pix = torch.addmm(bl, torch.cat([x_pix, agg_pix], dim=1), wl)
            x_trk = torch.addmm(bl, torch.cat([x_trk, agg_trk], dim=1), wl)
        return AffineMap(pixels, weight, bias, sub.window, x_pix, (b, c, h, w))

    def layer_maps(self, features: Tensor, tracklets: TrackletBatch | None,
                   layers: Sequence[int], dtype: torch.dtype | None = None) -> dict[int, Tensor]:
        last = self.num_layers
        if set(layers) != {last}:
            return super().layer_maps(features, tracklets, layers, dtype)
        return {last: self.last_map(features, tracklets, dtype).dense()}  # [B, C, h, w], channels-last strides


def layer_features(net: GSDT, features: Tensor, tracklets: TrackletBatch | None, layers: Sequence[int],
                   dtype: torch.dtype | None = None) -> dict[int, Tensor | AffineMap]:
    """What the heads of ``layers`` read (``fastpath.detect`` takes either): the last layer of a
    ``CollapsedGNN`` factored (``AffineMap``), else ``net.layer_maps``'s ``[B, C, h, w]`` maps."""
    if isinstance(net, CollapsedGNN) and set(layers) == {net.num_layers}:
        return {net.num_layers: net.last_map(features, tracklets, dtype)}
    return dict(net.layer_maps(features, tracklets, layers, dtype))
