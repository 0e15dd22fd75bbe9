"""The backbones rewritten for inference: DLA's and MobileNetV2's blocks with BatchNorm folded and activations
(and residual adds) fused into their convolutions (``rewrite``), or ``torch.compile`` of the original
(``compiled_backbone``)."""

from __future__ import annotations

import copy
from typing import cast

import torch
from torch import Tensor, nn

from gsdt_core.fastpath.deform import FastDeformConv
from gsdt_core.fastpath.fused import ACTIVATIONS, Fp32ConvTranspose2d, FusedConv2d
from gsdt_core.models.backbones.dla import BasicBlock, NeckConv, Root
from gsdt_core.models.backbones.mobilenet import _TAPS, InvertedResidual, MobileNetV2Backbone, encoder_fpn
from gsdt_core.models.deform_conv import ModulatedDeformConv2d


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
        # rewrite gives a Sequential for a Sequential and rewrites a ModuleList in place.
        self.features = cast(nn.Sequential, rewrite(backbone.features, dtype, channels_last, fp32_upsampling))
        self.lateral = cast(nn.ModuleList, rewrite(backbone.lateral, neck_dtype, channels_last, fp32_upsampling))
        self.smooth = cast(nn.ModuleList, rewrite(backbone.smooth, neck_dtype, channels_last, fp32_upsampling))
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
        return self.forward_with_taps(x)[0]

    def forward_with_taps(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The map and the encoder's outputs at strides 16 and 32, as ``MobileNetV2Backbone.forward_with_taps``
        (in this copy's dtype)."""
        if x.dim() != 4 or x.shape[1] != 3 or x.shape[2] % 32 or x.shape[3] % 32:
            raise ValueError(f"expected [N, 3, H, W] with H, W multiples of 32, got {tuple(x.shape)}")
        x = self._normalize(x)
        return encoder_fpn(x, self.features, self.taps, self.lateral, self.smooth)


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
            act = items[j] if j < len(items) and type(items[j]) in ACTIVATIONS else None
            out.append(FusedConv2d(m, bn, act, dtype, channels_last))
            i = j + (act is not None)
            continue
        out.append(m)
        i += 1
    return nn.Sequential(*out)


def rewrite(module: nn.Module, dtype: torch.dtype, channels_last: bool, fp32_upsampling: bool) -> nn.Module:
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
        new = rewrite(child, dtype, channels_last, fp32_upsampling)
        if new is not child:
            setattr(module, name, new)
    if isinstance(module, nn.Conv2d) and not isinstance(module, nn.ConvTranspose2d):
        return FusedConv2d(module, None, None, dtype, channels_last)
    return module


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
