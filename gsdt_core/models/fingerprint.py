"""What a network is, as one string: the SHA-256 of its parameters and buffers (names, dtypes, shapes, bytes).

Two modules with the same fingerprint compute the same function; anything computed by one (a calibration of its
activations, the embeddings and tracklet features a stream carries) belongs to that fingerprint and no other.
"""

from __future__ import annotations

import hashlib

import torch
from torch import nn


def state_fingerprint(module: nn.Module) -> str:
    """SHA-256 (64 hex digits) of ``module``'s state dict, in key order: names, dtypes, shapes and bytes."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        t = tensor.detach().cpu().contiguous().reshape(-1)
        digest.update(name.encode())
        digest.update(str(t.dtype).encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return digest.hexdigest()
