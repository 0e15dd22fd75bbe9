"""``gsdt info``: the model configuration, parameter count and FLOPs at an input size."""

from __future__ import annotations

import argparse
import json

from gsdt_core.config import NAMED_CONFIGS, ModelConfig


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("info", help="print a model's configuration, parameters and FLOPs")
    p.add_argument("--weights", help="checkpoint to load (ours or a released GSDT one)")
    p.add_argument("--config", choices=sorted(NAMED_CONFIGS), default=None,
                   help="named configuration to build when no weights are given (default: paper)")
    p.add_argument("--size", default=None, metavar="WxH",
                   help="input size for the FLOP count (default: the configuration's input size)")
    p.add_argument("--tracklets", type=int, default=0, help="tracklet nodes in the graph for the FLOP count")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def parse_size(text: str) -> tuple[int, int]:
    """``--size``: ``WxH``, positive multiples of 32 (:func:`gsdt_core.sizes.parse_wxh`)."""
    from gsdt_core.sizes import parse_wxh

    return parse_wxh(text, "--size", "1088x608")


def parse_input_size(text: str) -> tuple[int, int] | str:
    """``--input-size``: ``WxH`` or ``auto`` (any case), a stream's own choice (``StreamOptions.input_size``)."""
    from gsdt_core.sizes import AUTO_SIZE
    from gsdt_core.sizes import parse_input_size as parse

    size = parse(text, "--input-size")
    return AUTO_SIZE if size is None else size


def run(args: argparse.Namespace) -> int:
    from gsdt_core.flops import count_flops, count_parameters
    from gsdt_core.models.checkpoint import load_checkpoint
    from gsdt_core.models.factory import build_model

    if args.weights:
        model, report = load_checkpoint(args.weights)
        source = f"{args.weights} ({report.source_format})"
        if report.skipped:
            source += f"; skipped known training leftovers: {', '.join(report.skipped)}"
    else:
        cfg: ModelConfig = NAMED_CONFIGS[args.config or "paper"]()
        model = build_model(cfg)
        source = f"configuration '{cfg.name}', random initialisation (no weights given)"
    model.eval()
    cfg = model.config
    w, h = parse_size(args.size) if args.size else cfg.input_size
    params = count_parameters(model)
    flops = count_flops(model, w, h, num_tracklets=args.tracklets)
    info = {
        "source": source,
        "config": cfg.to_dict(),
        "parameters": params,
        "input": [w, h],
        "tracklets": args.tracklets,
        "gflops": round(flops / 1e9, 2),
    }
    if args.json:
        print(json.dumps(info))
        return 0
    print(f"model:       {source}")
    for k, v in cfg.to_dict().items():
        if k != "extras":
            print(f"  {k:20s} {v}")
    print(f"parameters:  {params:,} ({params / 1e6:.2f} M)")
    print(f"FLOPs:       {flops / 1e9:.2f} GFLOPs per frame at {w}x{h} "
          f"(inference: backbone + {cfg.num_gnn_layers} GNN layers + last layer's heads, {args.tracklets} tracklets)")
    return 0
