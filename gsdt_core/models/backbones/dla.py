"""DLA-34 with the DLAUp / IDAUp neck (Yu et al., "Deep Layer Aggregation"), as used by CenterNet, FairMOT and GSDT.

The module tree and parameter names follow the released GSDT model (``base``, ``dla_up``, ``ida_up``), so its
checkpoints load key for key. The neck's 3x3 convolutions are deformable (DCNv2, in plain PyTorch) or plain
convolutions, by choice.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from gsdt_core.models.deform_conv import ModulatedDeformConv2d

DLA34_LEVELS = (1, 1, 1, 2, 2, 1)
DLA34_CHANNELS = (16, 32, 64, 128, 256, 512)


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual: ``relu(bn2(conv2(relu(bn1(conv1(x))))) + residual)``."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: Tensor, residual: Tensor | None = None) -> Tensor:
        residual = x if residual is None else residual
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + residual)


class Root(nn.Module):
    """Aggregation node: 1x1 conv over the concatenated children, BN, ReLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 1, stride=1, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, *children: Tensor) -> Tensor:
        return self.relu(self.bn(self.conv(torch.cat(children, dim=1))))


class Tree(nn.Module):
    """Hierarchical deep aggregation tree of ``levels`` depth (DLA's ``Tree``)."""

    def __init__(self, levels: int, in_channels: int, out_channels: int, stride: int = 1,
                 level_root: bool = False, root_dim: int = 0) -> None:
        super().__init__()
        if root_dim == 0:
            root_dim = 2 * out_channels
        if level_root:
            root_dim += in_channels
        self.levels = levels
        self.level_root = level_root
        self.tree1: nn.Module
        self.tree2: nn.Module
        if levels == 1:
            self.tree1 = BasicBlock(in_channels, out_channels, stride)
            self.tree2 = BasicBlock(out_channels, out_channels, 1)
            self.root = Root(root_dim, out_channels)
        else:
            self.tree1 = Tree(levels - 1, in_channels, out_channels, stride, root_dim=0)
            self.tree2 = Tree(levels - 1, out_channels, out_channels, root_dim=root_dim + out_channels)
        self.downsample = nn.MaxPool2d(stride, stride=stride) if stride > 1 else None
        self.project = (
            nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride=1, bias=False),
                          nn.BatchNorm2d(out_channels))
            if in_channels != out_channels else None
        )

    def forward(self, x: Tensor, residual: Tensor | None = None,
                children: list[Tensor] | None = None) -> Tensor:
        children = [] if children is None else children
        bottom = self.downsample(x) if self.downsample is not None else x
        residual = self.project(bottom) if self.project is not None else bottom
        if self.level_root:
            children.append(bottom)
        if self.levels == 1:
            x1 = self.tree1(x, residual)
            x2 = self.tree2(x1)
            return self.root(x2, x1, *children)
        x1 = self.tree1(x)
        children.append(x1)
        return self.tree2(x1, children=children)


def _conv_level(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


class DLA34(nn.Module):
    """The DLA-34 trunk; ``forward`` returns the six levels at strides 1, 2, 4, 8, 16, 32."""

    def __init__(self) -> None:
        super().__init__()
        ch, lv = DLA34_CHANNELS, DLA34_LEVELS
        self.channels = ch
        self.base_layer = nn.Sequential(
            nn.Conv2d(3, ch[0], 7, stride=1, padding=3, bias=False),
            nn.BatchNorm2d(ch[0]),
            nn.ReLU(inplace=True),
        )
        self.level0 = _conv_level(ch[0], ch[0])
        self.level1 = _conv_level(ch[0], ch[1], stride=2)
        self.level2 = Tree(lv[2], ch[1], ch[2], 2, level_root=False)
        self.level3 = Tree(lv[3], ch[2], ch[3], 2, level_root=True)
        self.level4 = Tree(lv[4], ch[3], ch[4], 2, level_root=True)
        self.level5 = Tree(lv[5], ch[4], ch[5], 2, level_root=True)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.base_layer(x)
        levels = []
        for i in range(6):
            x = getattr(self, f"level{i}")(x)
            levels.append(x)
        return levels


class NeckConv(nn.Module):
    """3x3 conv (deformable or plain) -> BN -> ReLU; names match the released ``DeformConv`` block."""

    def __init__(self, in_channels: int, out_channels: int, deformable: bool) -> None:
        super().__init__()
        self.actf = nn.Sequential(nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))
        self.conv: nn.Module = (
            ModulatedDeformConv2d(in_channels, out_channels, 3, padding=1)
            if deformable else nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=True)
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.actf(self.conv(x))


