"""The engines a benchmark compares: variants of one network (``fp32-eager``, the unoptimised reference, or a
precision mode of the fast path), built from trained weights or from a random network whose heads are turned to
report person-sized boxes (random heads give a flat heatmap). The speed of a network does not depend on its
weights, but the number of detections does (it sets the size of the graph and the work of association), so every
result says how many tracks a frame had on average."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import cast

import numpy as np
import torch

from gsdt_core.bench.frames import decode_jpeg, sample_jpegs
from gsdt_core.config import ModelConfig
from gsdt_core.models.factory import build_model
from gsdt_core.models.gsdt import GSDT
from gsdt_core.models.heads import HeadSet, conv_bias
from gsdt_core.pipeline import Engine, StreamOptions
from gsdt_core.precision import PRECISION_MODES, parse_precision_mode, resolve_precision
from gsdt_core.quantization import calibration_for


def detecting_model(config: ModelConfig, seed: int = 0, target_detections: int = 15,
                    det_thresh: float = 0.4, image: np.ndarray | None = None,
                    min_detections: int | None = None) -> GSDT:
    """A random-init network whose heads report about ``target_detections`` person-sized boxes per frame.

    Random heads give a flat heatmap and zero-sized boxes; here the size head gets a constant person-like box
    (24 x 56 input pixels) and the heatmap of every head set is scaled and shifted so that, on ``image``
    (default: the first bundled frame), between ``min_detections`` (default ``target_detections / 2``) and
    ``2 * target_detections`` local maxima score above ``det_thresh``, with the threshold in the widest gap
    between peak scores -- a realistic
    graph size and association load for a pedestrian scene.
    """
    from gsdt_core.decode import heatmap_nms
    from gsdt_core.letterbox import letterbox_image

    torch.manual_seed(seed)
    model = build_model(config).eval()
    if image is None:
        image = decode_jpeg(sample_jpegs(limit=1)[0])
    chw, _ = letterbox_image(image, config.input_width, config.input_height)
    logit_thresh = float(np.log(det_thresh / (1.0 - det_thresh)))
    with torch.inference_mode():
        out = model(torch.from_numpy(chw)[None], None)  # every layer's heads, no tracklets
        for layer, module in enumerate(model.heads):
            head = cast(HeadSet, module)
            wh_last, hm_last = cast(torch.nn.Conv2d, head.wh[2]), cast(torch.nn.Conv2d, head.hm[2])
            wh_last.weight.mul_(0.1)
            conv_bias(wh_last).copy_(torch.tensor([6.0, 14.0]))
            logits = out.layers[layer]["hm"]  # [1, 1, h, w]; scaling hm's last conv scales these exactly
            scale = 4.0 / float(logits.std().clamp(min=1e-6))
            peaks = heatmap_nms(logits * scale - (logits * scale).min() + 1.0).flatten()  # > 0 at local maxima
            order = peaks.argsort(descending=True)[: 2 * target_detections + 1]
            top = (logits * scale).flatten()[order]  # peak logits, best first
            if top.numel() > 2:
                # Cut in the widest gap between ranks target/2 and 2*target: no score sits near the threshold,
                # so that small numeric differences (bf16) cannot move a detection across it.
                lo = max(1, target_detections // 2 if min_detections is None else min_detections)
                gaps = top[lo - 1:-1] - top[lo:]
                g = int(gaps.argmax())
                cut = float((top[lo - 1 + g] + top[lo + g]) / 2)
            else:
                cut = float(top[-1]) - 1.0
            hm_last.weight.mul_(scale)
            conv_bias(hm_last).mul_(scale).add_(logit_thresh - cut)
    return model


def fixed_load_options(detections: int = 15, fps: float = 25.0) -> StreamOptions:
    """Stream options that make every frame give exactly ``detections`` detections: the best peaks, whatever
    their scores (``top_k = detections``, a threshold of ~0).

    For random-init networks only: their heatmaps are nearly flat (the paper configuration's best peaks differ
    by 1e-5, all on the map's border), so bf16 rounding ties them and any score threshold would give one
    variant dozens of tracks and another none -- unequal work. A fixed count gives every variant the same
    graph and association load.
    """
    return StreamOptions(fps=fps, det_thresh=1e-6, top_k=detections)


def make_engines(config: ModelConfig, variants: Sequence[str], weights: str | Path | None = None,
                 device: str = "cpu", seed: int = 0, calibration: str | Path | None = None) -> dict[str, Engine]:
    """Engines sharing one network: ``"fp32-eager"`` (the unoptimised reference), or a precision mode of
    ``gsdt_core.precision.PRECISION_MODES`` (fused copies: ``fp32``, ``bf16``, ``bf16-mixed`` = bf16 encoder with
    graph, GNN and heads in fp32, ``auto`` = as the service runs (int8 with the weights' artefact, else bf16-mixed
    where bf16 is fast, else fp32), ``int8`` = the
    light backbone quantized with the weights' calibration ``calibration``, default ``W.int8.pt`` beside
    ``weights``), optionally with ``"+compile"`` (the backbone through ``torch.compile``); see ``parse_variant``.

    Raises:
        ValueError: ``int8`` without weights (a random network has no calibration).
        CalibrationError: ``int8`` and the calibration artefact is missing or made for other weights.
    """
    if weights is not None:
        base = Engine.load(weights, device=device, input_size=config.input_size)
        model = base.model
        description = base.weights_description
    else:
        model = detecting_model(config, seed)
        description = f"random initialisation of '{config.name}' (seed {seed}), heads turned to detect"
    engines: dict[str, Engine] = {}
    for v in variants:
        if v == "fp32-eager":
            engines[v] = Engine(model, device, "fp32", description, optimize=False)
        else:
            precision, mixed, compile = parse_variant(v)
            if precision == "int8" and weights is None:
                raise ValueError("the int8 variant needs trained weights and their calibration artefact; "
                                 "a randomly initialised network has none")
            # auto: int8 where the weights' artefact is there, as the service runs it
            calib = calibration_for(precision, Path(weights), calibration) if weights is not None else None
            engines[v] = Engine(model, device, precision, description, optimize=True, compile=compile, mixed=mixed,
                                calibration=calib)
    return engines


def parse_variant(variant: str) -> tuple[str, bool, bool]:
    """A fast-path benchmark variant ``MODE[+compile]`` -> Engine's ``(precision, mixed, compile)``.

    Raises ValueError naming what is accepted (``fp32-eager``, the reference, is not a fast-path variant).
    """
    mode, *suffixes = variant.split("+")
    if mode not in PRECISION_MODES or not set(suffixes) <= {"compile"}:
        raise ValueError(f"unknown variant {variant!r}: expected fp32-eager or MODE[+compile], MODE one of "
                         f"{', '.join(PRECISION_MODES)}")
    precision, mixed = parse_precision_mode(mode)
    return precision, mixed, "compile" in suffixes


def unavailable_variant(variant: str, config_name: str, weights: str | Path | None, device: str | torch.device,
                        calibration: str | Path | None) -> str | None:
    """Why ``variant`` cannot be measured here, or None: int8 needs the light configuration with trained weights
    and their calibration artefact (``calibration``, or ``W.int8.pt`` beside the weights) on a CPU; bf16 on a CPU
    needs oneDNN's bf16 convolutions (not on an AVX2-only CPU): the refusal of ``resolve_precision``."""
    if variant == "fp32-eager":
        return None
    precision = parse_variant(variant)[0]
    if precision == "int8":
        if config_name != "light" or weights is None or torch.device(device).type != "cpu":
            return "light weights with a calibration artefact on a CPU only"
        path = Path(cast(str | Path, calibration_for("int8", Path(weights), calibration)))
        return None if path.is_file() else f"no calibration artefact at {path} (gsdt quantize makes it)"
    try:
        resolve_precision(precision, torch.device(device))
    except ValueError as exc:  # e.g. bf16 on an AVX2-only CPU
        return str(exc)
    return None
