"""The fused inference copy of a network (``build_inference_net``) and its input buffer (``letterbox_into``)."""

from __future__ import annotations

import copy
from typing import cast

import numpy as np
import torch
from torch import nn

from gsdt_core.fastpath.backbone import FastMobileNetV2, compiled_backbone, rewrite
from gsdt_core.fastpath.deform import FastDeformConv
from gsdt_core.fastpath.fused import Fp32ConvTranspose2d, FusedConv2d
from gsdt_core.fastpath.gnn import CollapsedGNN, ResidualGraphConv
from gsdt_core.fastpath.heads import FusedHeadSet
from gsdt_core.letterbox import PAD_VALUE, Letterbox, PreparedFrame, prepare_frame
from gsdt_core.models.backbones.mobilenet import MobileNetV2Backbone
from gsdt_core.models.gnn_layers import GraphConv
from gsdt_core.models.gsdt import GSDT
from gsdt_core.models.heads import HeadSet
from gsdt_core.precision import Precision, cpu_has_fast_bf16


def build_inference_net(model: GSDT, precision: Precision, compile: bool = False,
                        mixed: bool = False) -> GSDT:
    """The fused inference copy of ``model`` for ``precision`` (same device; GNN layers shared, or with the
    residual folded in where they run in fp32: ``ResidualGraphConv``);
    ``compile``: the backbone is ``compiled_backbone(model.backbone)`` instead of the rewritten copy;
    ``mixed`` (reduced precision only): the heads, and MobileNetV2's FPN neck, stay in fp32 -- the encoder runs
    in bf16; ``Engine.step_batch`` runs the graph and GNN layers in fp32 too (on TUD-Stadtmitte with the bundled
    model: HOTA +0.32 against fp32 where all-bf16 gave -0.67).

    Raises:
        ValueError: a BatchNorm of the backbone could not be folded (an unexpected module layout).
    """
    dtype = precision.dtype or torch.float32
    device = next(model.parameters()).device
    channels_last = True
    fp32_upsampling = dtype != torch.float32 and device.type == "cpu"
    with torch.no_grad():
        if compile:
            backbone = compiled_backbone(model.backbone)
        else:
            source = model.backbone
            if mixed and dtype != torch.float32 and isinstance(source, MobileNetV2Backbone):  # mixed neck
                backbone = FastMobileNetV2(copy.deepcopy(source), dtype, channels_last, fp32_upsampling,
                                           neck_dtype=torch.float32)
            else:
                backbone = rewrite(copy.deepcopy(source), dtype, channels_last, fp32_upsampling)
        if dtype != torch.float32 and not compile:
            # What is left unfused (e.g. MobileNet's mean/std buffers) in the compute dtype as well, except the
            # fp32 transposed convolutions.
            for m in backbone.modules():
                if isinstance(m, Fp32ConvTranspose2d):
                    continue
                for name, p in list(m.named_parameters(recurse=False)):
                    if p.is_floating_point() and not isinstance(m, (FusedConv2d, FastDeformConv)):
                        setattr(m, name, nn.Parameter(p.detach().to(dtype), requires_grad=False))
        left = [] if compile else [type(m).__name__ for m in backbone.modules() if isinstance(m, nn.BatchNorm2d)]
        if left:
            raise ValueError(f"{len(left)} BatchNorm layers could not be folded: {left[:3]}")
        head_dtype = torch.float32 if mixed else dtype
        # the person prior (its 1x1 and depthwise layers with BN folded) in bf16 where the CPU computes bf16 at
        # twice fp32's rate, else fp32: ~0.6 GFLOP at 768x576, 3.2 ms of a 21.7 ms int8 step in fp32
        prior_dtype = torch.bfloat16 if device.type == "cpu" and cpu_has_fast_bf16() else torch.float32
        prior = None if model.person_prior is None \
            else rewrite(copy.deepcopy(model.person_prior), prior_dtype, channels_last, False)
        heads = nn.ModuleList(FusedHeadSet(cast(HeadSet, h), head_dtype, channels_last) for h in model.heads)
        gnn, config = model.gnn, model.config
        fp32_gnn = dtype == torch.float32 or mixed
        if fp32_gnn and len(gnn) and all(isinstance(layer, GraphConv) for layer in gnn):
            if config.gnn_residual:
                gnn = nn.ModuleList(ResidualGraphConv(cast(GraphConv, layer)) for layer in gnn)  # checked above
                config = config.replace(gnn_residual=False)  # the residual is inside the layers now
            return CollapsedGNN(backbone, gnn, heads, config, prior).to(device).eval()
        return GSDT(backbone, gnn, heads, config, prior).to(device).eval()


def letterbox_area(frame: np.ndarray | PreparedFrame, out: np.ndarray,
                   pad: np.ndarray | np.floating) -> tuple[PreparedFrame, np.ndarray]:
    """The letterbox's frame and bands in ``out`` ([th, tw, 3], any dtype): ``frame`` resized for a ``tw`` x ``th``
    input (a ``PreparedFrame`` made for that size as it is, one made for another size again from its original, the
    stream having moved to another input size; a BGR uint8 frame through ``prepare_frame``), ``pad`` (a value, or
    one a channel) written into the padding bands, and the view of ``out`` the resized frame goes into
    (``[new_h, new_w, 3]``, left for the caller to write).

    Raises:
        ValueError: not a BGR uint8 image, or a frame prepared for another input size without its original.
    """
    th, tw = out.shape[:2]
    if isinstance(frame, PreparedFrame) and (frame.width, frame.height) != (tw, th):
        if frame.original is None:
            raise ValueError(f"frame prepared for a {frame.width}x{frame.height} input, the network takes "
                             f"{tw}x{th}")
        frame = frame.original  # from the frame itself, not the resized copy
    if not isinstance(frame, PreparedFrame):
        frame = prepare_frame(frame, tw, th)
    new_h, new_w = frame.rgb.shape[:2]
    left, top = frame.left, frame.top
    out[:top] = pad
    out[top + new_h:] = pad
    out[top:top + new_h, :left] = pad
    out[top:top + new_h, left + new_w:] = pad
    return frame, out[top:top + new_h, left:left + new_w]


def letterbox_into(frame: np.ndarray | PreparedFrame, out: np.ndarray) -> Letterbox:
    """Letterbox ``frame`` ([H, W, 3] BGR uint8, or one already resized by ``prepare_frame``) into ``out``
    ([th, tw, 3] float32, RGB in [0, 1], written).

    The same values as ``letterbox_image`` (INTER_AREA resize, grey 127.5 padding, / 255), laid out HWC so that
    a batch ``[B, th, tw, 3]`` is the channels-last ``[B, 3, th, tw]`` network input without another copy; only
    the padding bands and the image area are written, once each.

    Raises:
        ValueError: not a BGR uint8 image, or a frame prepared for another input size without its original.
    """
    frame, area = letterbox_area(frame, out, np.float32(PAD_VALUE) * np.float32(1 / 255.0))
    np.multiply(frame.rgb, np.float32(1 / 255.0), out=area, casting="unsafe")
    return frame.letterbox
