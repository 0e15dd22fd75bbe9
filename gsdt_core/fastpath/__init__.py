"""The inference fast path: a frozen, fused copy of a GSDT network that computes the same function faster.

``build_inference_net(model, precision)`` returns a ``GSDT`` that shares the GNN layers' parameters with
``model`` and holds its own copies of the backbone and heads, rewritten for inference:

- every BatchNorm that follows a convolution (plain or deformable) is folded into that convolution's weight and
  bias, and a ReLU / ReLU6 after it (and, in DLA's BasicBlock, the residual add before the ReLU) is fused into
  the same oneDNN convolution call (``torch.ops.mkldnn._convolution_pointwise``) on CPU;
- under bf16 the weights are stored in bf16 and channels-last once, instead of being cast on every call by
  autocast; the depthwise transposed convolutions of the DLA neck run in fp32 (about 10x slower in bf16);
- the deformable convolutions sample with one ``embedding_bag`` over NHWC rows (see ``FastDeformConv``)
  instead of ``grid_sample`` on NCHW, and meet their weight in one matrix product;
- a head set computes its heatmap head on the whole map, and its box-size, offset and identity heads only at
  the top-K peaks that decoding reads (``FusedHeadSet.detect``: the same values there, 3/4 of the heads'
  arithmetic never done);
- a GraphConv GNN running in fp32 has its residual folded into the root weight (``ResidualGraphConv``) and,
  when only the last layer is read, runs on the tracklet windows' subgraph alone, the rest of the frame through
  the layers' composed affine map (``CollapsedGNN``), which the heatmap head's 1 x 1 first conv folds into its
  own product (``layer_features`` gives the factored map, ``detect`` reads it);
- MobileNetV2's stride-4 output stays channels-last (no copy back to NCHW; the GNN reads it as NHWC rows);
- the matrix products (the deformable convolutions', the sparse heads', the collapsed GNN's) run through
  oneDNN's inner product on CPU (``affine``), not ``torch.addmm``, whose fp32 BLAS is 2-3x slower on AMD CPUs.

Decoding's arithmetic, association and the Kalman filter are untouched (fp32). The copy is a snapshot: changes
made to the original backbone, heads or GraphConv weights afterwards are not seen (``Engine.refresh()``
rebuilds it).

The package, a module per concern: ``fused`` (BatchNorm folding, fused convolutions), ``linear`` (the affine
products), ``deform`` (the deformable convolution), ``backbone`` (the rewritten DLA / MobileNetV2 blocks),
``heads`` (sparse heads), ``gnn`` (the collapsed GNN), ``build`` (the inference copy and its input buffer) and
``quantized_input`` (the int8 backbone's input looked up from a frame's bytes); what callers use is re-exported
here.
"""

from gsdt_core.fastpath.backbone import (
    FastBasicBlock,
    FastInvertedResidual,
    FastMobileNetV2,
    FastNeckConv,
    FastRoot,
    compiled_backbone,
)
from gsdt_core.fastpath.build import build_inference_net, letterbox_into
from gsdt_core.fastpath.deform import FastDeformConv
from gsdt_core.fastpath.fused import Fp32ConvTranspose2d, FusedConv2d
from gsdt_core.fastpath.gnn import AffineMap, CollapsedGNN, ResidualGraphConv, layer_features
from gsdt_core.fastpath.heads import FusedHeadSet, detect
from gsdt_core.fastpath.linear import PackedWeight, affine
from gsdt_core.fastpath.quantized_input import QuantizedInput

__all__ = [
    "AffineMap",
    "CollapsedGNN",
    "FastBasicBlock",
    "FastDeformConv",
    "FastInvertedResidual",
    "FastMobileNetV2",
    "FastNeckConv",
    "FastRoot",
    "Fp32ConvTranspose2d",
    "FusedConv2d",
    "FusedHeadSet",
    "PackedWeight",
    "QuantizedInput",
    "ResidualGraphConv",
    "affine",
    "build_inference_net",
    "compiled_backbone",
    "detect",
    "layer_features",
    "letterbox_into",
]
