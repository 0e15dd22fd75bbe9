"""A person prior from a detection-pretrained encoder: the SSDLite person detector's own class predictors.

The light backbone's encoder starts from SSDLite-MobileNetV2, a person detector trained on COCO and PASCAL VOC
(``gsdt train --init ssdlite``). That detector read its encoder at strides 16 and 32 with two small class
predictors; ``PersonPrior`` is those predictors (and the two 1x1 layers in front of them), their weights the
source's, frozen, never trained here. On the light backbone's taps they give, per cell, how much the detector
that saw tens of thousands of images thinks a person is there: a second opinion on each GSDT detection that the
~200 training frames here cannot give. On cameras the model was not trained on most of its false positives are
background the prior scores low, while on the frames trained on its false positives are parts of people, which
it scores high (the model card's "A person prior").

    tap16 [N, 96, H/16, W/16] --1x1 expand (576), BN, ReLU6--> predictor (3 anchors) --> p16 [N, H/16, W/16]
    tap32 [N, 320, H/32, W/32] --1x1 conv (1280), BN, ReLU6--> predictor (6 anchors) --> p32 [N, H/32, W/32]

``box_prior`` reads both maps at a detection box's centre. Filled from the source by
``gsdt_core.training.ssdlite_init.load_person_prior`` (``gsdt prior``).
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsdt_core.models.backbones.mobilenet import _TAP_CHANNELS, _TAPS

# Index in MobileNetV2Backbone.features of the blocks whose outputs the prior reads (the FPN's last two taps),
# their channels and strides.
PRIOR_TAPS: tuple[int, ...] = _TAPS[-2:]
PRIOR_TAP_CHANNELS: tuple[int, ...] = _TAP_CHANNELS[-2:]
PRIOR_STRIDES: tuple[int, int] = (16, 32)
ANCHORS: tuple[int, int] = (3, 6)  # the source's anchors per cell at its first and second predictor


def _pointwise(cin: int, cout: int) -> nn.Sequential:
    """1x1 conv (no bias) -> BN -> ReLU6."""
    return nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU6(inplace=True))


class ClassPredictor(nn.Module):
    """SSDLite's class predictor: 3x3 depthwise -> BN -> ReLU6 -> 1x1 conv (+ bias) to ``anchors * 2`` logits
    (background, person) per cell; ``[N, C, h, w]`` -> the best anchor's person probability ``[N, h, w]``."""

    def __init__(self, channels: int, anchors: int) -> None:
        super().__init__()
        self.anchors = anchors
        self.depthwise = nn.Sequential(
            nn.Conv2d(channels, channels, 3, 1, 1, groups=channels, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU6(inplace=True),
        )
        self.logits = nn.Conv2d(channels, anchors * 2, 1)

    def forward(self, x: Tensor) -> Tensor:
        logits = self.logits(self.depthwise(x))  # [N, anchors * 2, h, w]
        n, _, h, w = logits.shape
        return torch.sigmoid(logits.view(n, self.anchors, 2, h, w)[:, :, 1]).amax(dim=1)


class PersonPrior(nn.Module):
    """``(tap16 [N, 96, H/16, W/16], tap32 [N, 320, H/32, W/32])`` -> ``(p16 [N, H/16, W/16], p32 [N, H/32,
    W/32])``, person probabilities in [0, 1] (fp32). Inference only: its parameters never take gradients."""

    def __init__(self) -> None:
        super().__init__()
        self.expand16 = _pointwise(PRIOR_TAP_CHANNELS[0], 576)  # the source's expanded_conv_13 expansion
        self.predict16 = ClassPredictor(576, ANCHORS[0])
        self.conv32 = _pointwise(PRIOR_TAP_CHANNELS[1], 1280)  # the source's Conv_1
        self.predict32 = ClassPredictor(1280, ANCHORS[1])
        self.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True) -> PersonPrior:
        """Always in eval mode: its BatchNorm statistics are the source's and stay so."""
        return super().train(False)

    def forward(self, tap16: Tensor, tap32: Tensor) -> tuple[Tensor, Tensor]:
        dtype = cast(nn.Conv2d, self.expand16[0]).weight.dtype  # fp32, or bf16 in an inference copy
        with torch.no_grad():
            p16 = self.predict16(self.expand16(tap16.to(dtype)))
            p32 = self.predict32(self.conv32(tap32.to(dtype)))
        return p16.float(), p32.float()


def box_prior(p16: Tensor, p32: Tensor, boxes: Tensor) -> Tensor:
    """The prior of each box: the larger of the two maps' maxima over the 3x3 cells around the box's centre.

    Args:
        p16, p32: ``[B, H/16, W/16]`` and ``[B, H/32, W/32]`` from ``PersonPrior``.
        boxes: ``[B, K, 4]`` x1, y1, x2, y2 in network-input pixels.

    Returns:
        ``[B, K]`` in [0, 1], on the boxes' device.
    """
    out = boxes.new_zeros(boxes.shape[:2])
    if boxes.shape[1] == 0:
        return out
    cx = (boxes[..., 0] + boxes[..., 2]) * 0.5  # [B, K]
    cy = (boxes[..., 1] + boxes[..., 3]) * 0.5
    for p, stride in zip((p16, p32), PRIOR_STRIDES, strict=True):
        b, h, w = p.shape
        near = F.max_pool2d(p[:, None].float(), 3, 1, 1)[:, 0].reshape(b, h * w)  # [B, h*w]
        col = (cx / stride).floor().long().clamp(0, w - 1)
        row = (cy / stride).floor().long().clamp(0, h - 1)
        out = torch.maximum(out, near.gather(1, (row * w + col).to(near.device)).to(out))
    return out
