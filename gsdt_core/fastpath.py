"""The inference fast path: a frozen, fused copy of a GSDT network that computes the same function faster.

``build_inference_net(model, precision)`` returns a ``GSDT`` that shares the GNN layers' parameters with
``model`` and holds its own copies of the backbone and heads, rewritten for inference:

- every BatchNorm that follows a convolution (plain or deformable) is folded into that convolution's weight and
  bias, and a ReLU / ReLU6 after it (and, in DLA's BasicBlock, the residual add before the ReLU) is fused into
  the same oneDNN convolution call (``torch.ops.mkldnn._convolution_pointwise``) on CPU;
- under bf16 the weights are stored in bf16 and channels-last once, instead of being cast on every call by
  autocast; the depthwise transposed convolutions of the DLA neck run in fp32 (about 10x slower in bf16);
- the deformable convolutions sample with one ``embedding_bag`` over NHWC rows (see ``FastDeformConv``)
  instead of ``grid_sample`` on NCHW, and meet their weight in one matrix product;
- a head set computes its heatmap head on the whole map, and its box-size, offset and identity heads only at
  the top-K peaks that decoding reads (``FusedHeadSet.detect``: the same values there, 3/4 of the heads'
  arithmetic never done);
- a GraphConv GNN running in fp32 has its residual folded into the root weight (``ResidualGraphConv``) and,
  when only the last layer is read, runs on the tracklet windows' subgraph alone, the rest of the frame through
  the layers' composed affine map (``CollapsedGNN``);
- MobileNetV2's stride-4 output stays channels-last (no copy back to NCHW; the GNN reads it as NHWC rows).

Decoding's arithmetic, association and the Kalman filter are untouched (fp32). The copy is a snapshot: changes
made to the original backbone, heads or GraphConv root weights afterwards are not seen (``Engine.refresh()``
rebuilds it).
"""

from __future__ import annotations

import contextlib
import copy
import functools
from collections.abc import Iterator, Sequence
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdt_core.config import ModelConfig
from gsdt_core.decode import DecodedDetections, assemble, decode, gather_cells, top_peaks
from gsdt_core.letterbox import PAD_VALUE, Letterbox, PreparedFrame, prepare_frame
from gsdt_core.models.backbones.dla import BasicBlock, NeckConv, Root
from gsdt_core.models.backbones.mobilenet import _TAPS, InvertedResidual, MobileNetV2Backbone
from gsdt_core.models.deform_conv import ModulatedDeformConv2d
from gsdt_core.models.gnn_layers import GraphConv
from gsdt_core.models.graph import BipartiteGraph
from gsdt_core.models.gsdt import GSDT, TrackletBatch
from gsdt_core.models.heads import HEAD_NAMES, HeadSet, conv_bias
from gsdt_core.precision import Precision
from gsdt_core.transfer import to_device

_ACTIVATIONS: dict[type[nn.Module], tuple[str, list[float]]] = {
    nn.ReLU: ("relu", []),
    nn.ReLU6: ("hardtanh", [0.0, 6.0]),
}


@functools.cache
def _mkldnn_fusion_available() -> bool:
    """True when this PyTorch build has oneDNN's fused convolution operators (CPU builds with mkldnn); asked
    on every convolution call, answered once (the lookup cost ~10 us a call, 0.6 ms a light-model step)."""
    try:
        return bool(torch.backends.mkldnn.is_available()) and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
    except (AttributeError, RuntimeError):
        return False


