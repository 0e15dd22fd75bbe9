"""GNN layers of the paper's ablation (Section V), over the tracklet-pixel graph of ``graph.py``.

Each layer maps node features ``x [N, C]`` with directed edges ``src, dst [E]`` (messages flow src -> dst) to
``[N, C]``. Parameter names follow the PyTorch Geometric layers the released code used, so its checkpoints load;
the arithmetic is written here with ``index_add_`` / ``scatter_reduce_``, no Python loop over nodes or edges.

A node without edges (a pixel outside every tracklet window) keeps only its own term: ``rho1(h_i)`` for
GraphConv, itself for AGNNConv, its self-loop message for EdgeConv / GAT / GCN.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdt_core.config import GNNType


def _scatter_sum(values: Tensor, index: Tensor, size: int) -> Tensor:
    """Sum rows of ``values [E, ...]`` into ``[size, ...]`` at ``index [E]``."""
    out = values.new_zeros((size, *values.shape[1:]))
    return out.index_add_(0, index, values)


def _scatter_softmax_with_self(edge_logits: Tensor, self_logits: Tensor, dst: Tensor,
                               size: int) -> tuple[Tensor, Tensor]:
    """Softmax over each node's incoming edges plus its self loop.

    Args:
        edge_logits: ``[E, H]`` one logit per edge and head.
        self_logits: ``[N, H]`` the self-loop logit of each node.
    Returns:
        ``(edge_weights [E, H], self_weights [N, H])`` in float32, summing to 1 per node and head.
    """
    edge_logits = edge_logits.float()
    self_logits = self_logits.float()
    m = self_logits.clone()
    idx = dst.view(-1, 1).expand_as(edge_logits)
    m.scatter_reduce_(0, idx, edge_logits, reduce="amax", include_self=True)
    e = torch.exp(edge_logits - m[dst])
    s = torch.exp(self_logits - m)
    denom = s + _scatter_sum(e, dst, size)
    return e / denom[dst], s / denom


class GraphConv(nn.Module):
    """Eq. 7 of the paper: ``h_i' = rho1(h_i) + sum_{j in N(i)} rho2(h_j)`` (Morris et al., sum aggregation).

    ``rho1`` is ``lin_root`` plus the bias of ``lin_rel``; ``rho2`` is ``lin_rel``'s weight, applied once to the
    summed neighbours (linear, so the same as summing ``rho2(h_j)``).

    ``aggr="mean"`` (PyG's ``GraphConv(aggr="mean")``, same parameters) divides the sum by the node's number of
    neighbours. Why it exists: a tracklet node sums its s x s = 225 window pixels, so after one layer its
    feature is ~225x larger than a pixel's; with L >= 2 the next layer passes that to the pixels and, trained
    briefly from scratch, the layer-2 heatmap loss never fell (measured: it stayed at ~9 while L = 1 reached 0.7).
    """

    def __init__(self, channels: int, aggr: str = "add") -> None:
        super().__init__()
        if aggr not in ("add", "mean"):
            raise ValueError(f"GraphConv aggregation must be 'add' or 'mean', got {aggr!r}")
        self.aggr = aggr
        self.lin_rel = nn.Linear(channels, channels, bias=True)
        self.lin_root = nn.Linear(channels, channels, bias=False)

    def forward(self, x: Tensor, src: Tensor, dst: Tensor) -> Tensor:
        out = F.linear(x, self.lin_root.weight, self.lin_rel.bias)  # rho1 of every node [N, C]
        return self.add_neighbours(out, x, src, dst)

    def add_neighbours(self, out: Tensor, x: Tensor, src: Tensor, dst: Tensor, sparse: bool | None = None) -> Tensor:
        """``out [N, C]`` plus the rho2 term of every node's neighbours in ``x [N, C]`` (in place, returned).

        ``sparse`` (default: on CPU): only the nodes with neighbours (the tracklets and the pixels of their
        windows, a few % of a frame's pixels) get the term, the sum and the product over those M rows instead of
        all N. Finding them (``torch.unique``) has a data-dependent size, which on a GPU is a device-to-host
        sync, so there the sum runs densely over all N rows (zero where a node has no edges), sync-free.
        """
        if dst.numel() == 0:
            return out
        if not (x.device.type == "cpu" if sparse is None else sparse):
            agg = x.new_zeros(x.shape).index_add_(0, dst, x[src])  # [N, C]
            if self.aggr == "mean":
                degree = x.new_zeros((x.shape[0],)).index_add_(0, dst, x.new_ones(dst.shape))  # [N]
                agg = agg / degree.clamp_(min=1.0).unsqueeze(-1)
            return out.add_(F.linear(agg, self.lin_rel.weight).to(out.dtype))
        nodes, slot = torch.unique(dst, return_inverse=True)  # [M], [E]
        agg = x.new_zeros((nodes.numel(), x.shape[1])).index_add_(0, slot, x[src])  # [M, C]
        if self.aggr == "mean":
            degree = torch.bincount(slot, minlength=nodes.numel())  # [M], every one >= 1
            agg = agg / degree.unsqueeze(-1).to(agg.dtype)
        rel = F.linear(agg, self.lin_rel.weight)  # [M, C]
        return out.index_add_(0, nodes, rel.to(out.dtype))


class AGNNConv(nn.Module):
    """Attention-based propagation (Thekumparampil et al.): ``h_i' = sum_j softmax_j(beta cos(h_i, h_j)) h_j``.

    The sum runs over the neighbours and the node itself (self loop), so a node without edges is unchanged.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.beta = nn.Parameter(torch.ones(1))

    def forward(self, x: Tensor, src: Tensor, dst: Tensor) -> Tensor:
        n = x.shape[0]
        xn = F.normalize(x.float(), p=2.0, dim=-1)
        beta = self.beta.float()
        edge_logits = beta * (xn[src] * xn[dst]).sum(-1, keepdim=True)  # [E, 1]
        self_logits = beta * (xn * xn).sum(-1, keepdim=True)  # [N, 1]
        w_edge, w_self = _scatter_softmax_with_self(edge_logits, self_logits, dst, n)
        out = x.float() * w_self + _scatter_sum(x[src].float() * w_edge, dst, n)
        return out.to(x.dtype)


class EdgeConv(nn.Module):
    """Dynamic-graph EdgeConv (Wang et al.) with mean aggregation: ``mean_j nn([h_i, h_j - h_i])``.

    The mean includes the self loop ``nn([h_i, 0])`` so that a node without edges keeps a term of its own (the
    released code had none, which zeroes every pixel outside the tracklet windows).
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.nn = nn.Sequential(nn.Linear(2 * channels, channels), nn.ReLU(), nn.Linear(channels, channels))

    def forward(self, x: Tensor, src: Tensor, dst: Tensor) -> Tensor:
        n = x.shape[0]
        self_msg = self.nn(torch.cat([x, torch.zeros_like(x)], dim=-1))  # [N, C]
        if src.numel() == 0:
            return self_msg
        xi = x[dst]
        edge_msg = self.nn(torch.cat([xi, x[src] - xi], dim=-1))  # [E, C]
        total = self_msg + _scatter_sum(edge_msg.to(self_msg.dtype), dst, n)
        count = 1.0 + _scatter_sum(torch.ones_like(dst, dtype=total.dtype), dst, n)
        return total / count.unsqueeze(-1)


class GATConv(nn.Module):
    """Graph attention (Velickovic et al.), ``heads`` heads of ``channels // heads`` concatenated, self loops."""

    def __init__(self, channels: int, heads: int = 4) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"channels ({channels}) must be divisible by heads ({heads})")
        self.heads = heads
        self.head_dim = channels // heads
        self.lin = nn.Linear(channels, channels, bias=False)
        self.att_src = nn.Parameter(torch.empty(1, heads, self.head_dim))
        self.att_dst = nn.Parameter(torch.empty(1, heads, self.head_dim))
        self.bias = nn.Parameter(torch.zeros(channels))
        nn.init.xavier_uniform_(self.att_src)
        nn.init.xavier_uniform_(self.att_dst)

    def forward(self, x: Tensor, src: Tensor, dst: Tensor) -> Tensor:
        n = x.shape[0]
        h = self.lin(x).view(n, self.heads, self.head_dim)  # [N, H, C']
        a_src = (h.float() * self.att_src.float()).sum(-1)  # [N, H]
        a_dst = (h.float() * self.att_dst.float()).sum(-1)
        edge_logits = F.leaky_relu(a_src[src] + a_dst[dst], 0.2)
        self_logits = F.leaky_relu(a_src + a_dst, 0.2)
        w_edge, w_self = _scatter_softmax_with_self(edge_logits, self_logits, dst, n)
        hf = h.float()
        out = hf * w_self.unsqueeze(-1) + _scatter_sum(hf[src] * w_edge.unsqueeze(-1), dst, n)
        return (out.reshape(n, -1) + self.bias.float()).to(x.dtype)


class GCNConv(nn.Module):
    """Graph convolution (Kipf & Welling): symmetric normalisation with self loops, ``D^-1/2 (A + I) D^-1/2 X W``."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.lin = nn.Linear(channels, channels, bias=False)
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: Tensor, src: Tensor, dst: Tensor) -> Tensor:
        n = x.shape[0]
        h = self.lin(x)
        deg = 1.0 + _scatter_sum(torch.ones_like(dst, dtype=torch.float32), dst, n)  # in-degree + self
        dinv = deg.rsqrt()
        norm = (dinv[src] * dinv[dst]).unsqueeze(-1).to(h.dtype)
        out = h * (dinv * dinv).unsqueeze(-1).to(h.dtype) + _scatter_sum(h[src] * norm, dst, n)
        return out + self.bias.to(out.dtype)


def build_gnn_layer(kind: GNNType, channels: int, gat_heads: int = 4, aggr: str = "add") -> nn.Module:
    """One layer of the given type, ``[N, channels] -> [N, channels]`` (``aggr``: GraphConv's aggregation)."""
    if kind is GNNType.GRAPH_CONV:
        return GraphConv(channels, aggr)
    if kind is GNNType.AGNN_CONV:
        return AGNNConv(channels)
    if kind is GNNType.EDGE_CONV:
        return EdgeConv(channels)
    if kind is GNNType.GAT_CONV:
        return GATConv(channels, gat_heads)
    if kind is GNNType.GCN_CONV:
        return GCNConv(channels)
    raise ValueError(f"unknown GNN type {kind!r}; expected one of {[k.value for k in GNNType]}")
