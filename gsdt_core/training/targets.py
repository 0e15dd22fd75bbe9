"""CenterNet training targets of the GSDT detection and identity heads (the paper, Section III-A; stride r = 4).

For every person box ``(x1, y1, x2, y2)`` in network-input pixels, with centre ``c = ((x1 + x2) / 2, (y1 + y2) / 2)``
and feature-map size ``(w, h) = ((x2 - x1) / r, (y2 - y1) / r)``:

- location map: a Gaussian peak of value 1 at ``floor(c / r)`` with ``sigma = (2 * radius + 1) / 6``, where
  ``radius = max(0, int(gaussian_radius(h, w, 0.7)))`` (CornerNet/CenterNet); overlapping Gaussians combine by
  maximum (as the CenterNet code; the paper writes a sum, which would lift peaks above 1);
- size: ``(w, h)`` in feature-map units; refinement (offset): ``c / r - floor(c / r)``;
- identity: the global identity index, -1 = unknown (no identity loss);
- ``ind = y * W + x`` of the peak on the ``[H, W]`` feature map, ``mask`` = a real object in that slot.

Ignore regions (boxes) mark feature cells with no location loss at all (``hm_ignore``), except the cells that a
person's Gaussian covers: people standing in an ignore region are still learnt.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor


@dataclass(frozen=True)
class TargetSettings:
    """Target layout.

    Attributes:
        down_ratio: r, input pixels per feature cell.
        max_objects: K, slots per image; people beyond K (in input order) get no size/offset/id target (their
            heatmap peak is still drawn).
        min_overlap: IoU that a box shifted by ``radius`` must keep with the real one (CenterNet: 0.7).
    """

    down_ratio: int = 4
    max_objects: int = 256
    min_overlap: float = 0.7

    def __post_init__(self) -> None:
        if self.down_ratio < 1:
            raise ValueError(f"down_ratio must be >= 1, got {self.down_ratio}")
        if self.max_objects < 1:
            raise ValueError(f"max_objects must be >= 1, got {self.max_objects}")
        if not 0.0 < self.min_overlap < 1.0:
            raise ValueError(f"min_overlap must be in (0, 1), got {self.min_overlap}")


def gaussian_radius(height: float, width: float, min_overlap: float = 0.7) -> float:
    """CornerNet/CenterNet radius for a box of ``height x width`` (any unit; the result is in the same unit).

    The smallest of the three roots of the CornerNet code's quadratics (corner displacements that keep the IoU
    with the real box near ``min_overlap``), computed exactly as the public CenterNet/FairMOT code does, including
    its ``/ 2`` denominators, so that heatmaps match models trained with that code.
    """
    if height <= 0 or width <= 0:
        return 0.0
    hw_sum = height + width
    area = height * width
    b1 = hw_sum
    c1 = area * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1 * b1 - 4 * c1)) / 2
    a2, b2, c2 = 4.0, 2 * hw_sum, (1 - min_overlap) * area
    r2 = (b2 + math.sqrt(b2 * b2 - 4 * a2 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * hw_sum, (min_overlap - 1) * area
    r3 = (b3 + math.sqrt(b3 * b3 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def gaussian_sigma(radius: int) -> float:
    """CenterNet's ``sigma = diameter / 6`` with ``diameter = 2 * radius + 1``."""
    return (2 * radius + 1) / 6.0


def draw_gaussian(heatmap: np.ndarray, center: tuple[int, int], radius: int) -> None:
    """Draw ``exp(-d^2 / (2 sigma^2))`` (peak 1 at ``center = (x, y)``) into ``heatmap [H, W]`` in place, by
    maximum, within ``radius`` cells of the centre (clipped at the borders)."""
    if heatmap.ndim != 2:
        raise ValueError(f"draw_gaussian expects a [H, W] heatmap, got shape {heatmap.shape}")
    radius = max(0, int(radius))
    sigma = gaussian_sigma(radius)
    offsets = np.arange(-radius, radius + 1, dtype=np.float32)
    kernel = np.exp(-(offsets[None, :] ** 2 + offsets[:, None] ** 2) / (2 * sigma * sigma))
    x, y = center
    h, w = heatmap.shape
    left, right = min(x, radius), min(w - x, radius + 1)
    top, bottom = min(y, radius), min(h - y, radius + 1)
    if left + right <= 0 or top + bottom <= 0:
        return
    region = heatmap[y - top : y + bottom, x - left : x + right]
    patch = kernel[radius - top : radius + bottom, radius - left : radius + right]
    np.maximum(region, patch, out=region)