def _bn_scale_shift(bn: nn.BatchNorm2d) -> tuple[Tensor, Tensor]:
    """Per-channel ``(scale [C], shift [C])`` with ``bn(y) = y * scale + shift`` in eval mode (float32)."""
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError("cannot fold a BatchNorm without running statistics")
    scale = torch.rsqrt(bn.running_var.float() + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight.float()
    shift = -bn.running_mean.float() * scale
    if bn.bias is not None:
        shift = shift + bn.bias.float()
    return scale, shift


def _folded(weight: Tensor, bias: Tensor | None, bn: nn.BatchNorm2d | None) -> tuple[Tensor, Tensor | None]:
    """``(weight [O, ...], bias [O])`` of a convolution followed by ``bn`` (float32); no BN: as they are."""
    w = weight.detach().float()
    b = None if bias is None else bias.detach().float()
    if bn is None:
        return w, b
    scale, shift = _bn_scale_shift(bn)
    w = w * scale.view(-1, *([1] * (w.dim() - 1)))
    b = shift if b is None else b * scale + shift
    return w, b


class FusedConv2d(nn.Module):
    """Conv2d (+ folded BatchNorm) (+ residual add) (+ ReLU / ReLU6) as one oneDNN call on CPU.

    ``forward(x [N, Cin, H, W], residual [N, Cout, H', W'] | None) -> [N, Cout, H', W']`` in the weight's dtype,
    channels-last. Elsewhere (CUDA, no mkldnn) the same arithmetic with plain operators.
    """

    def __init__(self, conv: nn.Conv2d, bn: nn.BatchNorm2d | None, act: nn.Module | None,
                 dtype: torch.dtype, channels_last: bool) -> None:
        super().__init__()
        if conv.padding_mode != "zeros" or isinstance(conv.padding, str):
            raise ValueError("only zero-padded convolutions with explicit padding are fused")
        w, b = _folded(conv.weight, conv.bias, bn)
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        self.weight = nn.Parameter(w.to(dtype).contiguous(memory_format=fmt), requires_grad=False)
        self.bias = nn.Parameter(b.to(dtype) if b is not None else torch.zeros(w.shape[0], dtype=dtype),
                                 requires_grad=False)
        self.stride = list(conv.stride)
        self.padding = list(conv.padding)
        self.dilation = list(conv.dilation)
        self.groups = conv.groups
        self.channels_last = channels_last
        # oneDNN-blocked copies of the weight, one per input shape (reordered once, not on every call).
        self._packed: dict[tuple[int, ...], Tensor] = {}
        self.attr: str
        self.scalars: list[float]
        if act is None:
            self.attr, self.scalars = "none", []
        elif type(act) in _ACTIVATIONS:
            self.attr, self.scalars = _ACTIVATIONS[type(act)]
        else:
            raise ValueError(f"cannot fuse activation {type(act).__name__}")

    def _packed_weight(self, x: Tensor) -> Tensor:
        """The weight reordered into oneDNN's blocked layout for inputs of ``x``'s shape (cached; at most 16)."""
        key = tuple(x.shape)
        packed = self._packed.get(key)
        if packed is None:
            try:
                packed = torch.ops.mkldnn._reorder_convolution_weight(
                    self.weight, self.padding, self.stride, self.dilation, self.groups, list(key))
            except (RuntimeError, AttributeError):
                packed = self.weight
            if len(self._packed) >= 16:
                self._packed.clear()
            self._packed[key] = packed
        return packed

    def _activate(self, y: Tensor) -> Tensor:
        if self.attr == "relu":
            return F.relu(y)
        if self.attr == "hardtanh":
            return F.hardtanh(y, self.scalars[0], self.scalars[1])
        return y

    def forward(self, x: Tensor, residual: Tensor | None = None) -> Tensor:
        x = x.to(self.weight.dtype)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if x.device.type == "cpu" and _mkldnn_fusion_available() and not torch.is_grad_enabled():
            weight = self._packed_weight(x)
            if residual is None:
                return torch.ops.mkldnn._convolution_pointwise(
                    x, weight, self.bias, self.padding, self.stride, self.dilation, self.groups,
                    self.attr, self.scalars, "",
                )
            other = residual.to(x.dtype).contiguous(memory_format=torch.channels_last) \
                if self.channels_last else residual.to(x.dtype)
            return torch.ops.mkldnn._convolution_pointwise.binary(
                x, other, weight, self.bias, self.padding, self.stride, self.dilation, self.groups,
                "add", None, None if self.attr == "none" else self.attr, self.scalars, "",
            )
        y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        if residual is not None:
            y = y + residual.to(y.dtype)
        return self._activate(y)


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
        w, b = _folded(dcn.weight, dcn.bias, bn)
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
        with _no_autocast(x.device):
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


class Fp32ConvTranspose2d(nn.Module):
    """A transposed convolution computed in fp32 channels-last whatever the input dtype (returned in it).

    oneDNN's bf16 depthwise transposed convolution is about 10x slower than its fp32 one on CPU.
    """

    def __init__(self, up: nn.ConvTranspose2d) -> None:
        super().__init__()
        self.weight = nn.Parameter(up.weight.detach().float().clone(), requires_grad=False)
        self.bias = None if up.bias is None else nn.Parameter(up.bias.detach().float().clone(), requires_grad=False)
        if isinstance(up.padding, str):  # ConvTranspose2d takes explicit padding only
            raise ValueError(f"expected explicit padding, got {up.padding!r}")
        self.stride, self.padding = up.stride, up.padding
        self.output_padding, self.groups, self.dilation = up.output_padding, up.groups, up.dilation

    def forward(self, x: Tensor) -> Tensor:
        with _no_autocast(x.device):
            y = F.conv_transpose2d(x.float().contiguous(memory_format=torch.channels_last), self.weight, self.bias,
                                   self.stride, self.padding, self.output_padding, self.groups, self.dilation)
        return y.to(x.dtype)


class FastBasicBlock(nn.Module):
    """DLA's BasicBlock with BN folded: conv1+ReLU, then conv2 + residual + ReLU, two oneDNN calls."""

    def __init__(self, block: BasicBlock, dtype: torch.dtype, channels_last: bool) -> None:
        super().__init__()
        self.conv1 = FusedConv2d(block.conv1, block.bn1, nn.ReLU(), dtype, channels_last)
        self.conv2 = FusedConv2d(block.conv2, block.bn2, nn.ReLU(), dtype, channels_last)

    def forward(self, x: Tensor, residual: Tensor | None = None) -> Tensor:
        residual = x if residual is None else residual
        return self.conv2(self.conv1(x), residual)


class FastRoot(nn.Module):
    """DLA's Root with BN folded: one conv (+ReLU) on the concatenated children."""

    def __init__(self, root: Root, dtype: torch.dtype, channels_last: bool) -> None:
        super().__init__()
        self.conv = FusedConv2d(root.conv, root.bn, nn.ReLU(), dtype, channels_last)

    def forward(self, *children: Tensor) -> Tensor:
        return self.conv(torch.cat([c.to(self.conv.weight.dtype) for c in children], dim=1))


class FastNeckConv(nn.Module):
    """DLA's neck block (deformable or plain 3x3 conv -> BN -> ReLU) with BN and ReLU fused."""

    def __init__(self, block: NeckConv, dtype: torch.dtype, channels_last: bool) -> None:
        super().__init__()
        bn, act = cast(nn.BatchNorm2d, block.actf[0]), block.actf[1]  # NeckConv's actf: BatchNorm2d, ReLU
        if isinstance(block.conv, ModulatedDeformConv2d):
            self.conv: nn.Module = FastDeformConv(block.conv, bn, act, dtype, channels_last)
        else:
            self.conv = FusedConv2d(cast(nn.Conv2d, block.conv), bn, act, dtype, channels_last)  # plain: Conv2d

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class FastInvertedResidual(nn.Module):
    """MobileNetV2's block with BN folded, ReLU6 fused, and the residual add fused into the last 1x1 conv."""

    def __init__(self, block: InvertedResidual, dtype: torch.dtype, channels_last: bool) -> None:
        super().__init__()
        self.use_residual = block.use_residual
        self.conv = _fuse_sequential(block.conv, dtype, channels_last)
        if not all(isinstance(m, FusedConv2d) for m in self.conv):
            raise ValueError("unexpected InvertedResidual layout")

    def forward(self, x: Tensor) -> Tensor:
        y = x
        last = len(self.conv) - 1
        for i, conv in enumerate(self.conv):
            y = conv(y, x) if (i == last and self.use_residual) else conv(y)
        return y


class FastMobileNetV2(nn.Module):
    """MobileNetV2Backbone's forward on the rewritten blocks, handing back the channels-last map as it is.

    ``[N, 3, H, W]`` RGB in [0, 1] -> ``[N, C, H/4, W/4]`` (channels-last strides; the original returns a
    contiguous copy, which the GNN then transposes back into NHWC rows: two full-map copies saved).
    """

    mean: Tensor  # buffers
    std: Tensor

    def __init__(self, backbone: MobileNetV2Backbone, dtype: torch.dtype, channels_last: bool,
                 fp32_upsampling: bool, neck_dtype: torch.dtype | None = None) -> None:
        super().__init__()
        self.out_channels = backbone.out_channels
        neck_dtype = neck_dtype or dtype
        # _rewrite gives a Sequential for a Sequential and rewrites a ModuleList in place.
        self.features = cast(nn.Sequential, _rewrite(backbone.features, dtype, channels_last, fp32_upsampling))
        self.lateral = cast(nn.ModuleList, _rewrite(backbone.lateral, neck_dtype, channels_last, fp32_upsampling))
        self.smooth = cast(nn.ModuleList, _rewrite(backbone.smooth, neck_dtype, channels_last, fp32_upsampling))
        self.register_buffer("mean", backbone.mean.detach().clone(), persistent=False)
        self.register_buffer("std", backbone.std.detach().clone(), persistent=False)
        self.taps = tuple(_TAPS)

    def _normalize(self, x: Tensor) -> Tensor:
        """``(x - mean) / std`` per channel, channels-last. On a channels-last input (the pipeline's HWC batch
        buffer) over its rows ``[N*H, W*3]`` with mean and std tiled along a row: the same values, about 10x
        faster than broadcasting ``[1, 3, 1, 1]`` over an innermost dimension of 3."""
        mean, std = self.mean.to(x.dtype), self.std.to(x.dtype)
        if not x.is_contiguous(memory_format=torch.channels_last):
            return ((x - mean) / std).contiguous(memory_format=torch.channels_last)
        n, c, h, w = x.shape
        rows = x.permute(0, 2, 3, 1).reshape(n * h, w * c)  # a view
        out = (rows - mean.view(c).repeat(w)) / std.view(c).repeat(w)
        return out.view(n, h, w, c).permute(0, 3, 1, 2)

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 4 or x.shape[1] != 3 or x.shape[2] % 32 or x.shape[3] % 32:
            raise ValueError(f"expected [N, 3, H, W] with H, W multiples of 32, got {tuple(x.shape)}")
        x = self._normalize(x)
        taps: list[Tensor] = []
        for i, block in enumerate(self.features):
            x = block(x)
            if i in self.taps:
                taps.append(x)
        out = self.lateral[-1](taps[-1])
        for level in range(len(taps) - 2, -1, -1):
            lat = self.lateral[level](taps[level])
            up = F.interpolate(out, size=lat.shape[-2:], mode="bilinear", align_corners=False)
            out = self.smooth[level](lat + up)
        return out


def _fuse_sequential(seq: nn.Sequential, dtype: torch.dtype, channels_last: bool) -> nn.Sequential:
    """Conv2d [-> BatchNorm2d] [-> ReLU/ReLU6] runs of a Sequential as FusedConv2d; other children kept."""
    out: list[nn.Module] = []
    items = list(seq.children())
    i = 0
    while i < len(items):
        m = items[i]
        if isinstance(m, nn.Conv2d) and not isinstance(m, nn.ConvTranspose2d) and m.padding_mode == "zeros" \
                and not isinstance(m.padding, str):
            following = items[i + 1] if i + 1 < len(items) else None
            bn = following if isinstance(following, nn.BatchNorm2d) else None
            j = i + 1 + (bn is not None)
            act = items[j] if j < len(items) and type(items[j]) in _ACTIVATIONS else None
            out.append(FusedConv2d(m, bn, act, dtype, channels_last))
            i = j + (act is not None)
            continue
        out.append(m)
        i += 1
    return nn.Sequential(*out)


def _rewrite(module: nn.Module, dtype: torch.dtype, channels_last: bool, fp32_upsampling: bool) -> nn.Module:
    """The inference version of ``module`` (children rewritten recursively; the input is not changed)."""
    if isinstance(module, MobileNetV2Backbone):
        return FastMobileNetV2(module, dtype, channels_last, fp32_upsampling)
    if isinstance(module, BasicBlock):
        return FastBasicBlock(module, dtype, channels_last)
    if isinstance(module, InvertedResidual):
        return FastInvertedResidual(module, dtype, channels_last)
    if isinstance(module, Root):
        return FastRoot(module, dtype, channels_last)
    if isinstance(module, NeckConv):
        return FastNeckConv(module, dtype, channels_last)
    if isinstance(module, ModulatedDeformConv2d):
        return FastDeformConv(module, None, None, dtype, channels_last)
    if isinstance(module, nn.ConvTranspose2d):
        return Fp32ConvTranspose2d(module) if fp32_upsampling else module
    if isinstance(module, nn.Sequential):
        module = _fuse_sequential(module, dtype, channels_last)
    for name, child in list(module.named_children()):
        new = _rewrite(child, dtype, channels_last, fp32_upsampling)
        if new is not child:
            setattr(module, name, new)
    if isinstance(module, nn.Conv2d) and not isinstance(module, nn.ConvTranspose2d):
        return FusedConv2d(module, None, None, dtype, channels_last)
    return module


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
        for name, value in params.items():
            self.register_buffer(name, value.float().contiguous().to(dtype), persistent=False)

    def heatmap(self, feat: Tensor) -> Tensor:
        """Heatmap logits ``[N, 1, h, w]`` float32 of ``feat [N, C, h, w]``."""
        n, _, h, w = feat.shape
        hid = self.hm_first(feat)  # [N, hidden, h, w], channels-last
        rows = hid.permute(0, 2, 3, 1).reshape(n * h * w, -1)  # a view when channels-last
        with _no_autocast(feat.device):
            logits = torch.addmm(self.b_hm, rows, self.w_hm)  # [N*h*w, 1]
        return logits.float().view(n, 1, h, w)

    def _outputs(self, hid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``wh [R, 2]``, ``reg [R, 2]`` float32 and ``id [R, D]`` (compute dtype) from hidden rows ``[R, 3h]``."""
        with _no_autocast(hid.device):
            small = torch.addmm(self.b_small, hid[:, :2 * self.hidden], self.w_small).float()
            ident = torch.addmm(self.b_id, hid[:, 2 * self.hidden:], self.w_id)
        return small[:, :self.wh_size], small[:, self.wh_size:], ident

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
        with _no_autocast(feat.device):
            hid = F.relu_(torch.addmm(self.b_rest, patch.reshape(n * kk, -1), self.w_rest))  # [N*K, 3h]
        wh, reg, ident = self._outputs(hid)
        return assemble(scores, inds, w, reg.view(n, kk, -1), wh.view(n, kk, -1), ident.view(n, kk, -1),
                        down_ratio)

    def forward(self, feat: Tensor) -> dict[str, Tensor]:
        n, _, h, w = feat.shape
        hid = self.rest_first(feat)  # [N, 3*hidden, h, w], channels-last
        wh, reg, ident = self._outputs(hid.permute(0, 2, 3, 1).reshape(n * h * w, -1))

        def as_map(rows: Tensor) -> Tensor:
            return rows.reshape(n, h, w, -1).permute(0, 3, 1, 2)

        return {"hm": self.heatmap(feat), "wh": as_map(wh), "reg": as_map(reg), "id": as_map(ident)}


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


def detect(heads: nn.Module, feat: Tensor, k: int, down_ratio: int) -> DecodedDetections:
    """Top-``k`` detections of one layer's heads on its map ``feat [N, C, h, w]``: sparse where the heads are
    a ``FusedHeadSet``, else the dense heads and ``decode``."""
    if isinstance(heads, FusedHeadSet):
        return heads.detect(feat, k, down_ratio)
    return decode(heads(feat), k=k, down_ratio=down_ratio)


@contextlib.contextmanager
def _no_autocast(device: torch.device) -> Iterator[None]:
    if not torch.amp.is_autocast_available(device.type):  # e.g. the meta device: nothing to switch off
        yield
        return
    with torch.autocast(device_type=device.type, enabled=False):
        yield


def compiled_backbone(backbone: nn.Module) -> nn.Module:
    """``torch.compile`` of a copy of the original ``backbone`` (inductor, static shapes: one graph per batch
    size, frozen weights so that inductor folds BatchNorm, fuses activations and prepacks the weights itself).

    The first call for each input shape compiles (tens of seconds on two cores): call ``Engine.warmup`` with
    the batch sizes the service will see before taking requests.
    """
    import torch._inductor.config as inductor_config

    inductor_config.freezing = True
    # torch.compile types its result as a callable; for a Module it is an OptimizedModule, an nn.Module.
    return cast(nn.Module, torch.compile(copy.deepcopy(backbone).eval(), dynamic=False))


def build_inference_net(model: GSDT, precision: Precision, compile: bool = False,
                        mixed: bool = False) -> GSDT:
    """The fused inference copy of ``model`` for ``precision`` (same device; GNN layers shared, or with the
    residual folded in where they run in fp32: ``ResidualGraphConv``);
    ``compile``: the backbone is ``compiled_backbone(model.backbone)`` instead of the rewritten copy;
    ``mixed`` (reduced precision only): the heads, and MobileNetV2's FPN neck, stay in fp32 -- the encoder runs
    in bf16; ``Engine.step_batch`` runs the graph and GNN layers in fp32 too (on TUD-Stadtmitte with the bundled
    model: HOTA +0.32 against fp32 where all-bf16 gave -0.67).

    Raises:
        ValueError: a BatchNorm of the backbone could not be folded (an unexpected module layout).
    """
    dtype = precision.dtype or torch.float32
    device = next(model.parameters()).device
    channels_last = True
    fp32_upsampling = dtype != torch.float32 and device.type == "cpu"
    with torch.no_grad():
        if compile:
            backbone = compiled_backbone(model.backbone)
        else:
            source = model.backbone
            if mixed and dtype != torch.float32 and isinstance(source, MobileNetV2Backbone):  # mixed neck
                backbone = FastMobileNetV2(copy.deepcopy(source), dtype, channels_last, fp32_upsampling,
                                           neck_dtype=torch.float32)
            else:
                backbone = _rewrite(copy.deepcopy(source), dtype, channels_last, fp32_upsampling)
        if dtype != torch.float32 and not compile:
            # What is left unfused (e.g. MobileNet's mean/std buffers) in the compute dtype as well, except the
            # fp32 transposed convolutions.
            for m in backbone.modules():
                if isinstance(m, Fp32ConvTranspose2d):
                    continue
                for name, p in list(m.named_parameters(recurse=False)):
                    if p.is_floating_point() and not isinstance(m, (FusedConv2d, FastDeformConv)):
                        setattr(m, name, nn.Parameter(p.detach().to(dtype), requires_grad=False))
        left = [] if compile else [type(m).__name__ for m in backbone.modules() if isinstance(m, nn.BatchNorm2d)]
        if left:
            raise ValueError(f"{len(left)} BatchNorm layers could not be folded: {left[:3]}")
        head_dtype = torch.float32 if mixed else dtype
        heads = nn.ModuleList(FusedHeadSet(cast(HeadSet, h), head_dtype, channels_last) for h in model.heads)
        gnn, config = model.gnn, model.config
        fp32_gnn = dtype == torch.float32 or mixed
        if fp32_gnn and len(gnn) and all(isinstance(layer, GraphConv) for layer in gnn):
            if config.gnn_residual:
                gnn = nn.ModuleList(ResidualGraphConv(cast(GraphConv, layer)) for layer in gnn)  # checked above
                config = config.replace(gnn_residual=False)  # the residual is inside the layers now
            return CollapsedGNN(backbone, gnn, heads, config).to(device).eval()
        return GSDT(backbone, gnn, heads, config).to(device).eval()


def letterbox_into(frame: np.ndarray | PreparedFrame, out: np.ndarray) -> Letterbox:
    """Letterbox ``frame`` ([H, W, 3] BGR uint8, or one already resized by ``prepare_frame``) into ``out``
    ([th, tw, 3] float32, RGB in [0, 1], written).

    The same values as ``letterbox_image`` (INTER_AREA resize, grey 127.5 padding, / 255), laid out HWC so that
    a batch ``[B, th, tw, 3]`` is the channels-last ``[B, 3, th, tw]`` network input without another copy; only
    the padding bands and the image area are written, once each.

    Raises:
        ValueError: not a BGR uint8 image, or a frame prepared for another input size.
    """
    th, tw = out.shape[:2]
    if not isinstance(frame, PreparedFrame):
        frame = prepare_frame(frame, tw, th)
    elif (frame.width, frame.height) != (tw, th):
        raise ValueError(f"frame prepared for a {frame.width}x{frame.height} input, the network takes {tw}x{th}")
    new_h, new_w = frame.rgb.shape[:2]
    left, top = frame.left, frame.top
    pad = np.float32(PAD_VALUE) * np.float32(1 / 255.0)
    out[:top] = pad
    out[top + new_h:] = pad
    out[top:top + new_h, :left] = pad
    out[top:top + new_h, left + new_w:] = pad
    np.multiply(frame.rgb, np.float32(1 / 255.0), out=out[top:top + new_h, left:left + new_w], casting="unsafe")
    return frame.letterbox
