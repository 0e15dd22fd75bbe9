"""``gsdt track``: track a video, an image folder or a MOT sequence offline and write MOT rows."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gsdt_core.precision import PRECISION_MODES


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("track", help="track a video / image folder / MOT sequence, write MOT-format rows")
    p.add_argument("source", help="video file, folder of images, or MOT sequence folder (seqinfo.ini + img1/)")
    p.add_argument("-o", "--output", required=True, help="MOT result file to write")
    p.add_argument("--weights", help="checkpoint (default: the bundled model)")
    p.add_argument("--fps", type=float, default=None, help="frame rate (default: from the source, else 30)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--precision", default="fp32", choices=list(PRECISION_MODES),
                   help="network precision (default fp32; auto: bf16 with fp32 heads where bf16 is fast)")
    p.add_argument("--layer", type=int, default=None, help="heads of this GNN layer (default: the last; 0: pre-GNN)")
    p.add_argument("--det-thresh", type=float, default=None,
                   help="detection score threshold (default: the model's, chosen on validation frames; else 0.4)")
    p.add_argument("--input-size", default=None, metavar="WxH", help="network input size (default: the model's)")
    p.add_argument("--save-video", type=Path, default=None, help="also write a video with boxes and ids")
    p.add_argument("--eval", nargs="?", const="auto", default=None, metavar="GT",
                   help="score the result against ground truth (default: SOURCE/gt/gt.txt of a MOT sequence)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from gsdt_core.io.sources import open_source
    from gsdt_core.offline import track_source
    from gsdt_core.pipeline import Engine, StreamOptions
    from gsdt_core.precision import parse_precision_mode
    from service.commands.info import parse_size

    size = parse_size(args.input_size) if args.input_size else None
    precision, mixed = parse_precision_mode(args.precision)
    engine = Engine.load(args.weights, device=args.device, input_size=size, precision=precision, mixed=mixed)
    print(f"gsdt track: model {engine.weights_description}; input {engine.config.input_width}x"
          f"{engine.config.input_height}, precision {engine.precision_mode}, device {engine.device}", file=sys.stderr)
    output = Path(args.output)
    with open_source(args.source) as source:
        fps = args.fps or source.fps or 30.0
        options = StreamOptions(fps=fps, layer=args.layer, det_thresh=args.det_thresh)
        summary = track_source(engine, source, output, options, args.save_video, progress=not args.quiet)
    print(f"gsdt track: {summary.frames} frames, {summary.rows} rows, {summary.unique_ids} ids, "
          f"{summary.fps:.2f} frames/s -> {output}", file=sys.stderr)
    if args.eval is not None:
        from gsdt_core.evaluation import evaluate

        gt = Path(args.source) / "gt" / "gt.txt" if args.eval == "auto" else Path(args.eval)
        if not gt.is_file():
            raise FileNotFoundError(f"--eval: no ground truth at {gt}")
        report = evaluate(gt, output)
        print(report.format_table())
    return 0
