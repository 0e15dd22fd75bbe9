"""Sparse heads: the heatmap head on the whole map, the box-size, offset and identity heads only at the top-K peaks
(``FusedHeadSet``, ``detect``); on the collapsed GNN's factored map, the heatmap head's first product folded into
the GNN's (``FusedHeadSet.detect_affine``)."""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdt_core.decode import DecodedDetections, assemble, decode, gather_cells, top_peaks
from gsdt_core.fastpath.fused import FusedConv2d, no_autocast
from gsdt_core.fastpath.gnn import AffineMap
from gsdt_core.fastpath.linear import affine
from gsdt_core.models.heads import HEAD_NAMES, HeadSet, conv_bias


def _linear_weight(conv: nn.Conv2d) -> Tensor:
    """A 1x1 convolution's weight as a ``[Cin, Cout]`` matrix (float32)."""
    return conv.weight.detach().float().reshape(conv.out_channels, conv.in_channels).t().contiguous()


class FusedHeadSet(nn.Module):
    """A HeadSet for inference: the heatmap head on the whole map, the other three only where they are read.

    The heatmap head is its k x k conv (+ ReLU, one oneDNN call) and one matrix product. ``detect`` finds the
    top-K peaks on it and runs the ``wh``, ``reg`` and ``id`` heads on the K peak cells alone: their three
    k x k convs are one ``[k*k*C, 3 * hidden]`` product on the peaks' gathered k x k neighbourhoods (zeros past
    the border, as the convs' padding), then ReLU and two products (``wh`` / ``reg`` block-diagonal, ``id``).
    The values at the peaks are those of the dense heads; the dense maps of those three heads -- 3/4 of the
    heads' arithmetic, e.g. 37 of the paper configuration's 49 GFLOP per 1088x608 frame -- are never made.
    ``forward(feat)`` still gives the HeadSet's dense dict (``hm``, ``wh``, ``reg`` float32, ``id`` in the
    compute dtype) for comparisons with the original.
    """

    SPARSE = ("wh", "reg", "id")
    # buffers (set from ``params`` below)
    w_hm: Tensor
    b_hm: Tensor
    w_rest: Tensor
    b_rest: Tensor
    w_small: Tensor
    b_small: Tensor
    w_id: Tensor
    b_id: Tensor
    w_first: Tensor  # the heatmap head's 1 x 1 first conv as [C, hidden] (kernel 1 only; else empty)
    b_first: Tensor

    def __init__(self, heads: HeadSet, dtype: torch.dtype, channels_last: bool) -> None:
        super().__init__()
        if sorted(("hm", *self.SPARSE)) != sorted(HEAD_NAMES):
            raise ValueError(f"unexpected head names {HEAD_NAMES}")
        # Each head is Conv2d(k x k) -> ReLU -> Conv2d(1 x 1), both with a bias (heads._head).
        hm_first, hm_last = cast(nn.Conv2d, heads.hm[0]), cast(nn.Conv2d, heads.hm[2])
        firsts = [cast(nn.Conv2d, getattr(heads, name)[0]) for name in self.SPARSE]
        lasts = [cast(nn.Conv2d, getattr(heads, name)[2]) for name in self.SPARSE]
        self.kernel = k = hm_first.kernel_size[0]
        self.hidden = hidden = hm_first.out_channels
        if any(c.kernel_size[0] != k or c.out_channels != hidden for c in firsts):
            raise ValueError("every head must have the same kernel and hidden width to be fused")
        self.hm_first = FusedConv2d(hm_first, None, nn.ReLU(), dtype, channels_last)
        rest = nn.Conv2d(hm_first.in_channels, 3 * hidden, k, padding=k // 2, bias=True)
        with torch.no_grad():
            rest.weight.copy_(torch.cat([c.weight for c in firsts], dim=0))
            conv_bias(rest).copy_(torch.cat([conv_bias(c) for c in firsts], dim=0))
        self.rest_first = FusedConv2d(rest, None, nn.ReLU(), dtype, channels_last)  # the dense path only
        # [3h, C, k, k] -> [k, k, C, 3h] -> [k*k*C, 3h]: rows in the order of the gathered neighbourhoods.
        w_rest = rest.weight.detach().float().permute(2, 3, 1, 0).reshape(-1, 3 * hidden)
        wh_last, reg_last, id_last = lasts
        w_small = torch.zeros(2 * hidden, wh_last.out_channels + reg_last.out_channels)
        w_small[:hidden, :wh_last.out_channels] = _linear_weight(wh_last)
        w_small[hidden:, wh_last.out_channels:] = _linear_weight(reg_last)
        self.wh_size = wh_last.out_channels
        params = {
            "w_hm": _linear_weight(hm_last), "b_hm": conv_bias(hm_last).detach(),
            "w_rest": w_rest, "b_rest": conv_bias(rest).detach(),
            "w_small": w_small, "b_small": torch.cat([conv_bias(wh_last).detach(), conv_bias(reg_last).detach()]),
            "w_id": _linear_weight(id_last), "b_id": conv_bias(id_last).detach(),
        }
        if k == 1:
            params["w_first"], params["b_first"] = _linear_weight(hm_first), conv_bias(hm_first).detach()
        else:
            params["w_first"], params["b_first"] = torch.zeros(0, hidden), torch.zeros(0)
        for name, value in params.items():
            self.register_buffer(name, value.float().contiguous().to(dtype), persistent=False)

    def heatmap(self, feat: Tensor) -> Tensor:
        """Heatmap logits ``[N, 1, h, w]`` float32 of ``feat [N, C, h, w]``."""
        n, _, h, w = feat.shape
        hid = self.hm_first(feat)  # [N, hidden, h, w], channels-last
        rows = hid.permute(0, 2, 3, 1).reshape(n * h * w, -1)  # a view when channels-last
        with no_autocast(feat.device):
            logits = affine(rows, self.w_hm, self.b_hm)  # [N*h*w, 1]
        return logits.float().view(n, 1, h, w)

    def _outputs(self, hid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``wh [R, 2]``, ``reg [R, 2]`` float32 and ``id [R, D]`` (compute dtype) from hidden rows ``[R, 3h]``."""
        with no_autocast(hid.device):
            small = affine(hid[:, :2 * self.hidden], self.w_small, self.b_small).float()
            ident = affine(hid[:, 2 * self.hidden:], self.w_id, self.b_id)
        return small[:, :self.wh_size], small[:, self.wh_size:], ident

    def _at_peaks(self, patch: Tensor, scores: Tensor, inds: Tensor, width: int, down_ratio: int
                  ) -> DecodedDetections:
        """Detections of the peaks ``inds [N, K]`` (scores ``[N, K]``) of a ``width``-wide map from their k x k
        neighbourhoods' rows ``patch [N*K, k*k*C]`` (in ``w_rest``'s dtype): the wh, reg and id heads there."""
        n, kk = inds.shape
        with no_autocast(patch.device):
            hid = affine(patch, self.w_rest, self.b_rest, relu=True)  # [N*K, 3h]
        wh, reg, ident = self._outputs(hid)
        return assemble(scores, inds, width, reg.view(n, kk, -1), wh.view(n, kk, -1), ident.view(n, kk, -1),
                        down_ratio)

    def detect(self, feat: Tensor, k: int, down_ratio: int) -> DecodedDetections:
        """Top-``k`` detections of ``feat [N, C, h, w]``: the same as ``decode(self(feat), k, down_ratio)``."""
        n, c, h, w = feat.shape
        scores, inds = top_peaks(self.heatmap(feat), k)  # [N, K]
        kk = inds.shape[1]
        # The k x k neighbourhood of every peak, zero outside the map: [N, K, k*k, C].
        r = self.kernel // 2
        d = torch.arange(-r, r + 1, device=feat.device)
        dy, dx = (t.reshape(1, 1, -1) for t in torch.meshgrid(d, d, indexing="ij"))
        ys, xs = (inds // w).unsqueeze(-1) + dy, (inds % w).unsqueeze(-1) + dx  # [N, K, k*k]
        inside = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
        cells = (ys.clamp(0, h - 1) * w + xs.clamp(0, w - 1)).view(n, -1)  # [N, K*k*k]
        patch = gather_cells(feat, cells).to(self.w_rest.dtype)  # [N, K*k*k, C]
        patch = patch.view(n, kk, -1, c) * inside.unsqueeze(-1).to(patch.dtype)
        return self._at_peaks(patch.reshape(n * kk, -1), scores, inds, w, down_ratio)

    def detect_affine(self, fmap: AffineMap, k: int, down_ratio: int) -> DecodedDetections:
        """Top-``k`` detections of the collapsed GNN's factored map: ``detect(fmap.dense(), ...)`` up to fp32
        rounding, with one ``[P, C] x [C, hidden]`` product over the frame instead of two.

        With a 1 x 1 first conv the heatmap head's hidden layer is an affine map of a pixel's row, so for the
        pixels outside the windows it composes with the GNN's (``fmap.weight``, ``fmap.bias``); the window
        pixels take their own rows, and the other heads read the rows of the K peaks alone (``fmap.rows``).
        A k x k first conv (k > 1) mixes neighbours, whose padding is not an affine map's: the dense map then.
        """
        if self.kernel != 1:
            return self.detect(fmap.dense(), k, down_ratio)
        n, _, h, w = fmap.shape
        with no_autocast(fmap.pixels.device):
            weight = fmap.weight.to(self.w_first.dtype) @ self.w_first  # [C, hidden]
            bias = fmap.bias.to(self.w_first.dtype) @ self.w_first + self.b_first  # [hidden]
            hid = affine(fmap.pixels.to(self.w_first.dtype), weight, bias, relu=True)  # [P, hidden]
            # the window pixels: their number changes every frame, so addmm (see fastpath.linear)
            hid[fmap.window] = F.relu_(torch.addmm(self.b_first, fmap.window_rows.to(self.w_first.dtype),
                                                   self.w_first))
            logits = affine(hid, self.w_hm, self.b_hm)  # [P, 1]
        scores, inds = top_peaks(logits.float().view(n, 1, h, w), k)  # [N, K]
        cells = inds + torch.arange(n, device=inds.device).unsqueeze(1) * (h * w)  # [N, K] rows of fmap.pixels
        rows = fmap.rows(cells.reshape(-1)).to(self.w_rest.dtype)  # [N*K, C]
        return self._at_peaks(rows, scores, inds, w, down_ratio)

    def forward(self, feat: Tensor) -> dict[str, Tensor]:
        n, _, h, w = feat.shape
        hid = self.rest_first(feat)  # [N, 3*hidden, h, w], channels-last
        wh, reg, ident = self._outputs(hid.permute(0, 2, 3, 1).reshape(n * h * w, -1))

        def as_map(rows: Tensor) -> Tensor:
            return rows.reshape(n, h, w, -1).permute(0, 3, 1, 2)

        return {"hm": self.heatmap(feat), "wh": as_map(wh), "reg": as_map(reg), "id": as_map(ident)}


def detect(heads: nn.Module, feat: Tensor | AffineMap, k: int, down_ratio: int) -> DecodedDetections:
    """Top-``k`` detections of one layer's heads on its map ``feat [N, C, h, w]`` (or the collapsed GNN's
    factored one, ``fastpath.layer_features``): sparse where the heads are a ``FusedHeadSet``, else the dense
    heads and ``decode``."""
    if isinstance(heads, FusedHeadSet):
        if isinstance(feat, AffineMap):
            return heads.detect_affine(feat, k, down_ratio)
        return heads.detect(feat, k, down_ratio)
    if isinstance(feat, AffineMap):
        feat = feat.dense()
    return decode(heads(feat), k=k, down_ratio=down_ratio)
