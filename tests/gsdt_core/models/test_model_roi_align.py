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
