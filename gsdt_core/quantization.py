"""int8 inference of the light backbone: post-training static quantization with PyTorch's FX graph mode
(``torch.ao.quantization.quantize_fx``) on the oneDNN backend (AMX-INT8 / AVX512-VNNI kernels on x86 CPUs).

What is quantized: MobileNetV2's encoder and its FPN neck (``MobileNetV2Backbone``), i.e. ~95% of the light
model's arithmetic. Its BatchNorms are folded into the convolutions first (``gsdt_core.fastpath.fused.folded``), every
convolution becomes a oneDNN int8 convolution (weights per output channel, symmetric int8; activations per
tensor, uint8, ranges from a histogram observer), a ReLU / ReLU6 after it and a residual add after the project
convolution are fused into it. ReLU6 is a ReLU whose output range is capped at 6: the capped observer never lets
the uint8 range reach past 6, so the saturating requantisation *is* the clamp (no separate quantized hardtanh,
which took a quarter of the int8 time). The graph, the GNN layers, the heads and decoding stay fp32, as in
``bf16-mixed``: the backbone hands them its stride-4 map dequantized to float32 (channels-last). Its input comes
quantized straight from the frame's bytes (``Int8MobileNetV2.input_quantizer``, a table of the normalisation and
quantization of each byte value: ``gsdt_core.fastpath.quantized_input``), the same values as the float path's.

Calibration results are a small artefact, made once by ``gsdt quantize`` (``calibrate`` + ``save_calibration``)
from training frames and loaded with the weights (``load_calibration``): the histogram observers' statistics, the
fingerprint of the backbone weights they belong to, and what made them. Loading re-traces the backbone and
converts it from those statistics (about a second, no frame is run), so start-up stays short and every start of
the same weights with the same artefact gives the same int8 network, bit for bit.

Only CPU inference: the quantized operators are oneDNN's CPU kernels.
"""

from __future__ import annotations

import contextlib
import copy
import io
import threading
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdt_core.fastpath.fused import folded
from gsdt_core.fastpath.quantized_input import QuantizedInput
from gsdt_core.models.backbones.mobilenet import (
    _TAPS,
    InvertedResidual,
    MobileNetV2Backbone,
    _SeparableBlock,
    encoder_fpn,
)
from gsdt_core.models.fingerprint import state_fingerprint

CALIBRATION_FORMAT = "gsdt-int8-calibration-v1"
QUANTIZED_ENGINE = "onednn"
RELU6_CAP = 6.0
CALIBRATION_SUFFIX = ".int8.pt"


class CalibrationError(ValueError):
    """A missing, unreadable or mismatched int8 calibration artefact (the message says which and what to do)."""


def default_calibration_path(weights: Path) -> Path:
    """Where ``gsdt quantize`` writes by default, and where an engine looks: ``W.pt`` -> ``W.int8.pt``."""
    return weights.with_name(weights.stem + CALIBRATION_SUFFIX)


def calibration_for(precision: str, weights: Path, calibration: str | Path | None = None) -> str | Path | None:
    """The calibration an engine of ``precision`` on ``weights`` takes: for ``int8`` ``calibration``, else
    ``W.int8.pt`` beside the weights; for ``auto`` the same, the default only where it exists (without it auto
    runs the float path); None for the float precisions."""
    mode = precision.strip().lower()
    if mode not in ("int8", "auto"):
        return None
    if calibration is not None:
        return calibration
    path = default_calibration_path(weights)
    return path if mode == "int8" or path.is_file() else None


def int8_supported() -> bool:
    """True when this PyTorch has the oneDNN quantized engine (x86 CPU builds)."""
    return QUANTIZED_ENGINE in torch.backends.quantized.supported_engines


_ENGINE_LOCK = threading.Lock()
_engine_users = 0  # threads inside _onednn_engine now
_engine_before = ""  # the engine the first of them found, set back when the last leaves


