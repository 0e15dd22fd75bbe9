"""Helpers shared by the model tests (imported by module name, as pytest puts this folder on sys.path)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

REPO = Path(__file__).resolve().parents[3]
# shared/ beside the checkout (/work/main -> /work/shared) or above it (a worktree /work/wt/NAME -> /work/shared)
OFFICIAL_KEYS = next(
    (p / "shared" / "gsdt_official_state_dict_keys.tsv" for p in REPO.parents
     if (p / "shared" / "gsdt_official_state_dict_keys.tsv").is_file()),
    REPO.parent / "shared" / "gsdt_official_state_dict_keys.tsv",
)


class TinyBackbone(nn.Module):
    """A real (small) stride-4 feature extractor, passed into GSDT like any backbone."""

    def __init__(self, out_channels: int = 16) -> None:
        super().__init__()
        self.out_channels = out_channels
        self.net = nn.Sequential(
            nn.Conv2d(3, 8, 3, stride=2, padding=1), nn.BatchNorm2d(8), nn.ReLU(),
            nn.Conv2d(8, out_channels, 3, stride=2, padding=1), nn.BatchNorm2d(out_channels), nn.ReLU(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def official_key_shapes() -> dict[str, tuple[int, ...]]:
    if not OFFICIAL_KEYS.is_file():
        pytest.skip(f"{OFFICIAL_KEYS} not available")
    out: dict[str, tuple[int, ...]] = {}
    for line in OFFICIAL_KEYS.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        key, shape, _dtype = line.split("\t")
        out[key] = () if shape == "scalar" else tuple(int(s) for s in shape.split("x"))
    return out
