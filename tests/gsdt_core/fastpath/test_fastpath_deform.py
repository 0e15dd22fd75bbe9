"""The fast deformable convolution (gsdt_core.fastpath.deform) computes the reference DCNv2."""

from __future__ import annotations

import pytest
import torch

from gsdt_core.fastpath.deform import FastDeformConv
from gsdt_core.models.deform_conv import ModulatedDeformConv2d


@pytest.mark.parametrize("offset_scale", [1.0, 8.0], ids=["near", "far-outside"])
def test_fast_deformable_conv_matches_the_plain_one(offset_scale: float) -> None:
    torch.manual_seed(1)
    dcn = ModulatedDeformConv2d(8, 6).eval()
    with torch.no_grad():
        dcn.conv_offset_mask.weight.normal_(0.0, 0.3)
        dcn.conv_offset_mask.bias.normal_(0.0, offset_scale)
        dcn.bias.normal_()
    fast = FastDeformConv(dcn, None, None, torch.float32, channels_last=True)
    x = torch.randn(2, 8, 11, 13)
    with torch.inference_mode():
        expected = dcn(x)
        torch.testing.assert_close(fast(x), expected, atol=1e-4, rtol=1e-4)  # embedding_bag sampling (CPU)
        fast.BAND_BYTES = 7 * 9 * 8 * 4  # bands of 7 output pixels: 286 = 40 x 7 + 6, across rows and images
        torch.testing.assert_close(fast(x), expected, atol=1e-4, rtol=1e-4)
        om = fast.offset_conv(x)
        assert om.shape[1] == 32  # 27 offset and mask channels padded to a multiple of 16, the padding zero
        assert not om[:, 27:].any()
        torch.testing.assert_close(fast._deform_grid(x, om), expected, atol=1e-4, rtol=1e-4)  # the CUDA path
