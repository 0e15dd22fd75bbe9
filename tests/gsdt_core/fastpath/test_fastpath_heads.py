"""The sparse heads (gsdt_core.fastpath.heads) give the dense heads' detections."""

from __future__ import annotations

import pytest
import torch

from gsdt_core.decode import decode, top_peaks
from gsdt_core.fastpath.heads import FusedHeadSet
from gsdt_core.models.heads import HeadSet


@pytest.mark.parametrize("kernel", [1, 3])
@pytest.mark.parametrize("channels_last", [True, False])
def test_sparse_heads_give_the_dense_heads_detections(kernel: int, channels_last: bool) -> None:
    """FusedHeadSet.detect reads wh / reg / id only at the peaks: the detections equal decode() of the original
    heads' dense maps, peaks on the border (where the k x k neighbourhood is padded) included."""
    torch.manual_seed(3)
    heads = HeadSet(16, 24, 12, kernel=kernel).eval()
    with torch.no_grad():
        for m in heads.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.bias.normal_(0.0, 0.3)
    feat = torch.randn(2, 16, 20, 28)
    if channels_last:
        feat = feat.contiguous(memory_format=torch.channels_last)
    fused = FusedHeadSet(heads, torch.float32, channels_last=True)
    with torch.inference_mode():
        ref = decode(heads(feat), k=32, down_ratio=4)
        got = fused.detect(feat, 32, 4)
    torch.testing.assert_close(got.scores, ref.scores, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got.boxes, ref.boxes, atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(got.embeddings, ref.embeddings, atol=1e-4, rtol=1e-4)
    _, inds = top_peaks(heads.hm(feat), 32)
    ys, xs = inds // 28, inds % 28
    assert bool(((ys == 0) | (ys == 19) | (xs == 0) | (xs == 27)).any()), "no peak on the border was tested"
