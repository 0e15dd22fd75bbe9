"""Modulated deformable convolution (DCNv2) in plain PyTorch.

No compiled extension: the sampling is ``grid_sample`` (bilinear, zero outside the map, which is DCNv2's rule) and
the weighted sum is one matrix product. The parameter layout matches the DCNv2 module used by CenterNet/FairMOT/GSDT
(``weight``, ``bias`` and a ``conv_offset_mask`` convolution with 3 * kh * kw outputs), so released checkpoints
load as they are.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def deform_conv2d(
    x: Tensor,
    offset: Tensor,
    mask: Tensor,
    weight: Tensor,
    bias: Tensor | None,
    padding: int = 1,
    dilation: int = 1,
) -> Tensor:
    """Stride-1 modulated deformable convolution.

    Args:
        x: input ``[N, C, H, W]``.
        offset: ``[N, 2 * K, H, W]``, for kernel tap k = ky * kw + kx the pair (dy, dx) at channels (2k, 2k + 1).
        mask: ``[N, K, H, W]`` modulation in [0, 1].
        weight: ``[C_out, C, kh, kw]``.
        bias: ``[C_out]`` or None.
    Returns:
        ``[N, C_out, H', W']`` with H' = H + 2 * padding - dilation * (kh - 1) (the same size for 3x3, pad 1).
    """
    n, c, h, w = x.shape
    c_out, c_in, kh, kw = weight.shape
    if c_in != c:
        raise ValueError(f"input has {c} channels, the weight expects {c_in}")
    k = kh * kw
    h_out = h + 2 * padding - dilation * (kh - 1)
    w_out = w + 2 * padding - dilation * (kw - 1)
    dtype = x.dtype
    # Sampling positions of every tap at every output pixel, in input pixel coordinates: [K, H', W'].
    ky, kx = torch.meshgrid(
        torch.arange(kh, device=x.device) * dilation,
        torch.arange(kw, device=x.device) * dilation,
        indexing="ij",
    )
    oy = torch.arange(h_out, device=x.device) - padding
    ox = torch.arange(w_out, device=x.device) - padding
    base_y = (ky.reshape(k, 1, 1) + oy.view(1, h_out, 1)).to(torch.float32)
    base_x = (kx.reshape(k, 1, 1) + ox.view(1, 1, w_out)).to(torch.float32)
    off = offset.float().view(n, k, 2, h_out, w_out)
    py = base_y.unsqueeze(0) + off[:, :, 0]  # [N, K, H', W']
    px = base_x.unsqueeze(0) + off[:, :, 1]
    # align_corners=True maps pixel centres 0..W-1 onto -1..1; zero padding gives DCNv2's out-of-map rule.
    gx = px * (2.0 / max(w - 1, 1)) - 1.0
    gy = py * (2.0 / max(h - 1, 1)) - 1.0
    grid = torch.stack((gx, gy), dim=-1).view(n, k * h_out, w_out, 2).to(dtype)
    sampled = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    # [N, C, K, H', W'] modulated, then one product with the weight as a [C_out, C * K] matrix.
    sampled = sampled.view(n, c, k, h_out, w_out) * mask.to(sampled.dtype).unsqueeze(1)
    cols = sampled.reshape(n, c * k, h_out * w_out)
    out = torch.matmul(weight.reshape(c_out, c * k).to(cols.dtype), cols)
    out = out.view(n, c_out, h_out, w_out)
    if bias is not None:
        out = out + bias.to(out.dtype).view(1, c_out, 1, 1)
    return out


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 layer: a plain conv predicts offsets and masks, then a deformable conv samples with them.

    Offsets and masks start at zero and 0.5 (the offset conv is zero-initialised), as DCNv2 does.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, padding: int = 1,
                 dilation: int = 1) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.padding = padding
        self.dilation = dilation
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels))
        taps = kernel_size * kernel_size
        self.conv_offset_mask = nn.Conv2d(
            in_channels, 3 * taps, kernel_size, padding=padding, dilation=dilation, bias=True
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        fan_in = self.in_channels * self.kernel_size * self.kernel_size
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.zeros_(self.bias)
        nn.init.zeros_(self.conv_offset_mask.weight)
        offset_bias = self.conv_offset_mask.bias
        if offset_bias is not None:  # always: the offset conv is built with bias=True
            nn.init.zeros_(offset_bias)

    def forward(self, x: Tensor) -> Tensor:
        """``[N, C_in, H, W] -> [N, C_out, H, W]``."""
        om = self.conv_offset_mask(x)  # [N, 3K, H, W]
        taps = self.kernel_size * self.kernel_size
        # DCNv2 splits into (o1, o2, mask) and concatenates o1, o2 as the interleaved (dy, dx) offsets.
        offset = om[:, : 2 * taps]
        mask = torch.sigmoid(om[:, 2 * taps :])
        return deform_conv2d(x, offset, mask, self.weight, self.bias, self.padding, self.dilation)
