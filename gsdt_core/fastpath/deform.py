"""The deformable convolution (DCNv2) of the inference fast path (``FastDeformConv``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdt_core.fastpath.fused import FusedConv2d, folded, no_autocast
from gsdt_core.models.deform_conv import ModulatedDeformConv2d


class FastDeformConv(nn.Module):
    """DCNv2 (+ folded BatchNorm) (+ ReLU), the same function as ``deform_conv2d``.

    On CPU the bilinear sampling is one ``embedding_bag`` over the rows of a zero-bordered NHWC copy of the map:
    every (pixel, tap) is a bag of its four corner rows, weighted by bilinear weight x modulation mask (corners
    outside the map land on the zero border), summed in one fused kernel into ``cols [N*H*W, K*C]`` (compute
    dtype), then one matrix product with the weight; the output is channels-last. That is about 2.5x faster than
    ``grid_sample`` on NCHW (whose per-channel gathers miss the cache) followed by the mask multiply. Elsewhere
    (CUDA) ``grid_sample`` with the mask multiply and one batched product, as the plain implementation.
    """

    BAND_BYTES = 8 << 20  # the gathered columns of one band of output pixels (see _deform_bags)

    def __init__(self, dcn: ModulatedDeformConv2d, bn: nn.BatchNorm2d | None, act: nn.Module | None,
                 dtype: torch.dtype, channels_last: bool, sample_dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        w, b = folded(dcn.weight, dcn.bias, bn)
        c_out, c_in, kh, kw = w.shape
        self.kh, self.kw = kh, kw
        self.padding, self.dilation = dcn.padding, dcn.dilation
        # [Cout, Cin, kh, kw] -> [Cin * K, Cout] (rows in the order of grid_sample's columns: c major, tap minor).
        self.weight_t = nn.Parameter(w.reshape(c_out, c_in * kh * kw).t().contiguous().to(dtype),
                                     requires_grad=False)
        # [Cout, Cin, kh, kw] -> [K * Cin, Cout] (rows in the order of embedding_bag's columns: tap major).
        self.weight_k = nn.Parameter(w.permute(2, 3, 1, 0).reshape(kh * kw * c_in, c_out).contiguous().to(dtype),
                                     requires_grad=False)
        self.bias = nn.Parameter((b if b is not None else torch.zeros(c_out)).to(dtype), requires_grad=False)
        self.offset_conv = FusedConv2d(dcn.conv_offset_mask, None, None, dtype, channels_last)
        self.sample_dtype = sample_dtype
        self.relu = act is not None
        if act is not None and not isinstance(act, nn.ReLU):
            raise ValueError(f"cannot fuse activation {type(act).__name__} into a deformable convolution")

    def forward(self, x: Tensor) -> Tensor:
        """``[N, Cin, H, W] -> [N, Cout, H', W']`` (stride 1; the same size for 3x3 with padding 1)."""
        om = self.offset_conv(x)  # [N, 3K, H', W']
        with no_autocast(x.device):
            if x.device.type == "cpu":
                return self._deform_bags(x, om)
            return self._deform_grid(x, om)

    def _taps(self, x: Tensor, h_out: int, w_out: int) -> tuple[Tensor, Tensor]:
        """Base sampling rows ``[H', 1, K]`` and columns ``[1, W', K]`` (input pixels) of every tap."""
        ky, kx = torch.meshgrid(torch.arange(self.kh, device=x.device) * self.dilation,
                                torch.arange(self.kw, device=x.device) * self.dilation, indexing="ij")
        k = self.kh * self.kw
        oy = torch.arange(h_out, device=x.device, dtype=torch.float32) - self.padding
        ox = torch.arange(w_out, device=x.device, dtype=torch.float32) - self.padding
        return (oy.view(h_out, 1, 1) + ky.reshape(1, 1, k).float(),
                ox.view(1, w_out, 1) + kx.reshape(1, 1, k).float())

    def _deform_bags(self, x: Tensor, om: Tensor) -> Tensor:
        dtype = self.weight_k.dtype
        n, c, h, w = x.shape
        k = self.kh * self.kw
        h_out, w_out = om.shape[-2:]
        hp, wp = h + 3, w + 3  # rows/cols -1 .. h+1 of the map, zero outside it
        table = x.new_zeros((n, hp, wp, c), dtype=dtype)
        table[:, 1:h + 1, 1:w + 1] = x.permute(0, 2, 3, 1)
        base_y, base_x = self._taps(x, h_out, w_out)
        off = om[:, : 2 * k].float().view(n, k, 2, h_out, w_out).permute(0, 3, 4, 1, 2)  # [N, H', W', K, 2]
        # A corner more than a pixel outside the map contributes nothing: clamping to -1 / h puts the whole
        # sample on the zero border (bilinear weight 0 on the inner corner).
        py = (off[..., 0] + base_y).clamp_(-1.0, float(h))  # [N, H', W', K]
        px = (off[..., 1] + base_x).clamp_(-1.0, float(w))
        y0, x0 = py.floor(), px.floor()
        ly, lx = py - y0, px - x0
        mask = torch.sigmoid(om[:, 2 * k:].float()).permute(0, 2, 3, 1)  # [N, H', W', K]
        top, bottom = mask * (1.0 - ly), mask * ly
        hx = 1.0 - lx
        weights = torch.stack((top * hx, top * lx, bottom * hx, bottom * lx), dim=-1).to(dtype)  # [N,H',W',K,4]
        first = ((y0 + 1.0) * wp + (x0 + 1.0)).to(torch.int32)
        if n > 1:
            first += (torch.arange(n, device=x.device, dtype=torch.int32) * (hp * wp)).view(n, 1, 1, 1)
        corners = torch.tensor([0, 1, wp, wp + 1], device=x.device, dtype=torch.int32)
        index = (first.unsqueeze(-1) + corners).reshape(-1, 4)  # [N*H'*W'*K, 4], int32 (< 2**31 table rows)
        weights = weights.view(-1, 4)
        rows = table.view(-1, c)
        out = torch.empty((n * h_out * w_out, self.weight_k.shape[1]), dtype=dtype, device=x.device)
        # In bands of output pixels: a band's columns (a few MiB) stay in cache between the gather that writes
        # them and the product that reads them, and are allocated from memory already mapped; the whole
        # [N*H'*W', K*C] at once (47 MiB per stride-4 DCN of the paper config) is a fresh mmap on every call,
        # page-faulted and written through to memory: about 2.5x slower.
        band = max(1, self.BAND_BYTES // (k * c * dtype.itemsize))  # output pixels per band
        for start in range(0, out.shape[0], band):
            stop = min(start + band, out.shape[0])
            cols = F.embedding_bag(index[start * k:stop * k], rows, per_sample_weights=weights[start * k:stop * k],
                                   mode="sum")  # [band*K, C]
            torch.addmm(self.bias, cols.view(stop - start, k * c), self.weight_k, out=out[start:stop])
        if self.relu:
            out = F.relu_(out)
        return out.view(n, h_out, w_out, -1).permute(0, 3, 1, 2)

    def _deform_grid(self, x: Tensor, om: Tensor) -> Tensor:
        dtype = self.weight_t.dtype
        n, c, h, w = x.shape
        k = self.kh * self.kw
        h_out, w_out = om.shape[-2:]
        base_y, base_x = self._taps(x, h_out, w_out)
        off = om[:, : 2 * k].float().view(n, k, 2, h_out, w_out)
        gy = (base_y.permute(2, 0, 1).unsqueeze(0) + off[:, :, 0]) * (2.0 / max(h - 1, 1)) - 1.0  # [N, K, H', W']
        gx = (base_x.permute(2, 0, 1).unsqueeze(0) + off[:, :, 1]) * (2.0 / max(w - 1, 1)) - 1.0
        grid = torch.stack((gx, gy), dim=-1).view(n, k * h_out, w_out, 2)  # [N, K*H', W', 2]
        src = x.to(self.sample_dtype).contiguous()
        sampled = F.grid_sample(src, grid.to(self.sample_dtype), mode="bilinear", padding_mode="zeros",
                                align_corners=True)  # [N, C, K*H', W']
        mask = torch.sigmoid(om[:, 2 * k:].float()).to(self.sample_dtype)  # [N, K, H', W']
        cols = torch.empty((n, c, k, h_out, w_out), device=x.device, dtype=dtype)
        torch.mul(sampled.view(n, c, k, h_out, w_out), mask.unsqueeze(1), out=cols)
        # out^T [N, H'W', Cout] = cols^T [N, H'W', C*K] @ W^T [C*K, Cout]: channels-last output directly.
        out = torch.baddbmm(self.bias.view(1, 1, -1).expand(n, 1, -1),
                            cols.view(n, c * k, h_out * w_out).transpose(1, 2),
                            self.weight_t.unsqueeze(0).expand(n, -1, -1))
        if self.relu:
            out = F.relu_(out)
        return out.view(n, h_out, w_out, -1).permute(0, 3, 1, 2)
