"""Batching training pairs: stacked images, per-image tracklet lists, and the CenterNet targets of frame t."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from gsdt_core.training.augment import AugmentedPair
from gsdt_core.training.targets import TargetSettings, build_targets


def collate_pairs(
    samples: Sequence[AugmentedPair], settings: TargetSettings = TargetSettings()
) -> dict[str, Tensor | list[Tensor]]:
    """Batch B pairs of the same input size ``(W, H)``.

    Returns:
        ``prev_image [B, 3, H, W]`` and ``image [B, 3, H, W]`` float RGB in [0, 1];
        ``prev_boxes``: list of B ``[T_b, 4] float32`` tracklets x1, y1, x2, y2 in input pixels;
        ``prev_ids``: list of B ``[T_b] int64`` tracklet identities (-1 = spurious/unknown);
        ``gt_boxes``: list of B ``[N_b, 4] float32`` frame-t people (input pixels);
        and the targets of ``build_targets``: ``hm [B, 1, H/r, W/r]``, ``hm_ignore``, ``ind [B, K]``, ``mask``,
        ``wh [B, K, 2]``, ``reg``, ``ids [B, K]``.
    """
    if not samples:
        raise ValueError("collate_pairs expects at least one sample, got none")
    shapes = {tuple(s.image.shape) for s in samples} | {tuple(s.prev_image.shape) for s in samples}
    if len(shapes) != 1:
        raise ValueError(f"collate_pairs expects every image of the batch to have one shape, got {sorted(shapes)}")
    _, h, w = samples[0].image.shape
    targets = build_targets(
        [s.boxes for s in samples], [s.ids for s in samples], [s.ignore for s in samples], (w, h), settings
    )
    return {
        "prev_image": torch.stack([s.prev_image for s in samples]),
        "image": torch.stack([s.image for s in samples]),
        "prev_boxes": [torch.from_numpy(s.prev_boxes.astype("float32")).reshape(-1, 4) for s in samples],
        "prev_ids": [torch.from_numpy(s.prev_ids.astype("int64")).reshape(-1) for s in samples],
        "gt_boxes": [torch.from_numpy(s.boxes.astype("float32")).reshape(-1, 4) for s in samples],
        **targets,
    }


class PairCollator:
    """``collate_fn`` for a ``DataLoader`` of ``PairDataset`` (a picklable callable around ``collate_pairs``)."""

    def __init__(self, settings: TargetSettings = TargetSettings()) -> None:
        self.settings = settings

    def __call__(self, samples: Sequence[AugmentedPair]) -> dict[str, Tensor | list[Tensor]]:
        return collate_pairs(samples, self.settings)
