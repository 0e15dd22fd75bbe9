"""Numeric precision of inference: fp32, or bf16/fp16 autocast where the hardware runs it fast.

Decoding, association and the Kalman filter always run in float32 (``decode`` casts); only the network runs in
reduced precision.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported where it is used, so that parsing a precision name does not load it
    import torch


@dataclass(frozen=True)
class Precision:
    """How the network runs: autocast dtype (None = fp32) and memory format."""

    name: str
    dtype: torch.dtype | None
    channels_last: bool


def cpu_has_fast_bf16() -> bool:
    """True when oneDNN runs bf16 convolutions on this CPU: AVX-512 (BW, VL, DQ; natively with AVX512-BF16 or
    AMX) or AVX-NE-CONVERT. An AVX2-only CPU (e.g. AMD Zen 3) has no bf16 path at all: ``bf16`` is refused there
    and ``auto`` does not choose it."""
    import torch

    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_precision(name: str, device: torch.device) -> Precision:
    """``"fp32" | "bf16" | "fp16" | "auto"`` -> a Precision; ``auto`` falls back to fp32 without fast bf16."""
    import torch

    name = name.lower()
    if name == "auto":
        if device.type == "cuda":
            name = "bf16" if torch.cuda.is_bf16_supported() else "fp16"
        else:
            name = "bf16" if cpu_has_fast_bf16() else "fp32"
    if name == "fp32":
        return Precision("fp32", None, channels_last=False)
    if name == "int8":  # the backbone in int8 (gsdt_core.quantization), everything after it in fp32
        if device.type != "cpu":
            raise ValueError(f"int8 inference runs on the CPU (oneDNN), not on {device.type}; use bf16 or fp16 there")
        return Precision("int8", None, channels_last=True)
    if name == "bf16":
        if device.type == "cpu" and not cpu_has_fast_bf16():
            raise ValueError(
                "bf16 is not available on this CPU: oneDNN's bf16 convolutions need AVX-512 (BW, VL, DQ), AMX or "
                f"AVX-NE-CONVERT, and PyTorch reports {torch.backends.cpu.get_cpu_capability()}; use auto, fp32 "
                "or int8")
        return Precision("bf16", torch.bfloat16, channels_last=True)
    if name == "fp16":
        if device.type != "cuda":
            raise ValueError("fp16 inference is only supported on CUDA; use bf16 or fp32 on a CPU")
        return Precision("fp16", torch.float16, channels_last=True)
    raise ValueError(f"unknown precision {name!r}; expected fp32, bf16, fp16, int8 or auto")


# What a user names (CLI --precision, GSDT_PRECISION): a precision, and "-mixed" to keep the graph, the GNN
# layers, the heads (and MobileNetV2's FPN neck) in fp32 while the encoder runs in bf16/fp16. "auto" is int8 on a
# CPU where the light weights have a fitting calibration artefact (the Engine decides: pipeline._auto_int8), else
# bf16-mixed where bf16 is fast (fp16-mixed on a GPU without bf16), else fp32: on TUD-Stadtmitte all-bf16 heads
# moved HOTA by more than the 0.5 we allow, the mixed path did not (issue 6 note).
# "int8": the light backbone quantized (static, calibrated: gsdt_core.quantization), the graph, GNN and heads in
# fp32; it needs the weights' calibration artefact (``gsdt quantize``). Part of "auto" where that artefact exists:
# it keeps HOTA within 1 point of fp32 on the validation views and is the fastest step (README, "int8").
PRECISION_MODES = ("auto", "fp32", "bf16", "bf16-mixed", "fp16", "fp16-mixed", "int8")

# The one default of both front ends: the service (GSDT_PRECISION) and ``gsdt track --precision``, so that a file
# tracked offline and the same frames streamed to a default server run the same network numerics (issue 13).
DEFAULT_PRECISION_MODE = "auto"


def parse_precision_mode(mode: str) -> tuple[str, bool]:
    """``"bf16-mixed"`` -> ``("bf16", True)``; ``"auto"`` -> ``("auto", True)``; ``"fp32"`` -> ``("fp32", False)``.

    The pair is ``Engine``'s ``precision`` and ``mixed`` arguments. Raises ValueError naming the valid modes.
    """
    text = mode.strip().lower()
    if text not in PRECISION_MODES:
        raise ValueError(f"unknown precision {mode!r}; expected one of {', '.join(PRECISION_MODES)}")
    if text == "auto":
        return "auto", True
    name, _, suffix = text.partition("-")
    return name, suffix == "mixed"


def autocast_context(precision: Precision, device: torch.device) -> contextlib.AbstractContextManager:
    import torch

    if precision.dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=precision.dtype)