@contextlib.contextmanager
def _onednn_engine() -> Iterator[None]:
    """The quantized engine set to oneDNN for the duration (prepare, convert and packing read it, and the
    quantized operators dispatch on it when they run). The setting is process-wide, so overlapping users
    (two threads each running an int8 backbone) share it: the first sets it, the last sets back what the first
    found; a thread leaving early must not switch it under another one's running graph."""
    global _engine_users, _engine_before
    if not int8_supported():
        engines = ", ".join(torch.backends.quantized.supported_engines)
        raise RuntimeError(f"this PyTorch has no {QUANTIZED_ENGINE} quantized engine (has: {engines}); "
                           "int8 needs an x86 CPU build")
    with _ENGINE_LOCK:
        if _engine_users == 0:
            _engine_before = torch.backends.quantized.engine
            torch.backends.quantized.engine = QUANTIZED_ENGINE
        _engine_users += 1
    try:
        yield
    finally:
        with _ENGINE_LOCK:
            _engine_users -= 1
            if _engine_users == 0:
                torch.backends.quantized.engine = _engine_before


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """FX graph-mode quantization warns on every call that it is deprecated in favour of torchao (not a
    dependency here); the API works in this torch, so the warning is not repeated to users."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=UserWarning, module=r"torch\.ao\.quantization.*")
        warnings.filterwarnings("ignore", message=r".*torch\.ao\.quantization.*")
        # and quantized tensor creation warns the same way, from C++, whenever a converted conv packs its weights
        warnings.filterwarnings("ignore", message=r"torch\.quantize_per_tensor", category=UserWarning)
        yield


# ----------------------------------------------------------------------------------------------------------
# The quantizable float network: BN folded, ReLU6 as ReLU (capped by its observer), traceable by FX.


def _conv(conv: nn.Conv2d, bn: nn.BatchNorm2d | None) -> nn.Conv2d:
    """A float Conv2d computing ``bn(conv(x))`` (BatchNorm folded into weight and bias)."""
    w, b = folded(conv.weight, conv.bias, bn)
    out = nn.Conv2d(conv.in_channels, conv.out_channels, kernel_size=cast(Any, conv.kernel_size),
                    stride=cast(Any, conv.stride), padding=cast(Any, conv.padding),
                    dilation=cast(Any, conv.dilation), groups=conv.groups, bias=True)  # 2-d tuples here
    with torch.no_grad():
        out.weight.copy_(w)
        cast(Tensor, out.bias).copy_(b if b is not None else torch.zeros(conv.out_channels))
    return out


def _conv_units(seq: nn.Sequential) -> tuple[nn.Sequential, list[int]]:
    """Conv2d [BatchNorm2d] [ReLU | ReLU6] runs of ``seq`` as Conv2d [ReLU]; returns the new Sequential and the
    indices in it of the ReLUs that stand for a ReLU6."""
    items = list(seq.children())
    out: list[nn.Module] = []
    relu6: list[int] = []
    i = 0
    while i < len(items):
        conv = items[i]
        if not isinstance(conv, nn.Conv2d) or isinstance(conv, nn.ConvTranspose2d):
            raise ValueError(f"unexpected layer {type(conv).__name__} in a MobileNetV2 block")
        bn = items[i + 1] if i + 1 < len(items) and isinstance(items[i + 1], nn.BatchNorm2d) else None
        j = i + 1 + (bn is not None)
        act = items[j] if j < len(items) and isinstance(items[j], (nn.ReLU, nn.ReLU6)) else None
        out.append(_conv(conv, cast(nn.BatchNorm2d | None, bn)))
        if act is not None:
            if isinstance(act, nn.ReLU6):
                relu6.append(len(out))
            out.append(nn.ReLU())
        i = j + (act is not None)
    return nn.Sequential(*out), relu6


class _Block(nn.Module):
    """An inverted residual or separable block, BN folded: ``[N, Cin, H, W] -> [N, Cout, H', W']``."""

    def __init__(self, body: nn.Sequential, residual: bool) -> None:
        super().__init__()
        self.body = body
        self.residual = residual

    def forward(self, x: Tensor) -> Tensor:
        y = self.body(x)
        return y + x if self.residual else y


class QuantizableMobileNetV2(nn.Module):
    """``MobileNetV2Backbone`` on normalised input, BN folded, ReLU6 written as ReLU, FX-traceable.

    ``forward(x [N, 3, H, W] normalised RGB) -> ([N, C, H/4, W/4], the encoder's outputs at strides 16 and 32)``
    (``MobileNetV2Backbone.forward_with_taps``'s three). ``relu6_names`` lists the ReLU modules
    that stand for a ReLU6 (their observers are capped at 6, which makes them one: see ``_qconfig_mapping``).
    """

    def __init__(self, backbone: MobileNetV2Backbone) -> None:
        super().__init__()
        self.relu6_names: list[str] = []
        blocks: list[nn.Module] = []
        for i, block in enumerate(backbone.features):
            if isinstance(block, InvertedResidual):
                body, relu6 = _conv_units(block.conv)
                blocks.append(_Block(body, block.use_residual))
                self.relu6_names += [f"features.{i}.body.{j}" for j in relu6]
            elif isinstance(block, nn.Sequential):  # the stem: conv, BN, ReLU6
                body, relu6 = _conv_units(block)
                blocks.append(_Block(body, False))
                self.relu6_names += [f"features.{i}.body.{j}" for j in relu6]
            else:
                raise ValueError(f"unexpected MobileNetV2 block {type(block).__name__}")
        self.features = nn.Sequential(*blocks)
        lateral: list[nn.Module] = []
        for lat in backbone.lateral:
            body, relu6 = _conv_units(cast(nn.Sequential, lat))
            if relu6:
                raise ValueError("unexpected ReLU6 in the FPN neck")
            lateral.append(body)
        self.lateral = nn.ModuleList(lateral)
        smooth: list[nn.Module] = []
        for sm in backbone.smooth:
            body, relu6 = _conv_units(cast(_SeparableBlock, sm).block)
            if relu6:
                raise ValueError("unexpected ReLU6 in the FPN neck")
            smooth.append(body)
        self.smooth = nn.ModuleList(smooth)
        self.taps = tuple(_TAPS)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return encoder_fpn(x, self.features, self.taps, self.lateral, self.smooth)


# ----------------------------------------------------------------------------------------------------------
# Observers and the qconfig mapping.


def _histogram_observer() -> Any:
    from torch.ao.quantization.observer import HistogramObserver

    return HistogramObserver


class CappedHistogramObserver(_histogram_observer()):  # type: ignore[misc]  # torch's observers are untyped
    """A HistogramObserver that sees ``min(x, cap)``: its range never reaches past ``cap``, so the uint8
    requantisation of a fused conv + ReLU saturates there, which makes that ReLU a ReLU6 (cap 6)."""

    def __init__(self, cap: float = RELU6_CAP, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.cap = float(cap)

    def forward(self, x_orig: Tensor) -> Tensor:
        super().forward(x_orig.detach().clamp(max=self.cap))
        return x_orig


def _stored_observer() -> Any:
    from torch.ao.quantization.observer import ObserverBase

    class StoredQParamsObserver(ObserverBase):
        """An activation "observer" holding the scale and zero point chosen by calibration (buffers, loaded from
        the artefact): converting with it needs no histogram search, so loading takes about a second."""

        scale: Tensor
        zero_point: Tensor

        def __init__(self, **kwargs: Any) -> None:
            super().__init__(dtype=torch.quint8)
            self.qscheme = torch.per_tensor_affine
            self.quant_min, self.quant_max = 0, 255
            self.register_buffer("scale", torch.ones(1))
            self.register_buffer("zero_point", torch.zeros(1, dtype=torch.int64))

        def forward(self, x: Tensor) -> Tensor:
            return x

        def calculate_qparams(self) -> tuple[Tensor, Tensor]:  # type: ignore[override]
            return self.scale, self.zero_point

    return StoredQParamsObserver


StoredQParamsObserver = _stored_observer()


def _qconfig_mapping(model: QuantizableMobileNetV2, stored: bool) -> Any:
    """oneDNN's qconfig: uint8 activations over the full range, per-channel symmetric int8 weights; for
    calibration histogram observers, with the capped one on the outputs of the ReLUs that stand for a ReLU6 (set
    on the conv and the ReLU of the fused pattern); ``stored``: every activation takes its stored scale and zero
    point instead."""
    from torch.ao.quantization import QConfig, get_default_qconfig_mapping
    from torch.ao.quantization.observer import HistogramObserver, default_per_channel_weight_observer

    mapping = get_default_qconfig_mapping(QUANTIZED_ENGINE)
    if stored:
        return mapping.set_global(QConfig(activation=StoredQParamsObserver,
                                          weight=default_per_channel_weight_observer))
    mapping.set_global(QConfig(activation=HistogramObserver.with_args(reduce_range=False),
                               weight=default_per_channel_weight_observer))
    capped = QConfig(activation=CappedHistogramObserver.with_args(cap=RELU6_CAP, reduce_range=False),
                     weight=default_per_channel_weight_observer)
    for name in model.relu6_names:
        prefix, _, index = name.rpartition(".")
        mapping.set_module_name(name, capped)
        mapping.set_module_name(f"{prefix}.{int(index) - 1}", capped)  # the conv fused with it
    return mapping


def _backend_config() -> Any:
    import torch.ao.quantization.backend_config.utils  # noqa: F401  # get_onednn_backend_config needs it loaded
    from torch.ao.quantization.backend_config import get_onednn_backend_config

    return get_onednn_backend_config()


def prepare_observed(backbone: nn.Module, example: Tensor, stored: bool = False) -> nn.Module:
    """The FX-traced quantizable copy of ``backbone`` with observers, ready to calibrate (``backbone`` is not
    changed); ``stored``: with ``StoredQParamsObserver``s to load a calibration into. ``example``: a normalised
    ``[N, 3, H, W]`` float32 input."""
    from torch.ao.quantization.quantize_fx import prepare_fx

    if not isinstance(backbone, MobileNetV2Backbone):
        raise ValueError(f"int8 supports the MobileNetV2 backbone of the light configurations, not "
                         f"{type(backbone).__name__}")
    model = QuantizableMobileNetV2(copy.deepcopy(backbone).float().cpu().eval()).eval()
    with _onednn_engine(), _quiet(), torch.no_grad():
        return cast(nn.Module, prepare_fx(model, _qconfig_mapping(model, stored), example_inputs=(example,),
                                          backend_config=_backend_config()))


def upsample_through_fp32(x: Tensor, size: Sequence[int] | None = None, scale_factor: Any = None,
                          mode: str = "nearest", align_corners: bool | None = None,
                          recompute_scale_factor: bool | None = None, antialias: bool = False) -> Tensor:
    """``F.interpolate`` of a quantized ``x`` computed in float32 and quantized back with ``x``'s scale and zero
    point (as the quantized operator's output has): the same values but for rounding (0.6-1% of them one
    step apart), 3-4x faster. PyTorch's quantized bilinear kernel is scalar: the FPN's three upsamplings took 5.4
    of the int8 backbone's ~50 ms per 768x576 frame on 2 AVX2 cores, 1.6 this way. A float ``x`` is interpolated
    as it is."""
    out = F.interpolate(x.dequantize() if x.is_quantized else x, size=size, scale_factor=scale_factor, mode=mode,
                        align_corners=align_corners, recompute_scale_factor=recompute_scale_factor,
                        antialias=antialias)
    if not x.is_quantized:
        return out
    return torch.quantize_per_tensor(out, x.q_scale(), x.q_zero_point(), x.dtype)


def _convert(observed: nn.Module) -> nn.Module:
    """The int8 graph of a calibrated ``observed`` module, its interpolations through fp32
    (``upsample_through_fp32``)."""
    from torch.ao.quantization.quantize_fx import convert_fx

    with _onednn_engine(), _quiet(), torch.no_grad():
        converted = convert_fx(cast(Any, observed), backend_config=_backend_config())
    for node in converted.graph.nodes:
        if node.op == "call_function" and node.target is F.interpolate:
            node.target = upsample_through_fp32
    converted.recompile()
    return converted


def _activation_observers(observed: nn.Module) -> dict[str, nn.Module]:
    from torch.ao.quantization.observer import ObserverBase

    return {name: m for name, m in observed.named_modules()
            if isinstance(m, ObserverBase) and "activation_post_process" in name}


def observer_qparams(observed: nn.Module) -> dict[str, Tensor]:
    """``{"<observer>.scale": [1] float32, "<observer>.zero_point": [1] int64}`` of every activation observer of
    a calibrated ``prepare_observed`` module (what the artefact stores)."""
    out: dict[str, Tensor] = {}
    for name, obs in _activation_observers(observed).items():
        scale, zero_point = cast(Any, obs).calculate_qparams()
        out[f"{name}.scale"] = scale.detach().float().reshape(1).clone()
        out[f"{name}.zero_point"] = zero_point.detach().to(torch.int64).reshape(1).clone()
    return out


# ----------------------------------------------------------------------------------------------------------
# The int8 backbone the engine runs.


def _normalize(x: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """``(x - mean) / std`` per channel of ``x [N, 3, H, W]`` (float32), channels-last out; on a channels-last
    input over its rows with mean and std tiled along a row (an innermost dimension of 3 broadcasts slowly)."""
    if not x.is_contiguous(memory_format=torch.channels_last):
        return ((x - mean) / std).contiguous(memory_format=torch.channels_last)
    n, c, h, w = x.shape
    rows = x.permute(0, 2, 3, 1).reshape(n * h, w * c)
    out = (rows - mean.view(c).repeat(w)) / std.view(c).repeat(w)
    return out.view(n, h, w, c).permute(0, 3, 1, 2)


def _without_input_quantize(quantized: torch.fx.GraphModule) -> tuple[torch.fx.GraphModule, float, int]:
    """The converted graph after its input's ``quantize_per_tensor`` (it takes the quint8 input), sharing the
    submodules, and that quantization's scale and zero point.

    Raises:
        CalibrationError: the graph does not begin by quantizing its one input to quint8 per tensor.
    """
    graph = copy.deepcopy(quantized.graph)
    inputs = [n for n in graph.nodes if n.op == "placeholder"]
    users = list(inputs[0].users) if len(inputs) == 1 else []
    if len(users) != 1 or users[0].target is not torch.quantize_per_tensor or users[0].args[3] is not torch.quint8:
        raise CalibrationError("the converted backbone does not begin by quantizing its input to quint8 per tensor")
    node = users[0]
    attrs = node.args[1:3]  # the scale and zero point: get_attr nodes of the converted graph
    if not all(isinstance(a, torch.fx.Node) and a.op == "get_attr" for a in attrs):
        raise CalibrationError("the converted backbone's input quantization does not read a stored scale")
    scale, zero_point = (getattr(quantized, str(a.target)) for a in attrs)
    node.replace_all_uses_with(inputs[0])
    graph.erase_node(node)
    for attr in attrs:
        if not attr.users:
            graph.erase_node(attr)
    return torch.fx.GraphModule(quantized, graph), float(scale), int(zero_point)


class Int8MobileNetV2(nn.Module):
    """The int8 light backbone: ``[N, 3, H, W]`` RGB in [0, 1] (H, W multiples of 32) -> ``[N, C, H/4, W/4]``
    float32, channels-last. Normalisation in float32, then the converted oneDNN int8 graph, then dequantize.

    It also takes its input already quantized (``[N, 3, H, W]`` quint8 at its ``input_quantizer()``'s scale and
    zero point, as ``QuantizedInput`` makes it from a frame's bytes): the same graph after its first
    ``quantize_per_tensor``, the same values to the bit as from the float input those bytes make.
    """

    mean: Tensor  # buffers
    std: Tensor

    def __init__(self, quantized: nn.Module, mean: Tensor, std: Tensor, out_channels: int) -> None:
        super().__init__()
        self.quantized = quantized
        self.out_channels = out_channels
        self.register_buffer("mean", mean.detach().float().clone(), persistent=False)
        self.register_buffer("std", std.detach().float().clone(), persistent=False)
        body, self.input_scale, self.input_zero_point = _without_input_quantize(
            cast(torch.fx.GraphModule, quantized))
        self._body = [body]  # not a submodule: it shares quantized's

    def quantize_input(self, x: Tensor) -> Tensor:
        """``x [N, 3, H, W]`` float32 RGB in [0, 1] -> the graph's quint8 input (normalised, then quantized as its
        first node quantizes)."""
        return torch.quantize_per_tensor(_normalize(x.float(), self.mean, self.std), self.input_scale,
                                         self.input_zero_point, torch.quint8)

    def input_quantizer(self) -> QuantizedInput:
        """The table from a frame's bytes to this backbone's quint8 input (``QuantizedInput``)."""
        return QuantizedInput.from_float_path(self.quantize_input, self.input_scale, self.input_zero_point)

    def forward_with_taps(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The map and the encoder's outputs at strides 16 and 32 (float32, dequantized), as
        ``MobileNetV2Backbone.forward_with_taps``."""
        if x.dim() != 4 or x.shape[1] != 3 or x.shape[2] % 32 or x.shape[3] % 32:
            raise ValueError(f"expected [N, 3, H, W] with H, W multiples of 32, got {tuple(x.shape)}")
        if x.device.type != "cpu":
            raise ValueError(f"int8 runs on the CPU, got an input on {x.device}")
        if x.is_quantized and (x.dtype, x.q_scale(), x.q_zero_point()) != (
                torch.quint8, self.input_scale, self.input_zero_point):
            raise ValueError(f"expected a quint8 input at scale {self.input_scale}, zero point "
                             f"{self.input_zero_point}; got {x.dtype} at {x.q_scale()}, {x.q_zero_point()}")
        with _onednn_engine():  # the quantized operators dispatch on the engine set when they run
            y, tap16, tap32 = self._body[0](x) if x.is_quantized \
                else self.quantized(_normalize(x.float(), self.mean, self.std))
        return y.contiguous(memory_format=torch.channels_last), tap16, tap32

    def forward(self, x: Tensor) -> Tensor:
        return self.forward_with_taps(x)[0]


class Int8BackboneByShape(nn.Module):
    """The int8 backbone with one converted copy per input shape ``[N, 3, H, W]``: the same function, the same
    values to the bit, each copy first called at its own shape.

    Why: PyTorch's oneDNN quantized convolution keeps the primitive of the first input shape it runs (its cache is
    set once, on the first call) and prepares the primitive again on every call of any other shape. A stream
    whose input size moved (``auto``: 768x576 -> 512x384) paid that on every one of the 61 convolutions: at 512x384
    the shared backbone took 13.7 ms against 10.5 for a copy of its own (this repository's Zen 4, 2 threads).

    ``make`` builds a copy (``int8_backbone``, ~0.3 s): once here, so that a calibration that does not fit fails
    at once (that copy goes to the first shape seen), then for each new shape. At most ``max_shapes`` copies are
    kept (each ~20 MiB of resident memory with its buffers, at the light model's sizes). A new shape when they are
    all taken replaces the least recently used copy only if that one has not run for ``idle_calls`` calls;
    otherwise it runs on one shared overflow copy, which prepares its primitives again at each call of a shape
    other than its first (~1.3x the backbone's time) but is never rebuilt. Evicting on every miss instead made
    a workload of more shapes than copies (ten streams at ten input sizes, or four sizes at four batch sizes)
    rebuild a copy at nearly every step: 359 ms a step against 27 with eight streams at eight sizes (the bundled
    model, 2 cores). Thread-safe: steps on two threads may ask for copies at once.
    """

    OVERFLOW_SHAPES_KEPT = 64

    def __init__(self, make: Callable[[], nn.Module], max_shapes: int = 8, idle_calls: int = 256) -> None:
        super().__init__()
        if max_shapes < 1:
            raise ValueError(f"max_shapes must be at least 1, got {max_shapes}")
        if idle_calls < 1:
            raise ValueError(f"idle_calls must be at least 1, got {idle_calls}")
        first = make()
        self._spare: nn.Module | None = first
        self._make = make
        self.max_shapes = max_shapes
        self.idle_calls = idle_calls
        # shape -> (its copy, the call counter at the copy's last use), least recently used first
        self._copies: OrderedDict[tuple[int, ...], tuple[nn.Module, int]] = OrderedDict()
        self._calls = 0
        self._overflow: nn.Module | None = None
        # the shapes that have run on the overflow copy: the first OVERFLOW_SHAPES_KEPT of them (a long-lived
        # engine may see any number of input sizes)
        self.overflow_shapes: set[tuple[int, ...]] = set()
        self._lock = threading.Lock()
        self.out_channels = int(getattr(first, "out_channels", 0))
        # every copy has the same calibration, so one table serves them all (None: a backbone without one)
        self.input_quantizer = first.input_quantizer() if isinstance(first, Int8MobileNetV2) else None

    @property
    def shapes(self) -> list[tuple[int, ...]]:
        """The input shapes that have a copy, least recently used first."""
        with self._lock:
            return list(self._copies)

    def copy_for(self, shape: tuple[int, ...]) -> nn.Module:
        """The copy of ``shape`` (built on first use), or the overflow copy while every copy is in use."""
        with self._lock:
            self._calls += 1
            held = self._copies.get(shape)
            if held is not None:
                module = held[0]
                self._copies.move_to_end(shape)
            else:
                if len(self._copies) >= self.max_shapes:
                    oldest, (_, last_call) = next(iter(self._copies.items()))
                    if self._calls - last_call <= self.idle_calls:
                        return self._overflow_for(shape)
                    del self._copies[oldest]
                module = self._build()
            self._copies[shape] = (module, self._calls)
            return module

    def _build(self) -> nn.Module:
        module, self._spare = self._spare, None
        if module is None:
            with torch.inference_mode(False), torch.no_grad():  # built as at load time, not as inference tensors
                module = self._make()
        return module

    def _overflow_for(self, shape: tuple[int, ...]) -> nn.Module:
        """The shared copy for shapes beyond ``max_shapes`` (the lock held); said once, at its first use."""
        if self._overflow is None:
            self._overflow = self._build()
            warnings.warn(f"int8 backbone: more than {self.max_shapes} input shapes [N, 3, H, W] in use at once; "
                          f"the others (first {list(shape)}) share one copy, whose convolutions are prepared "
                          "again at each call (~1.3x the backbone's time): fewer distinct input sizes or batch "
                          "sizes avoid it", RuntimeWarning, stacklevel=4)
        if len(self.overflow_shapes) < self.OVERFLOW_SHAPES_KEPT:
            self.overflow_shapes.add(shape)
        return self._overflow

    def forward(self, x: Tensor) -> Tensor:
        return cast(Tensor, self.copy_for(tuple(x.shape))(x))

    def forward_with_taps(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``Int8MobileNetV2.forward_with_taps`` of the copy for ``x``'s shape."""
        return cast(Int8MobileNetV2, self.copy_for(tuple(x.shape))).forward_with_taps(x)


def normalized_input(backbone: nn.Module, batch: Tensor) -> Tensor:
    """``batch [N, 3, H, W]`` RGB in [0, 1] normalised as the backbone does it (the observed module's input)."""
    if not isinstance(backbone, MobileNetV2Backbone):
        raise ValueError(f"int8 supports the MobileNetV2 backbone of the light configurations, not "
                         f"{type(backbone).__name__}")
    return _normalize(batch.float(), backbone.mean.float().cpu(), backbone.std.float().cpu())


def int8_backbone(backbone: nn.Module, qparams: dict[str, Tensor]) -> Int8MobileNetV2:
    """The int8 backbone of ``backbone`` with the activation scales and zero points ``qparams``
    (``observer_qparams`` of a calibration).

    Raises:
        CalibrationError: the statistics do not fit this backbone's graph (another layout).
    """
    example = torch.zeros(1, 3, 64, 64).contiguous(memory_format=torch.channels_last)
    observed = prepare_observed(backbone, example, stored=True)
    own = {f"{name}.{b}" for name in _activation_observers(observed) for b in ("scale", "zero_point")}
    missing = sorted(own - set(qparams))
    unexpected = sorted(set(qparams) - own)
    if missing or unexpected:
        raise CalibrationError(f"the calibration statistics do not fit this backbone: {len(missing)} missing "
                               f"(e.g. {missing[:2]}), {len(unexpected)} unexpected (e.g. {unexpected[:2]})")
    bad = [k for k, v in qparams.items() if not torch.isfinite(v.float()).all()
           or (k.endswith(".scale") and not bool((v > 0).all()))]
    if bad:
        raise CalibrationError(f"the calibration statistics hold invalid scales or zero points: {bad[:3]}")
    observed.load_state_dict(qparams, strict=False)
    source = cast(MobileNetV2Backbone, backbone)  # prepare_observed checked it
    return Int8MobileNetV2(_convert(observed), source.mean, source.std, source.out_channels)


# ----------------------------------------------------------------------------------------------------------
# Calibration and the artefact.


def backbone_fingerprint(backbone: nn.Module) -> str:
    """SHA-256 (hex) of the backbone's parameters and buffers, names and bytes: what a calibration belongs to."""
    return state_fingerprint(backbone)


@dataclass(frozen=True)
class Calibration:
    """A loaded calibration artefact.

    Attributes:
        state: the activations' scales and zero points (``observer_qparams``).
        fingerprint: ``backbone_fingerprint`` of the weights it was made for.
        frames: how many frames it saw; sources: ``PATH[:FIRST-LAST]`` of each sequence used.
        input_size: ``(width, height)`` of the network input during calibration.
    """

    state: dict[str, Tensor]
    fingerprint: str
    frames: int
    sources: tuple[str, ...]
    input_size: tuple[int, int]


def calibrate(backbone: nn.Module, batches: Iterable[Tensor]) -> dict[str, Tensor]:
    """Run ``batches`` (each ``[N, 3, H, W]`` RGB in [0, 1], letterboxed as the engine does) through the observed
    backbone and return the activations' scales and zero points (``observer_qparams``). Raises ValueError when
    ``batches`` is empty."""
    observed: nn.Module | None = None
    count = 0
    with torch.no_grad():
        for batch in batches:
            x = normalized_input(backbone, batch)
            if observed is None:
                observed = prepare_observed(backbone, x)
            with _onednn_engine(), _quiet():
                observed(x)
            count += int(batch.shape[0])
    if observed is None or not count:
        raise ValueError("calibration needs at least one frame")
    return observer_qparams(observed)


def save_calibration(path: Path, backbone: nn.Module, state: dict[str, Tensor], frames: int,
                     sources: Sequence[str], input_size: tuple[int, int]) -> None:
    """Write the artefact: format tag, the backbone's fingerprint, the statistics and what made them."""
    blob = {
        "format": CALIBRATION_FORMAT,
        "engine": QUANTIZED_ENGINE,
        "fingerprint": backbone_fingerprint(backbone),
        "frames": int(frames),
        "sources": list(sources),
        "input_size": list(input_size),
        "torch": str(torch.__version__),
        "state": state,
    }
    buffer = io.BytesIO()
    torch.save(blob, buffer)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buffer.getvalue())
    tmp.replace(path)


def load_calibration(path: Path, backbone: nn.Module | None = None) -> Calibration:
    """Read an artefact written by ``save_calibration`` (``gsdt quantize``); with ``backbone``, check that it
    was made for these weights.

    Raises:
        CalibrationError: no such file, not a calibration artefact, or one made for other weights; the message
            names the file and the command that makes the right one.
    """
    remedy = f"make one with `gsdt quantize --weights WEIGHTS -o {path}`"
    if not path.is_file():
        raise CalibrationError(f"int8 needs a calibration artefact; expected one at {path}, found no file: {remedy}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 -- a damaged file: torch.load raises what its unpickler meets first
        raise CalibrationError(f"{path} is not a readable int8 calibration artefact "
                               f"({type(exc).__name__}: {str(exc)[:200]}): {remedy}") from None
    if not isinstance(blob, dict) or blob.get("format") != CALIBRATION_FORMAT:
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise CalibrationError(f"{path} is not an int8 calibration artefact: expected format "
                               f"{CALIBRATION_FORMAT!r}, found {found!r}: {remedy}")
    state = blob.get("state")
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise CalibrationError(f"{path}: the calibration statistics are missing or damaged: {remedy}")
    fingerprint = str(blob.get("fingerprint", ""))
    if backbone is not None:
        own = backbone_fingerprint(backbone)
        if own != fingerprint:
            raise CalibrationError(f"{path} was calibrated for other weights (backbone fingerprint "
                                   f"{fingerprint[:12]}, these weights {own[:12]}): {remedy}")
    size = blob.get("input_size") or [0, 0]
    return Calibration(state=cast(dict[str, Tensor], state), fingerprint=fingerprint,
                       frames=int(blob.get("frames", 0)), sources=tuple(str(s) for s in blob.get("sources", [])),
                       input_size=(int(size[0]), int(size[1])))


# ----------------------------------------------------------------------------------------------------------
# Calibration frames and the whole `gsdt quantize` step.

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
BLIND_BENCHMARK = ("pets09", "vtest")  # never used for anything, calibration included


def _sequence_images(folder: Path) -> list[list[Path]]:
    """The frames of ``folder``: a MOT sequence (``img1/``), a folder of images, or a folder of such sequences
    (e.g. ``MOT17-mini`` -> ``train/MOT17-*/img1``), one list per sequence in name order."""
    if (folder / "img1").is_dir():
        folder = folder / "img1"
    own = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if own:
        return [own]
    out: list[list[Path]] = []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        out += _sequence_images(sub)
    return out


def calibration_frames(specs: Sequence[str], count: int) -> list[Path]:
    """``count`` frames spread evenly over the sequences ``specs`` (``PATH[:FIRST-LAST]``, 1-based frame numbers
    of each sequence, e.g. ``TUD-Stadtmitte:1-140``): the same share from each spec, evenly spaced in it.

    Raises:
        ValueError: a spec naming the blind benchmark (PETS09-S2L1 / vtest), a bad range, no frames, count < 1.
        FileNotFoundError: a path that is not a folder.
    """
    from gsdt_core.training.subsequence import parse_range_spec

    if count < 1:
        raise ValueError(f"calibration needs at least one frame, asked for {count}")
    if not specs:
        raise ValueError("name at least one calibration sequence (--calib SEQ[:FIRST-LAST])")
    pools: list[list[Path]] = []
    for spec in specs:
        path, first, last = parse_range_spec(spec)
        if any(b in str(path.resolve()).lower() for b in BLIND_BENCHMARK):
            raise ValueError(f"{spec}: PETS09-S2L1 (OpenCV's vtest.avi) is the blind benchmark and is never used, "
                             "not even for calibration")
        if not path.is_dir():
            raise FileNotFoundError(f"calibration sequence {spec}: expected a folder (a MOT sequence with img1/, "
                                    "a folder of images or of sequences), found none")
        pool: list[Path] = []
        for frames in _sequence_images(path):
            lo = 1 if first is None else first
            hi = len(frames) if last is None else last
            if first is not None and last is not None and last > len(frames):
                raise ValueError(f"{spec}: the sequence has {len(frames)} frames, asked for {first}-{last}")
            pool += frames[lo - 1:hi]
        if not pool:
            raise ValueError(f"calibration sequence {spec}: no .jpg/.png frames found")
        pools.append(pool)
    chosen: list[Path] = []
    for i, pool in enumerate(pools):
        share = count // len(pools) + (1 if i < count % len(pools) else 0)
        share = min(share, len(pool))
        if share:
            step = len(pool) / share
            chosen += [pool[int(j * step + step / 2)] for j in range(share)]
    return chosen


def quantize_weights(weights: Path | None, specs: Sequence[str], output: Path, frames: int = 32,
                     input_size: tuple[int, int] | None = None,
                     progress: Any = None) -> Calibration:
    """Calibrate the int8 backbone of the checkpoint ``weights`` (None: the bundled model) on ``frames`` frames
    of ``specs`` (letterboxed to the network input, ``input_size`` or the checkpoint's) and write the artefact
    to ``output``. ``progress(done, total)`` is called after each frame. Returns what was written."""
    import cv2

    from gsdt_core.letterbox import letterbox_image
    from gsdt_core.models.checkpoint import load_checkpoint
    from gsdt_core.weights import default_weights_path

    path = weights if weights is not None else default_weights_path()
    model, _ = load_checkpoint(path, map_location="cpu")
    model.eval()
    if not isinstance(model.backbone, MobileNetV2Backbone):
        raise ValueError(f"{path}: int8 supports the MobileNetV2 backbone of the light configurations; this "
                         f"checkpoint's backbone is {type(model.backbone).__name__} (config '{model.config.name}')")
    width, height = input_size or model.config.input_size
    files = calibration_frames(specs, frames)

    def batches() -> Iterator[Tensor]:
        for i, file in enumerate(files):
            image = cv2.imread(str(file), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"calibration frame {file} is not a readable image")
            chw, _ = letterbox_image(image, width, height)
            yield torch.from_numpy(chw)[None].contiguous(memory_format=torch.channels_last)
            if progress is not None:
                progress(i + 1, len(files))

    state = calibrate(model.backbone, batches())
    save_calibration(output, model.backbone, state, len(files), list(specs), (width, height))
    return load_calibration(output, model.backbone)
