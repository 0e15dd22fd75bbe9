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


def _axis_weights(pos: Tensor, used: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """Bilinear weights along one axis of samples at ``pos [R, out, g]`` (map coordinates) on a map ``size``
    lines long: ``(weights [R, out, S], first [R])`` where ``weights[r, p, s]`` is the summed weight of bin p's
    samples on line ``first[r] + s`` (S lines cover every box). ``used [R, out, g]``: samples that count (within
    the box's own sample count); a sample more than one line outside the map weighs 0, one within a line of the
    border is clamped to it."""
    used = used & (pos >= -1.0) & (pos <= size)
    pos = pos.clamp(min=0.0)
    p0 = pos.floor().clamp(max=size - 1)
    pos = torch.where(p0 >= size - 1, p0, pos)
    p1 = (p0 + 1).clamp(max=size - 1)
    frac = (pos - p0) * used
    w0, w1 = used.to(pos.dtype) - frac, frac
    r = pos.shape[0]
    first = p0.view(r, -1).amin(dim=1)  # [R]
    span = int((p1.view(r, -1).amax(dim=1) - first).max().item()) + 1  # r > 0: roi_align returns early
    local0 = (p0 - first.view(r, 1, 1)).long()
    local1 = (p1 - first.view(r, 1, 1)).long()
    weights = pos.new_zeros((r, pos.shape[1], span))
    weights.scatter_add_(2, local0, w0).scatter_add_(2, local1, w1)
    return weights, first.long()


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
    # Bilinear sampling is separable and each bin averages its samples, so a bin is a weighted sum of the map's
    # pixels with weights (rows) x (columns): out[r, :, p, q] = sum_y,x Wy[r, p, y] Wx[r, q, x] feat[:, y, x] / n.
    # The weights are laid out where the boxes are (on the host in the pipeline: the sizes below are read back
    # without a device sync); the map is read once per box, over the box's own rows and columns only.
    wy, y0 = _axis_weights(ys, (iy.view(1, 1, -1) < gh.view(r, 1, 1)).expand_as(ys), feat.shape[2])  # [R, out, Sy]
    wx, x0 = _axis_weights(xs, (ix.view(1, 1, -1) < gw.view(r, 1, 1)).expand_as(xs), feat.shape[3])  # [R, out, Sx]
    sy, sx = wy.shape[2], wx.shape[2]
    h, w = feat.shape[2:]
    dev = feat.device
    rows = (y0.view(r, 1) + torch.arange(sy, device=boxes.device)).clamp(max=h - 1)  # [R, Sy] (weight 0 past h)
    cols = (x0.view(r, 1) + torch.arange(sx, device=boxes.device)).clamp(max=w - 1)  # [R, Sx]
    cells = (batch_idx.view(r, 1, 1) * h + rows.view(r, sy, 1)) * w + cols.view(r, 1, sx)  # [R, Sy, Sx]
    flat = feat.permute(0, 2, 3, 1).reshape(-1, c)  # [B*H*W, C], a view when channels-last
    # Reduced-precision maps are read as they are and only the rows read are widened.
    dtype = torch.promote_types(feat.dtype, torch.float32)
    patch = flat[to_device(cells.reshape(-1), dev)].to(dtype).view(r, sy, sx * c)  # [R, Sy, Sx*C]
    wy, wx = to_device(wy, dev).to(dtype), to_device(wx, dev).to(dtype)
    by_rows = torch.bmm(wy, patch).view(r, output_size, sx, c)  # [R, P, Sx, C]: rows summed per bin row p
    by_cols = by_rows.transpose(1, 2).reshape(r, sx, output_size * c)  # [R, Sx, P*C]
    out = torch.bmm(wx, by_cols).view(r, output_size, output_size, c).transpose(1, 2)  # [R, P, Q, C]
    out = out / to_device(gh * gw, dev).to(dtype).view(r, 1, 1, 1)
    return out.permute(0, 3, 1, 2).contiguous()