def _bilinear_upsampling_weights(up: nn.ConvTranspose2d) -> None:
    """Initialise a depthwise transposed conv as bilinear upsampling (fixed at start, trainable after)."""
    w = up.weight.data
    f = math.ceil(w.size(2) / 2)
    c = (2 * f - 1 - f % 2) / (2.0 * f)
    for i in range(w.size(2)):
        for j in range(w.size(3)):
            w[0, 0, i, j] = (1 - math.fabs(i / f - c)) * (1 - math.fabs(j / f - c))
    for ch in range(1, w.size(0)):
        w[ch, 0] = w[0, 0]


class IDAUp(nn.Module):
    """Iterative deep aggregation: project, upsample and merge levels ``startp+1 .. endp-1`` into ``out_channels``."""

    def __init__(self, out_channels: int, channels: list[int], up_factors: list[int], deformable: bool) -> None:
        super().__init__()
        for i in range(1, len(channels)):
            f = int(up_factors[i])
            setattr(self, f"proj_{i}", NeckConv(channels[i], out_channels, deformable))
            up = nn.ConvTranspose2d(out_channels, out_channels, f * 2, stride=f, padding=f // 2,
                                    output_padding=0, groups=out_channels, bias=False)
            _bilinear_upsampling_weights(up)
            setattr(self, f"up_{i}", up)
            setattr(self, f"node_{i}", NeckConv(out_channels, out_channels, deformable))

    def forward(self, layers: list[Tensor], startp: int, endp: int) -> None:
        """Updates ``layers`` in place: ``layers[endp - 1]`` ends at the resolution of ``layers[startp]``."""
        for i in range(startp + 1, endp):
            j = i - startp
            layers[i] = getattr(self, f"up_{j}")(getattr(self, f"proj_{j}")(layers[i]))
            layers[i] = getattr(self, f"node_{j}")(layers[i] + layers[i - 1])


class DLAUp(nn.Module):
    """Top-down aggregation from stride 32 to stride 4 (first_level 2)."""

    def __init__(self, startp: int, channels: list[int], scales: list[int], deformable: bool) -> None:
        super().__init__()
        self.startp = startp
        in_channels = list(channels)
        scales_arr = list(scales)
        for i in range(len(channels) - 1):
            j = -i - 2
            setattr(self, f"ida_{i}", IDAUp(channels[j], in_channels[j:],
                                            [s // scales_arr[j] for s in scales_arr[j:]], deformable))
            scales_arr[j + 1:] = [scales_arr[j]] * len(scales_arr[j + 1:])
            in_channels[j + 1:] = [channels[j]] * len(in_channels[j + 1:])

    def forward(self, layers: list[Tensor]) -> list[Tensor]:
        out = [layers[-1]]
        for i in range(len(layers) - self.startp - 1):
            getattr(self, f"ida_{i}")(layers, len(layers) - i - 2, len(layers))
            out.insert(0, layers[-1])
        return out


class DLA34Backbone(nn.Module):
    """DLA-34 + DLAUp + IDAUp: ``[N, 3, H, W] -> [N, 64, H/4, W/4]``."""

    first_level = 2  # log2(down_ratio = 4)
    last_level = 5

    def __init__(self, deformable: bool = True) -> None:
        super().__init__()
        self.base = DLA34()
        channels = list(self.base.channels[self.first_level:])  # [64, 128, 256, 512]
        scales = [2 ** i for i in range(len(channels))]
        self.dla_up = DLAUp(self.first_level, channels, scales, deformable)
        self.out_channels = channels[0]
        n_up = self.last_level - self.first_level
        self.ida_up = IDAUp(self.out_channels, channels[:n_up], [2 ** i for i in range(n_up)], deformable)

    def forward(self, x: Tensor) -> Tensor:
        levels = self.dla_up(self.base(x))  # strides 4, 8, 16, 32
        y = [levels[i].clone() for i in range(self.last_level - self.first_level)]
        self.ida_up(y, 0, len(y))
        return y[-1]  # [N, 64, H/4, W/4]
