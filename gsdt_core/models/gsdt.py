"""The GSDT network (paper Section III, Fig. 2): backbone -> tracklet-pixel graph -> L GNN layers -> heads.

The model holds no per-stream state. The caller brings the tracklets of frame t-1 as node features already cropped
(RoIAlign on frame t-1's map, cached by the tracker) with their boxes; the model returns the heads of the requested
layers and frame t's backbone map, from which the caller crops the tracklet features for frame t+1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import torch
from torch import Tensor, nn

from gsdt_core.config import ModelConfig
from gsdt_core.models.backbones.base import Backbone
from gsdt_core.models.graph import BipartiteGraph, build_graph, tracklet_centres
from gsdt_core.models.roi_align import roi_align


@dataclass(frozen=True)
class TrackletBatch:
    """Tracklets of frame t-1 for every image of a batch.

    Attributes:
        features: ``[T, C]`` node features (RoIAlign crops of frame t-1's backbone map), on the model's device.
        boxes: ``[T, 4]`` float32 x1, y1, x2, y2 in network-input pixels (frame t-1); their centres place the windows.
            Best on the host: the graph is built there (``GSDT.host_graph``).
        batch_index: ``[T]`` int64, the image of the batch each tracklet belongs to (host, as ``boxes``).
    """

    features: Tensor
    boxes: Tensor
    batch_index: Tensor

    @staticmethod
    def empty(channels: int, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> "TrackletBatch":
        return TrackletBatch(
            features=torch.zeros((0, channels), device=device, dtype=dtype),
            boxes=torch.zeros((0, 4), dtype=torch.float32),
            batch_index=torch.zeros((0,), dtype=torch.long),
        )

    @property
    def num(self) -> int:
        return int(self.boxes.shape[0])


@dataclass(frozen=True)
class GSDTOutput:
    """What one forward gives.

    Attributes:
        features: ``[B, C, h, w]`` frame t's backbone map (``M^0_t``), to crop the next frame's tracklets from.
        layers: layer index l (0 = before the GNN, L = after the last layer) -> head outputs
            ``{"hm": [B,1,h,w], "wh": [B,2,h,w], "reg": [B,2,h,w], "id": [B,D,h,w]}``.
    """

    features: Tensor
    layers: dict[int, dict[str, Tensor]]


class GSDT(nn.Module):
    """Joint detection and tracking with a GNN over tracklets and pixels.

    Args:
        backbone: ``[B, 3, H, W] -> [B, C, H/4, W/4]`` with attribute ``out_channels`` (= C).
        gnn: the L layers, each ``(x [N, C], src [E], dst [E]) -> [N, C]``.
        heads: L + 1 head sets, ``heads[l]`` reads the node features after layer l (``heads[0]``: the backbone map).
        config: the configuration these parts were built from (window, RoIAlign, residual, sizes).
        person_prior: ``PersonPrior`` on the backbone's strides 16 and 32 (``config.person_prior``), or None;
            read at inference (``Engine``), not by ``forward`` nor by training.
    """

    def __init__(self, backbone: nn.Module, gnn: nn.ModuleList, heads: nn.ModuleList, config: ModelConfig,
                 person_prior: nn.Module | None = None) -> None:
        super().__init__()
        if len(heads) != len(gnn) + 1:
            raise ValueError(f"need one head set per GNN layer plus one: {len(gnn)} layers, {len(heads)} head sets")
        if (person_prior is not None) != config.person_prior:
            raise ValueError(f"config.person_prior is {config.person_prior} but a person prior was "
                             f"{'given' if person_prior is not None else 'not given'}")
        self.backbone = backbone
        self.gnn = gnn
        self.heads = heads
        self.config = config
        self.person_prior = person_prior

    @property
    def num_layers(self) -> int:
        return len(self.gnn)

    @property
    def channels(self) -> int:
        return int(cast(Backbone, self.backbone).out_channels)

    def crop_tracklets(self, features: Tensor, boxes: Tensor, batch_index: Tensor) -> Tensor:
        """RoIAlign node features ``[T, C]`` of boxes ``[T, 4]`` (input pixels) from ``features [B, C, h, w]``.

        With an output size above 1 the bins are averaged, so a tracklet stays one C-dim node.
        """
        crops = roi_align(
            features, boxes, batch_index,
            output_size=self.config.roi_output,
            spatial_scale=1.0 / self.config.down_ratio,
            sampling_ratio=self.config.roi_sampling_ratio,
            aligned=True,
        )  # [T, C, r, r]
        return crops.mean(dim=(2, 3))

    def forward(self, images: Tensor, tracklets: TrackletBatch | None = None,
                head_layers: Sequence[int] | None = None) -> GSDTOutput:
        """One frame for every image of the batch.

        Args:
            images: ``[B, 3, H, W]`` RGB in [0, 1] (letterboxed, padding 0.5).
            tracklets: frame t-1's tracklets; None or empty on a stream's first frame.
            head_layers: which layers' heads to run (default: all, as training needs). Inference asks for one.
        """
        features = self.backbone(images)  # [B, C, h, w]
        return self.forward_features(features, tracklets, head_layers)

    def forward_features(self, features: Tensor, tracklets: TrackletBatch | None,
                         head_layers: Sequence[int] | None = None) -> GSDTOutput:
        """Graph, GNN and heads on a backbone map ``[B, C, h, w]`` already computed."""
        wanted = range(self.num_layers + 1) if head_layers is None else head_layers
        maps = self.layer_maps(features, tracklets, wanted)
        return GSDTOutput(features=features, layers={layer: self.heads[layer](m) for layer, m in maps.items()})

    def layer_maps(self, features: Tensor, tracklets: TrackletBatch | None,
                   layers: Sequence[int], dtype: torch.dtype | None = None) -> dict[int, Tensor]:
        """The pixel nodes' features after each of ``layers`` (0: the backbone map itself) as ``[B, C, h, w]``
        maps, the GNN run only as far as the last one asked for (what the heads of those layers read).

        ``dtype``: the nodes' dtype in the GNN (default: the map's; mixed precision runs a bf16 map in float32).
        """
        b, c, h, w = features.shape
        wanted = set(layers)
        bad = sorted(x for x in wanted if not 0 <= x <= self.num_layers)
        if bad:
            raise ValueError(f"head layers must be in 0..{self.num_layers}, got {bad}")
        maps: dict[int, Tensor] = {0: features} if 0 in wanted else {}
        if not wanted or max(wanted) == 0:
            return maps

        if tracklets is None:
            tracklets = TrackletBatch.empty(c, features.device, features.dtype)
        src, dst = self.graph(features, tracklets).directed_edges()
        p = b * h * w
        x = features.new_empty((p + tracklets.num, c), dtype=dtype or features.dtype)  # [N, C], pixels first
        x[:p].view(b, h, w, c).copy_(features.permute(0, 2, 3, 1))  # the map's NHWC rows, widened if asked
        x[p:] = tracklets.features
        for layer, gnn in enumerate(self.gnn, start=1):
            out = gnn(x, src, dst)
            x = x + out if self.config.gnn_residual else out
            if layer in wanted:
                # A view of the NHWC node rows: channels-last strides, which Conv2d takes as they are.
                maps[layer] = x[:p].view(b, h, w, c).permute(0, 3, 1, 2)  # [B, C, h, w]
            if layer >= max(wanted):
                break
        return maps

    def graph(self, features: Tensor, tracklets: TrackletBatch) -> BipartiteGraph:
        """The tracklet-pixel graph of a batch on the map's device: ``features [B, C, h, w]`` gives the pixel
        nodes' grid. Built on the host (``host_graph``) and copied over."""
        return self.host_graph(features.shape, tracklets).to(features.device)

    def host_graph(self, shape: Sequence[int], tracklets: TrackletBatch) -> BipartiteGraph:
        """The tracklet-pixel graph of a batch whose map has ``shape`` (B, C, h, w), built on the CPU.

        Why on the host: the windows are clipped at the map's borders, so the number of edges depends on where
        the tracklets are; built on a GPU, every masked selection would wait for the device to learn its size
        (a device-to-host sync per frame). The boxes come from the tracker, on the host already (the pipeline
        hands them over as CPU tensors; boxes on a GPU, as in training, are copied back first).
        """
        b, _, h, w = shape
        centres = tracklet_centres(tracklets.boxes.cpu(), self.config.down_ratio)
        return build_graph(centres, tracklets.batch_index.cpu(), b, h, w, self.config.window)

    def forward_train(self, prev_images: Tensor, images: Tensor, prev_boxes: Sequence[Tensor]) -> GSDTOutput:
        """Training on pairs (t-1, t): both frames through the shared backbone, tracklets cropped from t-1.

        Args:
            prev_images, images: ``[B, 3, H, W]`` the two frames of each pair.
            prev_boxes: B tensors ``[T_b, 4]`` x1, y1, x2, y2 input pixels: the tracklets of frame t-1.
        """
        b = images.shape[0]
        both = self.backbone(torch.cat([prev_images, images], dim=0))  # [2B, C, h, w]
        prev_feat, feat = both[:b], both[b:]
        boxes = torch.cat([bx.to(images.device, torch.float32).reshape(-1, 4) for bx in prev_boxes], dim=0) \
            if prev_boxes else images.new_zeros((0, 4))
        batch_index = torch.cat([
            torch.full((bx.reshape(-1, 4).shape[0],), i, dtype=torch.long, device=images.device)
            for i, bx in enumerate(prev_boxes)
        ]) if prev_boxes else torch.zeros((0,), dtype=torch.long, device=images.device)
        node_feats = self.crop_tracklets(prev_feat, boxes, batch_index)
        return self.forward_features(feat, TrackletBatch(node_feats, boxes, batch_index))
