"""Model configuration: a plain, serialisable description of one GSDT network.

Checkpoints carry this configuration (``ModelConfig.to_dict``), so loading needs no flags.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from enum import Enum
from typing import Any


class GNNType(str, Enum):
    """The five GNN variants of the paper's ablation (Section V); GraphConv is the paper's final choice."""

    GRAPH_CONV = "GraphConv"
    AGNN_CONV = "AGNNConv"
    EDGE_CONV = "EdgeConv"
    GAT_CONV = "GATConv"
    GCN_CONV = "GCNConv"


class BackboneType(str, Enum):
    DLA34 = "dla34"
    MOBILENET_V2 = "mobilenetv2"


class NeckType(str, Enum):
    DCN = "dcn"  # deformable convolutions in the DLAUp/IDAUp neck, as the paper's code
    CONV = "conv"  # plain 3x3 convolutions in the same places


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a network with the same state-dict layout.

    Attributes:
        backbone: feature extractor giving a stride-4 map with ``feat_channels`` channels.
        neck: deformable or plain convolutions in the DLA neck (ignored by backbones without one).
        feat_channels: C of the shared feature map ``[N, C, H/4, W/4]`` (the paper: 64).
        gnn_type: node aggregation rule for every GNN layer.
        num_gnn_layers: L, 0..3 (the paper's best: 3). L = 0 is plain CenterNet/FairMOT.
        gnn_aggr: GraphConv's neighbour aggregation, ``"add"`` (eq. 7, the paper) or ``"mean"`` (divided by the
            number of neighbours; trains with L >= 2 from a short schedule, see ``GraphConv``).
        gnn_residual: ``h_l = h_{l-1} + gnn(h_{l-1})`` instead of ``h_l = gnn(h_{l-1})``.
        window: s, the side of the square window of pixels joined to each tracklet (the paper: 15).
        roi_output: side of the RoIAlign crop per tracklet (1 as the original: one node vector per tracklet).
        roi_sampling_ratio: bilinear samples per bin side; -1 means adaptive (ceil(roi size / bins)).
        head_conv: hidden channels of each head (k x k conv -> ReLU -> 1x1 conv).
        head_kernel: k, the kernel of each head's first conv (CenterNet and the paper: 3; 1 makes the heads ~9x
            cheaper, for CPU serving, where the neck's last 3x3 conv already gives each pixel its context).
        emb_dim: identity embedding size (the released model: 512).
        down_ratio: stride of the feature map with respect to the network input.
        input_width, input_height: network input size (letterbox target), multiples of 32.
        gatconv_heads: attention heads of GATConv (output channels feat_channels // heads each).
        person_prior: the model carries ``PersonPrior`` (the SSDLite source's person classifier on the MobileNetV2
            encoder's strides 16 and 32), whose score a detection needs to pass ``StreamOptions.prior_thresh``.
    """

    backbone: BackboneType = BackboneType.DLA34
    neck: NeckType = NeckType.DCN
    feat_channels: int = 64
    gnn_type: GNNType = GNNType.GRAPH_CONV
    num_gnn_layers: int = 3
    gnn_aggr: str = "add"
    gnn_residual: bool = False
    window: int = 15
    roi_output: int = 1
    roi_sampling_ratio: int = -1
    head_conv: int = 256
    head_kernel: int = 3
    emb_dim: int = 512
    down_ratio: int = 4
    input_width: int = 1088
    input_height: int = 608
    gatconv_heads: int = 4
    person_prior: bool = False
    name: str = "custom"
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "backbone", BackboneType(self.backbone))
        object.__setattr__(self, "neck", NeckType(self.neck))
        object.__setattr__(self, "gnn_type", GNNType(self.gnn_type))
        if not 0 <= self.num_gnn_layers <= 8:
            raise ValueError(f"num_gnn_layers must be in 0..8, got {self.num_gnn_layers}")
        if self.gnn_aggr not in ("add", "mean"):
            raise ValueError(f"gnn_aggr must be 'add' or 'mean', got {self.gnn_aggr!r}")
        if self.window < 1 or self.window % 2 == 0:
            raise ValueError(f"window must be a positive odd number, got {self.window}")
        if self.head_kernel < 1 or self.head_kernel % 2 == 0:
            raise ValueError(f"head_kernel must be a positive odd number, got {self.head_kernel}")
        if self.input_width % 32 or self.input_height % 32:
            raise ValueError(
                f"input size must be a multiple of 32, got {self.input_width}x{self.input_height}"
            )
        if self.person_prior and self.backbone is not BackboneType.MOBILENET_V2:
            raise ValueError(f"person_prior reads the MobileNetV2 encoder (the SSDLite source's); this configuration's "
                             f"backbone is {self.backbone.value}")
        if self.down_ratio != 4:
            raise ValueError(f"only stride 4 feature maps are supported, got down_ratio={self.down_ratio}")

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) of the network input."""
        return (self.input_width, self.input_height)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for k, v in out.items():
            if isinstance(v, Enum):
                out[k] = v.value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown model configuration keys: {unknown}")
        return cls(**data)

    def replace(self, **changes: Any) -> "ModelConfig":
        data = self.to_dict()
        data.update(changes)
        return ModelConfig.from_dict(data)


def paper_config() -> ModelConfig:
    """The paper's best model: DLA-34 + DCN neck, 3 GraphConv layers, s = 15, 1088x608."""
    return ModelConfig(name="paper")


def official_config() -> ModelConfig:
    """The released GSDT checkpoints: DLA-34 + DCN, one AGNNConv layer, heads before and after it."""
    return ModelConfig(name="gsdt-official", gnn_type=GNNType.AGNN_CONV, num_gnn_layers=1)


def light_config() -> ModelConfig:
    """The light CPU-serving model: MobileNetV2 backbone with a small upsampling neck."""
    return ModelConfig(
        name="light",
        backbone=BackboneType.MOBILENET_V2,
        neck=NeckType.CONV,
        num_gnn_layers=1,
        head_conv=64,
        head_kernel=1,
        emb_dim=128,
        input_width=768,
        input_height=576,
    )


NAMED_CONFIGS = {
    "paper": paper_config,
    "gsdt-official": official_config,
    "light": light_config,
}
