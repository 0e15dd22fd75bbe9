"""The fast path's affine products (gsdt_core.fastpath.linear) give torch.addmm's values, through oneDNN on a
CPU at inference and through addmm where gradients are wanted; a packed weight follows its tensor."""

from __future__ import annotations

import pytest
import torch

from gsdt_core.bench.peak import matmul_peaks
from gsdt_core.fastpath import linear
from gsdt_core.fastpath.linear import PackedWeight, affine

TOLERANCE = {torch.float32: 1e-5, torch.bfloat16: 2e-2}  # relative to the largest value


def _close(got: torch.Tensor, want: torch.Tensor, dtype: torch.dtype) -> None:
    assert got.shape == want.shape and got.dtype == want.dtype
    if not want.numel():
        return
    scale = want.float().abs().max().clamp(min=1.0)
    assert ((got.float() - want.float()).abs().max() / scale).item() <= TOLERANCE[dtype]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("relu", [False, True])
def test_affine_gives_addmm_values(dtype: torch.dtype, relu: bool) -> None:
    """Strided views as they come in the heads (a slice of the hidden rows, a transposed weight), with and
    without a bias and the fused ReLU; rows from none to a band's."""
    torch.manual_seed(0)
    hidden = torch.randn(700, 192).to(dtype)
    x = hidden[:, 64:]  # [700, 128], a strided view
    weight = torch.randn(5, 128).to(dtype).t()  # [128, 5], a transposed view
    bias = torch.randn(5).to(dtype)
    with torch.inference_mode():
        assert linear._onednn(x, weight, bias, min_rows=0) == linear._onednn_linear_available()
        assert not linear._onednn(x, weight, bias)  # 700 rows: fewer than ONEDNN_MIN_ROWS, addmm
        for rows in (0, 1, 17, 700):
            for min_rows in (0, linear.ONEDNN_MIN_ROWS):  # through oneDNN, through addmm
                want = torch.addmm(bias, x[:rows], weight)
                want = want.relu() if relu else want
                _close(affine(x[:rows], weight, bias, relu=relu, min_rows=min_rows), want, dtype)
                want = x[:rows] @ weight
                _close(affine(x[:rows], weight, relu=relu, min_rows=min_rows), want.relu() if relu else want, dtype)
    assert (affine(x, weight, bias, relu=True, min_rows=0) >= 0).all()


def test_a_frame_sized_product_goes_through_onednn() -> None:
    """From ONEDNN_MIN_ROWS rows (a frame's pixels, a DCN band) the product is oneDNN's, below it addmm's."""
    x, weight = torch.randn(linear.ONEDNN_MIN_ROWS, 8), torch.randn(8, 4)
    with torch.inference_mode():
        assert linear._onednn(x, weight, None) == linear._onednn_linear_available()
        assert not linear._onednn(x[:-1], weight, None)
        _close(affine(x, weight), x @ weight, torch.float32)


def test_affine_keeps_autograd() -> None:
    """With gradients enabled it is addmm (oneDNN's inference kernel has no backward): the gradients flow."""
    x = torch.randn(8, 4, requires_grad=True)
    weight = torch.randn(4, 3, requires_grad=True)
    bias = torch.randn(3)
    assert not linear._onednn(x, weight, bias)
    y = affine(x, weight, bias, relu=True)
    y.sum().backward()
    assert x.grad is not None and weight.grad is not None
    assert torch.allclose(y, torch.addmm(bias, x, weight).relu())


def test_packed_weight_follows_its_tensor() -> None:
    """The packed copy is made once and again when the weight is changed in place or is another tensor."""
    torch.manual_seed(1)
    x = torch.randn(300, 64)
    weight, bias = torch.randn(64, 32), torch.randn(32)
    packed = PackedWeight(rows=256)
    with torch.inference_mode():
        _close(affine(x, weight, bias, packed=packed, min_rows=0), torch.addmm(bias, x, weight), torch.float32)
        first = packed._copy
        affine(x[:7], weight, bias, packed=packed, min_rows=0)
        assert packed._copy is first  # the same weight: not reordered again
        weight.mul_(-2.0)
        _close(affine(x, weight, bias, packed=packed, min_rows=0), torch.addmm(bias, x, weight), torch.float32)
        other = torch.randn(64, 32)
        _close(affine(x, other, bias, packed=packed, min_rows=0), torch.addmm(bias, x, other), torch.float32)


def test_matmul_peaks_name_each_kernel() -> None:
    peaks = matmul_peaks(torch.float32, size=256, seconds=0.05)
    assert set(peaks) == {"torch.mm", "onednn"} and all(v > 0 for v in peaks.values())


def test_a_refused_dtype_falls_back_to_addmm(monkeypatch: pytest.MonkeyPatch) -> None:
    """A CPU build whose oneDNN refuses a product (no kernel for its dtype) gets addmm's values, a warning once,
    and addmm for that dtype from then on."""
    calls = []

    def refuse(*args: object) -> torch.Tensor:
        calls.append(args)
        raise RuntimeError("could not create a primitive descriptor")

    monkeypatch.setattr(linear, "_pointwise", refuse)
    monkeypatch.setattr(linear, "_REFUSED", set())
    monkeypatch.setattr(linear, "_onednn_linear_available", lambda: True)
    x, weight, bias = torch.randn(9, 6), torch.randn(6, 4), torch.randn(4)
    with torch.inference_mode():
        with pytest.warns(RuntimeWarning, match="refused torch.float32"):
            got = affine(x, weight, bias, relu=True, min_rows=0)
        _close(got, torch.addmm(bias, x, weight).relu(), torch.float32)
        _close(affine(x, weight, bias, min_rows=0), torch.addmm(bias, x, weight), torch.float32)
    assert len(calls) == 1 and linear._REFUSED == {torch.float32}
