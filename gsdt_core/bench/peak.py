"""The machine's matmul peak, the yardstick of the benchmark's fractions."""

from __future__ import annotations

import time

import torch


def matmul_peak_gflops(dtype: torch.dtype = torch.bfloat16, size: int = 2048, seconds: float = 1.0,
                       device: str = "cpu") -> float:
    """Sustained GFLOP/s of ``size x size`` matrix products in ``dtype`` on all of torch's threads.

    The best of several timed rounds (each about ``seconds / 4``) after a warm-up, so that a short disturbance by
    another process lowers no figure; ``2 * size**3`` FLOPs per product.
    """
    dev = torch.device(device)
    a = torch.randn(size, size, device=dev).to(dtype)
    b = torch.randn(size, size, device=dev).to(dtype)
    out = torch.empty(size, size, device=dev, dtype=dtype)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    with torch.inference_mode():
        for _ in range(3):
            torch.mm(a, b, out=out)
        sync()
        start = time.perf_counter()
        torch.mm(a, b, out=out)
        sync()
        one = max(time.perf_counter() - start, 1e-6)
        reps = max(1, int(seconds / 4 / one))
        best = float("inf")
        deadline = time.perf_counter() + seconds
        while True:
            start = time.perf_counter()
            for _ in range(reps):
                torch.mm(a, b, out=out)
            sync()
            best = min(best, (time.perf_counter() - start) / reps)
            if time.perf_counter() > deadline:
                break
    return 2.0 * size ** 3 / best / 1e9


