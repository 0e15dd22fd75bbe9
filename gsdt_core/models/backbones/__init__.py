"""Backbones: each gives the shared stride-4 feature map (see ``base.Backbone``)."""

from gsdt_core.models.backbones.base import Backbone, is_backbone
from gsdt_core.models.backbones.dla import DLA34Backbone

__all__ = ["Backbone", "DLA34Backbone", "is_backbone"]