def _ignore_mask(ignore: np.ndarray, out_h: int, out_w: int, r: int) -> np.ndarray:
    """``[out_h, out_w] bool``: cells that overlap any ignore box ``[M, 4]`` (input pixels)."""
    mask = np.zeros((out_h, out_w), dtype=bool)
    for x1, y1, x2, y2 in ignore:
        c0, c1 = max(0, int(math.floor(x1 / r))), min(out_w, int(math.ceil(x2 / r)))
        r0, r1 = max(0, int(math.floor(y1 / r))), min(out_h, int(math.ceil(y2 / r)))
        if c1 > c0 and r1 > r0:
            mask[r0:r1, c0:c1] = True
    return mask


def build_image_targets(
    boxes: np.ndarray,
    ids: np.ndarray,
    ignore: np.ndarray,
    input_size: tuple[int, int],
    settings: TargetSettings = TargetSettings(),
) -> dict[str, np.ndarray]:
    """Targets of one image.

    Args:
        boxes: ``[N, 4]`` x1, y1, x2, y2 people in network-input pixels (inside the image).
        ids: ``[N] int64`` identity index, -1 = unknown.
        ignore: ``[M, 4]`` x1, y1, x2, y2 ignore regions in network-input pixels.
        input_size: ``(W, H)`` of the network input, multiples of ``down_ratio``.

    Returns:
        ``hm [1, H/r, W/r] float32``, ``hm_ignore [1, H/r, W/r] bool``, ``ind [K] int64``, ``mask [K] bool``,
        ``wh [K, 2] float32``, ``reg [K, 2] float32``, ``ids [K] int64`` (-1 in empty slots too).
    """
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    ignore = np.asarray(ignore, dtype=np.float32).reshape(-1, 4)
    if ids.shape[0] != boxes.shape[0]:
        raise ValueError(f"expected one id per box, got {boxes.shape[0]} boxes and {ids.shape[0]} ids")
    in_w, in_h = input_size
    r = settings.down_ratio
    if in_w % r or in_h % r:
        raise ValueError(f"input size must be a multiple of down_ratio={r}, got {in_w}x{in_h}")
    out_w, out_h = in_w // r, in_h // r
    k_max = settings.max_objects
    hm = np.zeros((out_h, out_w), dtype=np.float32)
    ind = np.zeros((k_max,), dtype=np.int64)
    mask = np.zeros((k_max,), dtype=bool)
    wh = np.zeros((k_max, 2), dtype=np.float32)
    reg = np.zeros((k_max, 2), dtype=np.float32)
    out_ids = np.full((k_max,), -1, dtype=np.int64)
    slot = 0
    for (x1, y1, x2, y2), ident in zip(boxes, ids, strict=True):
        bw, bh = (x2 - x1) / r, (y2 - y1) / r
        if bw <= 0 or bh <= 0:
            continue
        cx, cy = (x1 + x2) / (2 * r), (y1 + y2) / (2 * r)
        ix = min(max(int(math.floor(cx)), 0), out_w - 1)
        iy = min(max(int(math.floor(cy)), 0), out_h - 1)
        radius = max(0, int(gaussian_radius(bh, bw, settings.min_overlap)))
        draw_gaussian(hm, (ix, iy), radius)
        if slot < k_max:
            ind[slot] = iy * out_w + ix
            mask[slot] = True
            wh[slot] = (bw, bh)
            reg[slot] = (cx - ix, cy - iy)
            out_ids[slot] = ident
            slot += 1
    hm_ignore = _ignore_mask(ignore, out_h, out_w, r) & (hm <= 0)
    return {
        "hm": hm[None],
        "hm_ignore": hm_ignore[None],
        "ind": ind,
        "mask": mask,
        "wh": wh,
        "reg": reg,
        "ids": out_ids,
    }


def build_targets(
    boxes: Sequence[np.ndarray],
    ids: Sequence[np.ndarray],
    ignore: Sequence[np.ndarray],
    input_size: tuple[int, int],
    settings: TargetSettings = TargetSettings(),
) -> dict[str, Tensor]:
    """Targets of a batch of B images (per-image arguments as ``build_image_targets``).

    Returns:
        ``hm [B, 1, h, w] float32``, ``hm_ignore [B, 1, h, w] bool`` (True = no loss), ``ind [B, K] int64``
        (``y * w + x``), ``mask [B, K] bool``, ``wh [B, K, 2] float32`` (feature-map units), ``reg [B, K, 2]
        float32``, ``ids [B, K] int64`` (-1 = unknown identity); ``h, w = H / r, W / r``.
    """
    if not len(boxes) == len(ids) == len(ignore):
        raise ValueError(
            f"expected as many id and ignore arrays as box arrays, got {len(boxes)}, {len(ids)}, {len(ignore)}"
        )
    if len(boxes) == 0:
        raise ValueError("build_targets expects at least one image, got none")
    per_image = [build_image_targets(b, i, g, input_size, settings) for b, i, g in zip(boxes, ids, ignore, strict=True)]
    return {key: torch.from_numpy(np.stack([t[key] for t in per_image])) for key in per_image[0]}
