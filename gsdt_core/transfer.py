"""Host-to-device copies that do not make the host wait for the device.

On CUDA a copy from pageable host memory first waits for the work already queued on the stream (a host-device
sync in the middle of a step: the host would wait for the backbone before it could hand over the graph); from
pinned memory with ``non_blocking=True`` it is queued behind that work and the host goes on.
"""

from __future__ import annotations

import torch
from torch import Tensor


def to_device(t: Tensor, device: torch.device | str) -> Tensor:
    """``t`` on ``device``: a host tensor goes to CUDA through (cached) pinned memory without blocking; on the
    same device it is returned as it is."""
    device = torch.device(device)
    if t.device.type == "cpu" and device.type == "cuda":
        return t.pin_memory().to(device, non_blocking=True)
    return t.to(device)
