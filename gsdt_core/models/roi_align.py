"""RoIAlign (He et al., Mask R-CNN) in plain PyTorch, vectorised over boxes.

Semantics follow the common ``aligned=True`` operator: box corners are scaled by ``spatial_scale`` and shifted by
half a pixel so that a box ``[x1, y1, x2, y2]`` in pixel-edge coordinates covers exactly the pixels it spans; each
output bin averages ``g x g`` bilinear samples taken at the centres of a regular sub-grid; a sample more than one
pixel outside the map is zero, one within a pixel of the border is clamped to it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gsdt_core.transfer import to_device


def _bilinear_gather(feat: Tensor, batch_idx: Tensor, y: Tensor, x: Tensor) -> Tensor:
    """Bilinear samples of ``feat [B, C, H, W]`` at points ``y, x [R, P]`` of images ``batch_idx [R]`` -> ``[R, P, C]``
    (float32 for a reduced-precision ``feat``)."""
    _, c, h, w = feat.shape
    valid = (y >= -1.0) & (y <= h) & (x >= -1.0) & (x <= w)
    y = y.clamp(min=0.0)
    x = x.clamp(min=0.0)
    y0 = y.floor().clamp(max=h - 1)
    x0 = x.floor().clamp(max=w - 1)
    y = torch.where(y0 >= h - 1, y0, y)
    x = torch.where(x0 >= w - 1, x0, x)
    y1 = (y0 + 1).clamp(max=h - 1)
    x1 = (x0 + 1).clamp(max=w - 1)
    ly, lx = y - y0, x - x0
    hy, hx = 1.0 - ly, 1.0 - lx
    flat = feat.permute(0, 2, 3, 1).reshape(-1, c)  # [B*H*W, C]
    base = (batch_idx.view(-1, 1) * (h * w))

    # Reduced-precision maps are read as they are and only the gathered rows are widened: the same values as
    # widening the whole map first, without copying it.
    dtype = torch.promote_types(feat.dtype, torch.float32)

    def at(yy: Tensor, xx: Tensor) -> Tensor:
        idx = base + yy.long() * w + xx.long()  # [R, P]
        return flat[idx.reshape(-1)].view(*idx.shape, c).to(dtype)

    out = (
        at(y0, x0) * (hy * hx).unsqueeze(-1)
        + at(y0, x1) * (hy * lx).unsqueeze(-1)
        + at(y1, x0) * (ly * hx).unsqueeze(-1)
        + at(y1, x1) * (ly * lx).unsqueeze(-1)
    )
    return out * valid.unsqueeze(-1).to(out.dtype)


def roi_align(
    feat: Tensor,
    boxes: Tensor,
    batch_idx: Tensor,
    output_size: int = 1,
    spatial_scale: float = 1.0,
    sampling_ratio: int = -1,
    aligned: bool = True,
) -> Tensor:
    """Crop ``[R, C, output_size, output_size]`` features from ``feat [B, C, H, W]`` (float32 from a bf16/fp16 map).

    Args:
        feat: the feature map.
        boxes: ``[R, 4]`` x1, y1, x2, y2 in input coordinates (multiplied by ``spatial_scale`` to reach the map);
            on the host (the sampling grid is laid out there) or on ``feat``'s device (adaptive sampling then
            reads the largest per-box count back from it).
        batch_idx: ``[R]`` int64, the image of ``feat`` each box belongs to (beside ``boxes``).
        output_size: bins per side.
        spatial_scale: map pixels per input pixel (1 / stride).
        sampling_ratio: samples per bin side; -1 chooses ``ceil(roi side / output_size)`` per box (adaptive).
        aligned: shift by -0.5 px (pixel-centre model); without it boxes are at least 1 px wide, as the legacy op.
    """
    r = boxes.shape[0]
    c = feat.shape[1]
    if r == 0:
        return feat.new_zeros((0, c, output_size, output_size), dtype=torch.promote_types(feat.dtype, torch.float32))
    boxes = boxes.to(torch.float32)
    offset = 0.5 if aligned else 0.0
    x1 = boxes[:, 0] * spatial_scale - offset
    y1 = boxes[:, 1] * spatial_scale - offset
    x2 = boxes[:, 2] * spatial_scale - offset
    y2 = boxes[:, 3] * spatial_scale - offset
    roi_w, roi_h = x2 - x1, y2 - y1
    if not aligned:
        roi_w, roi_h = roi_w.clamp(min=1.0), roi_h.clamp(min=1.0)
    bin_w, bin_h = roi_w / output_size, roi_h / output_size
    if sampling_ratio > 0:
        gw = torch.full((r,), sampling_ratio, device=boxes.device, dtype=torch.long)
        gh = gw.clone()
    else:
        gw = torch.ceil(roi_w / output_size).clamp(min=1).long()
        gh = torch.ceil(roi_h / output_size).clamp(min=1).long()
    g_max_w = int(gw.max().item()) if sampling_ratio <= 0 else sampling_ratio
    g_max_h = int(gh.max().item()) if sampling_ratio <= 0 else sampling_ratio
    # Sample grid [R, S, S', P, P'] padded to the largest per-box count; padded samples get zero weight.
    p = torch.arange(output_size, device=boxes.device, dtype=torch.float32)
    iy = torch.arange(g_max_h, device=boxes.device, dtype=torch.float32)
    ix = torch.arange(g_max_w, device=boxes.device, dtype=torch.float32)
    ys = (y1.view(r, 1, 1) + p.view(1, -1, 1) * bin_h.view(r, 1, 1)
          + (iy.view(1, 1, -1) + 0.5) * (bin_h / gh).view(r, 1, 1))  # [R, out, gh]
    xs = (x1.view(r, 1, 1) + p.view(1, -1, 1) * bin_w.view(r, 1, 1)
          + (ix.view(1, 1, -1) + 0.5) * (bin_w / gw).view(r, 1, 1))  # [R, out, gw]
    wy = (iy.view(1, 1, -1) < gh.view(r, 1, 1)).float()
    wx = (ix.view(1, 1, -1) < gw.view(r, 1, 1)).float()
    yy = ys.view(r, output_size, 1, g_max_h, 1).expand(r, output_size, output_size, g_max_h, g_max_w)
    xx = xs.view(r, 1, output_size, 1, g_max_w).expand(r, output_size, output_size, g_max_h, g_max_w)
    weight = (wy.view(r, 1, 1, g_max_h, 1) * wx.view(r, 1, 1, 1, g_max_w)).expand_as(yy)
    # The sample grid is computed where the boxes are (on the host in the pipeline: the sample counts above are
    # read back without a device sync) and goes to the map's device for the gather.
    dev = feat.device
    vals = _bilinear_gather(feat, to_device(batch_idx, dev), to_device(yy.reshape(r, -1), dev),
                            to_device(xx.reshape(r, -1), dev))  # [R, P, C]
    vals = vals.view(r, output_size, output_size, g_max_h * g_max_w, c)
    weight = to_device(weight.reshape(r, output_size, output_size, g_max_h * g_max_w, 1), dev).to(vals.dtype)
    count = to_device(gh * gw, dev).to(vals.dtype).view(r, 1, 1, 1)
    out = (vals * weight).sum(dim=3) / count  # [R, out, out, C]
    return out.permute(0, 3, 1, 2).contiguous()

