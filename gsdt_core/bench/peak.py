"""The machine's matmul peak, the yardstick of the benchmark's fractions."""

from __future__ import annotations

import time
from collections.abc import Callable

import torch

from gsdt_core.fastpath.linear import PackedWeight, affine


def matmul_peaks(dtype: torch.dtype = torch.bfloat16, size: int = 2048, seconds: float = 1.0,
                 device: str = "cpu") -> dict[str, float]:
    """Sustained GFLOP/s of ``size x size`` matrix products in ``dtype`` on all of torch's threads, per kernel:
    ``torch.mm`` (the BLAS PyTorch was built with; oneDNN for bf16 on a CPU) and, on a CPU, oneDNN's inner product
    with its weight packed (``fastpath.linear``, what the fast path's products run), which on the AMD EPYC hosts
    measured here is 2.3x MKL's fp32 and 1.15x ``torch.mm``'s bf16.

    Each the best of several timed rounds (about ``seconds / 4`` each, ``seconds`` a kernel) after a warm-up, so
    that a short disturbance by another process lowers no figure; ``2 * size**3`` FLOPs per product.
    """
    dev = torch.device(device)
    a = torch.randn(size, size, device=dev).to(dtype)
    b = torch.randn(size, size, device=dev).to(dtype)
    out = torch.empty(size, size, device=dev, dtype=dtype)
    kernels: dict[str, Callable[[], object]] = {"torch.mm": lambda: torch.mm(a, b, out=out)}
    if dev.type == "cpu":
        packed = PackedWeight(size)
        kernels["onednn"] = lambda: affine(a, b, packed=packed, min_rows=0)
    with torch.inference_mode():
        return {name: _best_gflops(run, size, seconds, dev) for name, run in kernels.items()}


def matmul_peak_gflops(dtype: torch.dtype = torch.bfloat16, size: int = 2048, seconds: float = 1.0,
                       device: str = "cpu") -> float:
    """The higher of ``matmul_peaks``: the fastest ``size x size`` product this machine runs in ``dtype``."""
    return max(matmul_peaks(dtype, size, seconds, device).values())


def _best_gflops(run: Callable[[], object], size: int, seconds: float, dev: torch.device) -> float:
    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    for _ in range(3):
        run()
    sync()
    start = time.perf_counter()
    run()
    sync()
    one = max(time.perf_counter() - start, 1e-6)
    reps = max(1, int(seconds / 4 / one))
    best = float("inf")
    deadline = time.perf_counter() + seconds
    while True:
        start = time.perf_counter()
        for _ in range(reps):
            run()
        sync()
        best = min(best, (time.perf_counter() - start) / reps)
        if time.perf_counter() > deadline:
            break
    return 2.0 * size ** 3 / best / 1e9
