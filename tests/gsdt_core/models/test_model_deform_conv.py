import torch
import torch.nn.functional as F

from gsdt_core.models.deform_conv import ModulatedDeformConv2d, deform_conv2d


def test_zero_offsets_full_mask_equal_a_plain_convolution() -> None:
    x = torch.randn(2, 3, 7, 9)
    w = torch.randn(4, 3, 3, 3)
    b = torch.randn(4)
    off = torch.zeros(2, 18, 7, 9)
    mask = torch.ones(2, 9, 7, 9)
    torch.testing.assert_close(deform_conv2d(x, off, mask, w, b), F.conv2d(x, w, b, padding=1), atol=1e-4, rtol=1e-4)


def test_integer_offset_shifts_the_sampling_and_mask_scales_taps() -> None:
    x = torch.randn(1, 2, 8, 8)
    w = torch.randn(3, 2, 3, 3)
    # Every tap moved one pixel right (dx = +1 at odd channels): output (y, x) reads input columns x .. x + 2,
    # i.e. a convolution over the map padded 0 on the left and 2 on the right (zeros outside the map).
    off = torch.zeros(1, 18, 8, 8)
    off[:, 1::2] = 1.0
    mask = torch.ones(1, 9, 8, 8)
    expected = F.conv2d(F.pad(x, (0, 2, 1, 1)), w)
    torch.testing.assert_close(deform_conv2d(x, off, mask, w, None), expected, atol=1e-4, rtol=1e-4)
    # A mask of 0.5 halves the output (no bias).
    torch.testing.assert_close(deform_conv2d(x, off * 0, mask * 0.5, w, None), 0.5 * F.conv2d(x, w, padding=1),
                               atol=1e-4, rtol=1e-4)


def test_module_starts_as_half_masked_conv_and_takes_gradients() -> None:
    m = ModulatedDeformConv2d(3, 5)
    x = torch.randn(1, 3, 6, 6, requires_grad=True)
    y = m(x)
    torch.testing.assert_close(y, 0.5 * F.conv2d(x, m.weight, None, padding=1) + m.bias.view(1, -1, 1, 1),
                               atol=1e-4, rtol=1e-4)
    y.sum().backward()
    assert m.conv_offset_mask.weight.grad is not None and x.grad is not None
