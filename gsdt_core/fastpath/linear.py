"""Affine products ``x @ weight + bias`` (+ ReLU) of the inference fast path through oneDNN's matmul on CPU
(``affine``; ``PackedWeight`` for a fixed weight).

``torch.addmm`` hands float32 products on a CPU to the BLAS PyTorch was built with (MKL in the x86 wheels), and on
the AMD EPYC hosts measured here MKL takes a slower path: a ``[27648, 64] x [64, 64]`` product (the light model's
frame at 768x576 through the collapsed GNN) 2.03 ms against 0.72 ms through oneDNN's inner product
(``torch.ops.mkldnn._linear_pointwise``), ``[7281, 576] x [576, 64]`` (a band of a stride-4 deformable
convolution) 4.4 against 1.7 ms; in bf16, which ``addmm`` already runs through oneDNN, the packed weight and the
fused ReLU still gain 15-20% (0.82 -> 0.68 ms). But oneDNN prepares a primitive for every new shape, 100-300 us,
which only a shape that comes back pays off: ``[~1300, 128] x [128, 64]`` with the rows changing from call to call
(the GNN's window subgraph) took 273 us against addmm's 169, while at a fixed 1300 rows it took 93 against 162. So
the products of a frame's pixels (``ONEDNN_MIN_ROWS`` rows or more, the same shape frame after frame at an input
size) and a DCN's bands (any rows: their shapes come back too) go through oneDNN, the small ones through
``addmm``; the GNN's subgraph, whose rows change every frame, calls ``addmm`` itself. Elsewhere (CUDA, a build
without oneDNN, autograd) the same arithmetic with ``addmm``.
"""

from __future__ import annotations

import functools
import warnings

import torch
import torch.nn.functional as F
from torch import Tensor

_ONEDNN_DTYPES = (torch.float32, torch.bfloat16)
# Fewer rows: addmm (a small product gains less than oneDNN's per-call and per-shape overhead costs; see above).
ONEDNN_MIN_ROWS = 4096
# dtypes whose oneDNN product failed in this process (a CPU build whose oneDNN has no such kernel): addmm for them
_REFUSED: set[torch.dtype] = set()


@functools.cache
def _onednn_linear_available() -> bool:
    """True when this PyTorch build has oneDNN's fused inner product (CPU builds with mkldnn); asked once."""
    try:
        return bool(torch.backends.mkldnn.is_available()) and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    except (AttributeError, RuntimeError):
        return False


def _onednn(x: Tensor, weight: Tensor, bias: Tensor | None, min_rows: int = ONEDNN_MIN_ROWS) -> bool:
    """Whether ``x @ weight + bias`` may run through oneDNN: CPU, inference, one dtype that oneDNN takes, at least
    ``min_rows`` rows."""
    return (x.device.type == "cpu" and x.dim() == 2 and x.shape[0] >= min_rows and x.dtype in _ONEDNN_DTYPES
            and weight.dtype == x.dtype
            and (bias is None or bias.dtype == x.dtype) and not torch.is_grad_enabled()
            and x.dtype not in _REFUSED and _onednn_linear_available())


def _pointwise(x: Tensor, weight_t: Tensor, bias: Tensor | None, attr: str) -> Tensor:
    """oneDNN's inner product ``x @ weight_t.T + bias`` then ``attr`` (``"none"``, ``"relu"``)."""
    return torch.ops.mkldnn._linear_pointwise(x, weight_t, bias, attr, [], "")


def _addmm(x: Tensor, weight: Tensor, bias: Tensor | None, relu: bool) -> Tensor:
    y = x @ weight if bias is None else torch.addmm(bias, x, weight)
    return F.relu_(y) if relu else y


class PackedWeight:
    """The oneDNN-blocked copy of a fixed weight ``[K, N]``, for ``affine(..., packed=...)``: reordered on first
    use for products of about ``rows`` rows (any number of rows is computed; the layout is tuned for that many),
    and again only when the weight tensor it was made from is another one or was changed in place (outside
    ``inference_mode``).

    A cache, not state: like ``FusedConv2d``'s packed copies it is made at inference and never saved.
    """

    def __init__(self, rows: int) -> None:
        self.rows = max(1, int(rows))
        self._copy: Tensor | None = None
        self._of: tuple[int, int, torch.dtype] | None = None

    def of(self, weight: Tensor) -> Tensor:
        """The packed copy of ``weight [K, N]`` (an opaque oneDNN tensor of ``weight.t()``)."""
        # an inference tensor (made under inference_mode) has no version counter: its in-place changes go unseen
        key = (weight.data_ptr(), -1 if weight.is_inference() else weight._version, weight.dtype)
        if self._copy is None or self._of != key:
            self._copy = torch.ops.mkldnn._reorder_linear_weight(weight.t().contiguous(), self.rows)
            self._of = key
        return self._copy


def affine(x: Tensor, weight: Tensor, bias: Tensor | None = None, relu: bool = False,
           packed: PackedWeight | None = None, min_rows: int = ONEDNN_MIN_ROWS) -> Tensor:
    """``x [M, K] @ weight [K, N] + bias [N]``, then ReLU if ``relu``: ``[M, N]`` in ``x``'s dtype.

    The values of ``torch.addmm`` up to the order of the float sums (oneDNN accumulates in fp32 in both dtypes);
    ``x`` and ``weight`` may be strided views. ``packed``: the weight's cached oneDNN layout, for a weight that
    stays the same from call to call. Through oneDNN from ``min_rows`` rows, for a product whose shape comes back
    (see the module's note); below, ``addmm``.
    """
    if _onednn(x, weight, bias, min_rows):
        try:
            return _pointwise(x, weight.t() if packed is None else packed.of(weight), bias, "relu" if relu else "none")
        except RuntimeError as exc:  # no kernel for it in this build's oneDNN: torch.addmm from now on, said once
            _REFUSED.add(x.dtype)
            warnings.warn(f"oneDNN's inner product refused {x.dtype} ({exc}); using torch.addmm for it",
                          RuntimeWarning, stacklevel=2)
    return _addmm(x, weight, bias, relu)
