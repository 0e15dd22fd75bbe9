"""BatchNorm folding and fused convolutions: a convolution (+ folded BatchNorm) (+ residual add) (+ ReLU / ReLU6)
as one oneDNN call on CPU (``FusedConv2d``), and the fp32 transposed convolution of the DLA neck under bf16
(``Fp32ConvTranspose2d``)."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

ACTIVATIONS: dict[type[nn.Module], tuple[str, list[float]]] = {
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


def folded(weight: Tensor, bias: Tensor | None, bn: nn.BatchNorm2d | None) -> tuple[Tensor, Tensor | None]:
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
        w, b = folded(conv.weight, conv.bias, bn)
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
        elif type(act) in ACTIVATIONS:
            self.attr, self.scalars = ACTIVATIONS[type(act)]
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
        with no_autocast(x.device):
            y = F.conv_transpose2d(x.float().contiguous(memory_format=torch.channels_last), self.weight, self.bias,
                                   self.stride, self.padding, self.output_padding, self.groups, self.dilation)
        return y.to(x.dtype)


@contextlib.contextmanager
def no_autocast(device: torch.device) -> Iterator[None]:
    if not torch.amp.is_autocast_available(device.type):  # e.g. the meta device: nothing to switch off
        yield
        return
    with torch.autocast(device_type=device.type, enabled=False):
        yield
