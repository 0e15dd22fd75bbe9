"""Builds a GSDT network from a ``ModelConfig``."""

from __future__ import annotations

from torch import nn

from gsdt_core.config import BackboneType, ModelConfig, NeckType
from gsdt_core.models.gnn_layers import build_gnn_layer
from gsdt_core.models.gsdt import GSDT
from gsdt_core.models.heads import HeadSet
from gsdt_core.models.person_prior import PersonPrior


def build_backbone(config: ModelConfig) -> nn.Module:
    """The backbone named by ``config.backbone``, giving ``config.feat_channels`` channels at stride 4."""
    if config.backbone is BackboneType.DLA34:
        from gsdt_core.models.backbones.dla import DLA34Backbone

        backbone: nn.Module = DLA34Backbone(deformable=config.neck is NeckType.DCN)
    elif config.backbone is BackboneType.MOBILENET_V2:
        from gsdt_core.models.backbones.mobilenet import MobileNetV2Backbone

        backbone = MobileNetV2Backbone(out_channels=config.feat_channels)
    else:  # pragma: no cover - the enum is closed
        raise ValueError(f"unknown backbone {config.backbone!r}")
    if backbone.out_channels != config.feat_channels:
        raise ValueError(
            f"backbone {config.backbone.value} gives {backbone.out_channels} channels, "
            f"config asks for {config.feat_channels}"
        )
    return backbone


def build_model(config: ModelConfig) -> GSDT:
    """A freshly initialised network (no pretrained weights: see ``checkpoint.load_model`` for those)."""
    backbone = build_backbone(config)
    c = config.feat_channels
    gnn = nn.ModuleList(
        build_gnn_layer(config.gnn_type, c, config.gatconv_heads, config.gnn_aggr) for _ in range(config.num_gnn_layers)
    )
    heads = nn.ModuleList(
        HeadSet(c, config.head_conv, config.emb_dim, config.head_kernel) for _ in range(config.num_gnn_layers + 1)
    )
    return GSDT(backbone, gnn, heads, config, person_prior=PersonPrior() if config.person_prior else None)
