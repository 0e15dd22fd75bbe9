import math

import pytest
import torch

from gsdt_core.models.roi_align import roi_align


def test_roi_align_on_a_linear_map_gives_the_value_at_the_box_centre() -> None:
    # f(y, x) = x + 10 y at pixel centres; bilinear sampling reproduces a linear map exactly, so the 1x1 bin
    # average of samples symmetric around the centre equals f at the box centre (aligned: -0.5 px).
    h, w = 8, 10
    ys, xs = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    feat = (xs + 10 * ys).view(1, 1, h, w)
    boxes = torch.tensor([[2.0, 1.0, 6.0, 5.0], [1.0, 2.0, 4.0, 3.0]])
    out = roi_align(feat, boxes, torch.tensor([0, 0]), output_size=1, spatial_scale=1.0, sampling_ratio=-1)
    # centres (4, 3) and (2.5, 2.5) in edge coordinates -> (3.5, 2.5), (2.0, 2.0) in pixel-centre coordinates.
    torch.testing.assert_close(out.view(-1), torch.tensor([3.5 + 25.0, 2.0 + 20.0]))


def test_roi_align_hand_computed_nonlinear_case() -> None:
    # 2x2 map [[0, 1], [2, 7]], box [0, 0, 2, 2], 1 bin, 2x2 samples at (0.0, 0.0), (0.0, 1.0), (1.0, 0.0),
    # (1.0, 1.0) after the -0.5 shift: (y, x) = 0.5 - 0.5 = 0 and 1.5 - 0.5 = 1 -> exactly the four pixels.
    feat = torch.tensor([[[[0.0, 1.0], [2.0, 7.0]]]])
    out = roi_align(feat, torch.tensor([[0.0, 0.0, 2.0, 2.0]]), torch.tensor([0]), 1, 1.0, 2)
    assert out.item() == (0 + 1 + 2 + 7) / 4
    # One sample per bin at the box centre (1, 1) -> (0.5, 0.5): bilinear = (0 + 1 + 2 + 7) / 4 as well; and a
    # box [0, 0, 1, 2] with 1 sample: centre (x, y) = (0.5, 1) -> (0, 0.5): 0.5 * 0 + 0.5 * 2 = 1.
    out = roi_align(feat, torch.tensor([[0.0, 0.0, 1.0, 2.0]]), torch.tensor([0]), 1, 1.0, 1)
    assert out.item() == 1.0


def test_roi_align_scale_batches_bins_and_outside() -> None:
    feat = torch.arange(2 * 3 * 4 * 4, dtype=torch.float32).view(2, 3, 4, 4)
    # Stride 4: a box [0, 0, 8, 8] in input pixels covers map pixels 0..1 of image 1.
    out = roi_align(feat, torch.tensor([[0.0, 0.0, 8.0, 8.0]]), torch.tensor([1]), 1, 0.25, 2)
    expected = feat[1, :, 0:2, 0:2].mean(dim=(1, 2))
    torch.testing.assert_close(out.view(3), expected)
    # 2x2 bins of a box covering the whole map each average their quadrant.
    out = roi_align(feat, torch.tensor([[0.0, 0.0, 4.0, 4.0]]), torch.tensor([0]), 2, 1.0, 2)
    torch.testing.assert_close(out[0, 0], feat[0, 0].view(2, 2, 2, 2).permute(0, 2, 1, 3).mean(dim=(2, 3)))
    # Far outside the map: zeros.
    out = roi_align(feat, torch.tensor([[40.0, 40.0, 50.0, 50.0]]), torch.tensor([0]), 1, 1.0, 2)
    assert float(out.abs().sum()) == 0.0
    assert roi_align(feat, torch.zeros((0, 4)), torch.zeros((0,), dtype=torch.long)).shape == (0, 3, 1, 1)


def _reference(feat: torch.Tensor, box: list[float], b: int, out: int, scale: float, ratio: int) -> torch.Tensor:
    """RoIAlign (aligned) one sample at a time: bilinear at each sample, zero more than a pixel outside the
    map, clamped within a pixel of the border; each bin the mean of its samples. -> [C, out, out]"""
    _, c, h, w = feat.shape
    x1, y1, x2, y2 = (v * scale - 0.5 for v in box)
    bw, bh = (x2 - x1) / out, (y2 - y1) / out
    gw = ratio if ratio > 0 else max(1, math.ceil((x2 - x1) / out))
    gh = ratio if ratio > 0 else max(1, math.ceil((y2 - y1) / out))

    def sample(y: float, x: float) -> torch.Tensor:
        if y < -1.0 or y > h or x < -1.0 or x > w:
            return torch.zeros(c)
        y, x = max(y, 0.0), max(x, 0.0)
        y0, x0 = min(math.floor(y), h - 1), min(math.floor(x), w - 1)
        y = float(y0) if y0 >= h - 1 else y
        x = float(x0) if x0 >= w - 1 else x
        y1_, x1_ = min(y0 + 1, h - 1), min(x0 + 1, w - 1)
        ly, lx = y - y0, x - x0
        f = feat[b].double()
        return ((1 - ly) * (1 - lx) * f[:, y0, x0] + (1 - ly) * lx * f[:, y0, x1_]
                + ly * (1 - lx) * f[:, y1_, x0] + ly * lx * f[:, y1_, x1_])

    res = torch.zeros(c, out, out, dtype=torch.float64)
    for p in range(out):
        for q in range(out):
            acc = torch.zeros(c, dtype=torch.float64)
            for i in range(gh):
                for j in range(gw):
                    acc += sample(y1 + p * bh + (i + 0.5) * bh / gh, x1 + q * bw + (j + 0.5) * bw / gw)
            res[:, p, q] = acc / (gh * gw)
    return res


@pytest.mark.parametrize("out, ratio", [(1, -1), (2, -1), (3, 2)])
def test_roi_align_matches_a_sample_by_sample_reference(out: int, ratio: int) -> None:
    torch.manual_seed(3)
    feat = torch.randn(2, 5, 9, 11)
    boxes = [[3.0, 2.0, 30.0, 20.0], [-6.0, -5.0, 9.0, 13.0], [20.0, 14.0, 47.0, 39.0], [38.0, 30.0, 60.0, 50.0],
             [10.0, 10.0, 10.5, 11.0]]  # inside, over the top-left border, over the bottom-right, outside, tiny
    index = [0, 1, 1, 0, 1]
    got = roi_align(feat, torch.tensor(boxes), torch.tensor(index), out, 0.25, ratio)
    for r, (box, b) in enumerate(zip(boxes, index, strict=True)):
        torch.testing.assert_close(got[r].double(), _reference(feat, box, b, out, 0.25, ratio), atol=1e-5, rtol=1e-5)
    # a bf16 map is read as it is and widened: the reference on the same (rounded) values
    half = feat.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    got = roi_align(half, torch.tensor(boxes), torch.tensor(index), out, 0.25, ratio)
    assert got.dtype == torch.float32
    for r, (box, b) in enumerate(zip(boxes, index, strict=True)):
        torch.testing.assert_close(got[r].double(), _reference(half.float(), box, b, out, 0.25, ratio),
                                   atol=1e-5, rtol=1e-5)
