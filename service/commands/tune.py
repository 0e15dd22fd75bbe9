"""``gsdt tune``: choose a checkpoint's tracker thresholds on validation sequences and store them in a copy."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gsdt_core.precision import PRECISION_MODES


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "tune",
        help="choose tracker thresholds on validation sequences and write them into a checkpoint",
        description="Track every validation sequence with the checkpoint's own thresholds and at every point of "
        "the grid (the whole step each time: the GNN's graph nodes depend on the tracker, so nothing is cached "
        "between points), score each with TrackEval, pick the best by the mean of HOTA, MOTA and IDF1 over the "
        "sequences and write a copy of the checkpoint with those thresholds in its extras (extras['tracker']). "
        "Thresholds the grid does not name keep the model's value.",
    )
    p.add_argument("--weights", default=None, help="checkpoint to tune (default: the bundled model)")
    p.add_argument("--val", nargs="+", required=True, type=Path, metavar="SEQ",
                   help="MOT sequence folders with ground truth (seqinfo.ini, img1/, gt/gt.txt)")
    p.add_argument("--grid", nargs="+", required=True, metavar="NAME=V1,V2",
                   help="values to try, e.g. det_thresh=0.1,0.2,0.3 high_thresh=0.4,0.5 part_height_ratio=0,0.6 "
                   "(names: det_thresh, high_thresh, new_track_thresh, part_height_ratio, part_containment, "
                   "part_similarity, prior_thresh)")
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="the tuned checkpoint to write (a new file; the input is never changed)")
    p.add_argument("--json", type=Path, default=None, help="also write the whole report as JSON here")
    p.add_argument("--exist-ok", action="store_true", help="overwrite an existing -o / --json file")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--precision", default="auto", choices=list(PRECISION_MODES),
                   help="network precision to tune at (default auto, what the service runs)")
    p.add_argument("--fps", type=float, default=None, help="frame rate (default: each sequence's, else 30)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from gsdt_core.models.checkpoint import write_tracker_extras
    from gsdt_core.pipeline import Engine
    from gsdt_core.precision import parse_precision_mode
    from gsdt_core.tuning import PointResult, parse_grid, tune
    from gsdt_core.weights import default_weights_path

    grid = parse_grid(args.grid)
    for seq in args.val:
        if not (seq / "gt" / "gt.txt").is_file():
            raise FileNotFoundError(f"--val {seq}: expected a MOT sequence folder with gt/gt.txt")
    weights = Path(args.weights) if args.weights else default_weights_path()
    for path, what in ((args.output, "-o"), (args.json, "--json")):
        if path is not None and path.exists() and not args.exist_ok:
            raise ValueError(f"{what} {path} exists already: pass --exist-ok to overwrite it")
    if args.output is not None and args.output.exists() and args.output.resolve() == weights.resolve():
        raise ValueError(f"-o {args.output} is the input checkpoint: the tuned copy must be a new file")
    precision, mixed = parse_precision_mode(args.precision)
    engine = Engine.load(weights, device=args.device, precision=precision, mixed=mixed)
    points = 1
    for values in grid.values():
        points *= len(values)
    print(f"gsdt tune: model {engine.weights_description}, precision {engine.precision_mode}; {points} grid points "
          f"+ the model's own thresholds, {len(args.val)} sequences", file=sys.stderr)
    done = [0]

    def progress(point: PointResult) -> None:
        done[0] += 1
        print(f"gsdt tune: {done[0]}/{points + 1} scored: {point.values or 'the model own'} -> score "
              f"{point.score:.2f}" if point.score is not None else f"gsdt tune: {done[0]}/{points + 1} skipped",
              file=sys.stderr, flush=True)

    report = tune(engine, args.val, grid, fps=args.fps, on_point=progress)
    print(report.format_table())
    for p in report.points:
        if p.error is not None:
            print(f"gsdt tune: skipped {p.values}: {p.error}", file=sys.stderr)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(report.to_json() + "\n")
        print(f"gsdt tune: report -> {args.json}", file=sys.stderr)
    if args.output is not None:
        write_tracker_extras(weights, args.output, report.best.thresholds)
        print(f"gsdt tune: {weights} with extras['tracker'] = {report.best.thresholds} -> {args.output}",
              file=sys.stderr)
    return 0
