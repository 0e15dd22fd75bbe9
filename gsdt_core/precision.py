"""Numeric precision of inference: fp32, or bf16/fp16 autocast where the hardware runs it fast.

Decoding, association and the Kalman filter always run in float32 (``decode`` casts); only the network runs in
reduced precision.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Precision:
    """How the network runs: autocast dtype (None = fp32) and memory format."""

    name: str
    dtype: torch.dtype | None
    channels_last: bool


def cpu_has_fast_bf16() -> bool:
    """True when this CPU has native bf16 matrix units (AMX or AVX-512 BF16), as oneDNN reports them."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_precision(name: str, device: torch.device) -> Precision:
    """``"fp32" | "bf16" | "fp16" | "auto"`` -> a Precision; ``auto`` falls back to fp32 without fast bf16."""
    name = name.lower()
    if name == "auto":
        if device.type == "cuda":
            name = "bf16" if torch.cuda.is_bf16_supported() else "fp16"
        else:
            name = "bf16" if cpu_has_fast_bf16() else "fp32"
    if name == "fp32":
        return Precision("fp32", None, channels_last=False)
    if name == "bf16":
        return Precision("bf16", torch.bfloat16, channels_last=True)
    if name == "fp16":
        if device.type != "cuda":
            raise ValueError("fp16 inference is only supported on CUDA; use bf16 or fp32 on a CPU")
        return Precision("fp16", torch.float16, channels_last=True)
    raise ValueError(f"unknown precision {name!r}; expected fp32, bf16, fp16 or auto")


def autocast_context(precision: Precision, device: torch.device) -> contextlib.AbstractContextManager:
    if precision.dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=precision.dtype)
