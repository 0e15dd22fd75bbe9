"""The deformable convolution (DCNv2) of the inference fast path (``FastDeformConv``)."""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdt_core.fastpath.fused import FusedConv2d, folded, no_autocast
from gsdt_core.fastpath.linear import PackedWeight, affine
from gsdt_core.models.deform_conv import ModulatedDeformConv2d


class FastDeformConv(nn.Module):
    """DCNv2 (+ folded BatchNorm) (+ ReLU), the same function as ``deform_conv2d``.

    On CPU the bilinear sampling is one ``embedding_bag`` over the rows of a zero-bordered NHWC copy of the map:
    every (pixel, tap) is a bag of its four corner rows, weighted by bilinear weight x modulation mask (corners
    outside the map land on the zero border), summed in one fused kernel into ``cols [N*H*W, K*C]`` (compute
    dtype), then one matrix product with the weight (oneDNN's, its ReLU fused: ``fastpath.linear``); the output is
    channels-last. That is about 2.5x faster than ``grid_sample`` on NCHW (whose per-channel gathers miss the
    cache) followed by the mask multiply. Elsewhere (CUDA) ``grid_sample`` with the mask multiply and one batched
    product, as the plain implementation.

    The offset conv's output channels are reordered (once, here) from DCNv2's (dy, dx) pairs per tap to planes
    ``[dy x K, dx x K, mask logit x K]``, so that the indices and weights are computed by a dozen operations over
    whole ``[N, H'*W', K]`` planes, none broadcasting over a short innermost dimension.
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
        # The offset conv's outputs reordered from DCNv2's (dy, dx) pairs per tap to planes: dy of the K taps, dx of
        # the K taps, then the K mask logits (so that the sampling reads contiguous runs of K, not strided pairs).
        # Zero output channels pad them to a multiple of 16 (27 -> 32 for 3x3), which oneDNN's blocked kernels run
        # ~20% faster than 27 (64 -> 27 at 152x272 in bf16: 3.1 against 2.3 ms); the padding is never read.
        k = kh * kw
        order = torch.cat([torch.arange(0, 2 * k, 2), torch.arange(1, 2 * k, 2), torch.arange(2 * k, 3 * k)])
        src = dcn.conv_offset_mask
        padded = -(-3 * k // 16) * 16
        weight = src.weight.detach().new_zeros((padded, *src.weight.shape[1:]))
        weight[:3 * k] = src.weight.detach()[order]
        bias = weight.new_zeros(padded)
        if src.bias is not None:  # always: DCNv2's offset conv has a bias
            bias[:3 * k] = src.bias.detach()[order]
        planar = copy.deepcopy(src)
        planar.weight, planar.bias = nn.Parameter(weight), nn.Parameter(bias)
        planar.out_channels = padded
        self.offset_conv = FusedConv2d(planar, None, None, dtype, channels_last)
        self.sample_dtype = sample_dtype
        self._packed = PackedWeight(self._band(c_in, dtype))  # weight_k in oneDNN's layout for a band's product
        self._bases: dict[tuple[int, int, torch.device], tuple[Tensor, Tensor]] = {}
        self._offsets: dict[torch.device, Tensor] = {}
        self.relu = act is not None
        if act is not None and not isinstance(act, nn.ReLU):
            raise ValueError(f"cannot fuse activation {type(act).__name__} into a deformable convolution")

    def forward(self, x: Tensor) -> Tensor:
        """``[N, Cin, H, W] -> [N, Cout, H', W']`` (stride 1; the same size for 3x3 with padding 1)."""
        om = self.offset_conv(x)  # [N, 3K + padding, H', W']
        with no_autocast(x.device):
            if x.device.type == "cpu":
                return self._deform_bags(x, om)
            return self._deform_grid(x, om)

    def _taps(self, device: torch.device, h_out: int, w_out: int) -> tuple[Tensor, Tensor]:
        """Base sampling rows ``[H', 1, K]`` and columns ``[1, W', K]`` (input pixels) of every tap."""
        ky, kx = torch.meshgrid(torch.arange(self.kh, device=device) * self.dilation,
                                torch.arange(self.kw, device=device) * self.dilation, indexing="ij")
        k = self.kh * self.kw
        oy = torch.arange(h_out, device=device, dtype=torch.float32) - self.padding
        ox = torch.arange(w_out, device=device, dtype=torch.float32) - self.padding
        return (oy.view(h_out, 1, 1) + ky.reshape(1, 1, k).float(),
                ox.view(1, w_out, 1) + kx.reshape(1, 1, k).float())

    def _positions(self, h_out: int, w_out: int, device: torch.device) -> tuple[Tensor, Tensor]:
        """Sampling rows and columns ``[1, H'*W', K]`` (float32, contiguous) of every tap before its offset, in the
        coordinates of the zero-bordered table (input pixel + 1). Cached per output size (at most 16)."""
        key = (h_out, w_out, device)
        base = self._bases.get(key)
        if base is None:
            base_y, base_x = self._taps(device, h_out, w_out)
            k = self.kh * self.kw
            by, bx = torch.broadcast_tensors(base_y + 1.0, base_x + 1.0)  # [H', W', K]
            base = (by.reshape(1, h_out * w_out, k).contiguous(), bx.reshape(1, h_out * w_out, k).contiguous())
            if len(self._bases) >= 16:
                self._bases.clear()
            self._bases[key] = base
        return base

    def _deform_bags(self, x: Tensor, om: Tensor) -> Tensor:
        dtype = self.weight_k.dtype
        n, c, h, w = x.shape
        k = self.kh * self.kw
        h_out, w_out = om.shape[-2:]
        hw = h_out * w_out
        hp, wp = h + 3, w + 3  # rows/cols -1 .. h+1 of the map, zero outside it
        # Every operation below runs over whole planes [N, H'W', K] laid out alike (no broadcasting over a short
        # innermost dimension, which runs element by element: 25-250x slower), and there are few of them.
        table = F.pad(x.permute(0, 2, 3, 1).to(dtype), (0, 0, 1, 2, 1, 2))  # [N, hp, wp, C], NHWC zero-bordered
        om_rows = om.permute(0, 2, 3, 1).reshape(n, hw, -1)  # [N, H'W', 3K + padding]
        # One strided read of the offset conv's output into three contiguous float32 planes [N, H'W', K]: dy, dx
        # and the mask logits, which every operation below then reads as whole planes.
        planes = torch.empty((3, n, hw, k), dtype=torch.float32, device=x.device)
        planes.copy_(om_rows[..., :3 * k].view(n, hw, 3, k).permute(2, 0, 1, 3))
        base_y, base_x = self._positions(h_out, w_out, x.device)
        # Positions in the bordered table, clamped to its rows/cols 0 .. h+1: a corner more than a pixel outside
        # the map contributes nothing, so clamping puts the whole sample on the zero border (bilinear weight 0
        # on the inner corner). Non-negative, so truncation is the floor.
        py = planes[0].add_(base_y).clamp_(0.0, float(h + 1))  # [N, H'W', K] float32
        px = planes[1].add_(base_x).clamp_(0.0, float(w + 1))
        y0, x0 = py.to(torch.int32), px.to(torch.int32)
        fy, fx = py.sub_(y0), px.sub_(x0)  # in [0, 1)
        first = torch.add(x0, y0, alpha=wp)  # [N, H'W', K] table row of the top-left corner
        if n > 1:
            first += (torch.arange(n, device=x.device, dtype=torch.int32) * (hp * wp)).view(n, 1, 1)
        # The 4 corners of every (pixel, tap), corner minor: one bag of embedding_bag each.
        index = torch.empty((n, hw, k, 4), dtype=torch.int32, device=x.device)
        for corner, shift in enumerate((0, 1, wp, wp + 1)):
            torch.add(first, shift, out=index[..., corner])
        # Bilinear weight x modulation mask: (1 - fy, fy) * mask of the rows times (1 - fx, fx) of the columns.
        mask = planes[2].sigmoid_()  # [N, H'W', K]
        bottom = fy.mul_(mask)
        top = mask.sub_(bottom)
        # Written in float32, then one conversion to the compute dtype: the same values as writing the compute
        # dtype corner by corner, in about half the time.
        weights = torch.empty((n, hw, k, 4), dtype=torch.float32, device=x.device)
        torch.addcmul(top, top, fx, value=-1.0, out=weights[..., 0])
        torch.mul(top, fx, out=weights[..., 1])
        torch.addcmul(bottom, bottom, fx, value=-1.0, out=weights[..., 2])
        torch.mul(bottom, fx, out=weights[..., 3])
        index, weights = index.view(-1), weights.view(-1).to(dtype)
        rows = table.view(-1, c)
        # In bands of output pixels: a band's columns (up to BAND_BYTES) are allocated from memory already mapped
        # and stay in cache between the gather that writes them and the product that reads them; the whole
        # [N*H'*W', K*C] at once (47 MiB per stride-4 DCN of the paper config) is a fresh mmap on every call.
        band = self._band(c, dtype)  # output pixels per band
        bags = self._bag_offsets(min(band, n * hw) * k, x.device)  # every bag is 4 corners: offsets 0, 4, 8, ...
        parts = []
        for start in range(0, n * hw, band):
            stop = min(start + band, n * hw)
            cols = F.embedding_bag(index[start * k * 4:stop * k * 4], rows, bags[:(stop - start) * k],
                                   per_sample_weights=weights[start * k * 4:stop * k * 4], mode="sum")  # [band*K, C]
            # [band, Cout], the ReLU fused; through oneDNN at any row count: the bands' shapes come back at every
            # frame of an input size (fastpath.linear)
            parts.append(affine(cols.view(stop - start, k * c), self.weight_k, self.bias, self.relu,
                                self._packed, min_rows=0))
        out = parts[0] if len(parts) == 1 else torch.cat(parts)  # [N*H'*W', Cout]
        return out.view(n, h_out, w_out, -1).permute(0, 3, 1, 2)

    def _band(self, channels: int, dtype: torch.dtype) -> int:
        """Output pixels per band: as many as fill BAND_BYTES with their ``[K * C]`` columns."""
        return max(1, self.BAND_BYTES // (self.kh * self.kw * channels * dtype.itemsize))

    def _bag_offsets(self, bags: int, device: torch.device) -> Tensor:
        """``[0, 4, 8, ...]`` int32 of at least ``bags`` bags (cached per device, grown as needed)."""
        have = self._offsets.get(device)
        if have is None or have.numel() < bags:
            have = torch.arange(0, 4 * bags, 4, device=device, dtype=torch.int32)
            self._offsets[device] = have
        return have

    def _deform_grid(self, x: Tensor, om: Tensor) -> Tensor:
        dtype = self.weight_t.dtype
        n, c, h, w = x.shape
        k = self.kh * self.kw
        h_out, w_out = om.shape[-2:]
        base_y, base_x = self._taps(x.device, h_out, w_out)
        off = om[:, : 2 * k].float().view(n, 2, k, h_out, w_out)  # dy planes, dx planes (see __init__)
        gy = (base_y.permute(2, 0, 1).unsqueeze(0) + off[:, 0]) * (2.0 / max(h - 1, 1)) - 1.0  # [N, K, H', W']
        gx = (base_x.permute(2, 0, 1).unsqueeze(0) + off[:, 1]) * (2.0 / max(w - 1, 1)) - 1.0
        grid = torch.stack((gx, gy), dim=-1).view(n, k * h_out, w_out, 2)  # [N, K*H', W', 2]
        src = x.to(self.sample_dtype).contiguous()
        sampled = F.grid_sample(src, grid.to(self.sample_dtype), mode="bilinear", padding_mode="zeros",
                                align_corners=True)  # [N, C, K*H', W']
        mask = torch.sigmoid(om[:, 2 * k:3 * k].float()).to(self.sample_dtype)  # [N, K, H', W']
        cols = torch.empty((n, c, k, h_out, w_out), device=x.device, dtype=dtype)
        torch.mul(sampled.view(n, c, k, h_out, w_out), mask.unsqueeze(1), out=cols)
        # out^T [N, H'W', Cout] = cols^T [N, H'W', C*K] @ W^T [C*K, Cout]: channels-last output directly.
        out = torch.baddbmm(self.bias.view(1, 1, -1).expand(n, 1, -1),
                            cols.view(n, c * k, h_out * w_out).transpose(1, 2),
                            self.weight_t.unsqueeze(0).expand(n, -1, -1))
        if self.relu:
            out = F.relu_(out)
        return out.view(n, h_out, w_out, -1).permute(0, 3, 1, 2)
