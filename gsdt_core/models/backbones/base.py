"""The one small interface every backbone follows."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

from torch import Tensor, nn


@runtime_checkable
class Backbone(Protocol):
    """A feature extractor for the GSDT graph.

    ``forward(x)`` takes ``[N, 3, H, W]`` float RGB in [0, 1] (H, W multiples of 32, letterbox padding 0.5) and
    returns the shared stride-4 map ``[N, out_channels, H / 4, W / 4]``.
    """

    out_channels: int

    def __call__(self, x: Tensor) -> Tensor: ...

    def modules(self) -> Iterator[nn.Module]: ...  # nn.Module provides it


def is_backbone(module: nn.Module) -> bool:
    """True when ``module`` declares the backbone interface (an ``out_channels`` attribute)."""
    return isinstance(getattr(module, "out_channels", None), int)


class TappedBackbone(Backbone, Protocol):
    """A backbone that also hands back its encoder's outputs at strides 16 and 32 (the MobileNetV2 backbone and
    its fused and int8 copies), which ``PersonPrior`` reads: ``forward_with_taps(x) -> (map [N, C, H/4, W/4],
    [N, 96, H/16, W/16], [N, 320, H/32, W/32])``."""

    def forward_with_taps(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]: ...
