"""``gsdt eval``: score MOTChallenge tracking results against ground truth (HOTA, MOTA, IDF1, ... via TrackEval).

Example::

    gsdt eval --gt /data/MOT17/train --pred runs/mot17/ --json runs/mot17/metrics.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gsdt_core.evaluation import evaluate


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the ``eval`` sub-command (``--gt GT --pred PRED [--json OUT.json]``); its default ``run`` is
    :func:`run`."""
    parser = subparsers.add_parser(
        "eval",
        help="score MOTChallenge results against ground truth (HOTA, MOTA, IDF1, ...)",
        description=(
            "Score MOTChallenge tracking results against ground truth with TrackEval, following the MOTChallenge "
            "devkit (conf=0 ground truth ignored, predictions on distractor classes removed). Rates are in percent."
        ),
    )
    parser.add_argument(
        "--gt",
        required=True,
        type=Path,
        help="ground truth: a gt.txt file, a MOT sequence folder, a folder of MOT sequences "
        "(<seq>/gt/gt.txt, seqinfo.ini) or a folder of <seq>.txt files",
    )
    parser.add_argument(
        "--pred",
        required=True,
        type=Path,
        help="predictions: a result file or a folder of <seq>.txt result files named like the ground-truth sequences",
    )
    parser.add_argument(
        "--json", type=Path, default=None, metavar="OUT.json", help="also write the full report as JSON to this file"
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Evaluate, print the table (notes to stderr), write JSON when ``args.json`` is set.

    Returns:
        0 on success, 2 when the inputs are missing or invalid, or TrackEval is not installed (message on stderr).
    """
    try:
        report = evaluate(args.gt, args.pred)
    except (FileNotFoundError, ValueError, ImportError) as err:
        print(f"gsdt eval: error: {err}", file=sys.stderr)
        return 2
    print(report.format_table())
    for note in report.notes:
        print(f"gsdt eval: note: {note}", file=sys.stderr)
    if args.json is not None:
        out = Path(args.json)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(report.to_json() + "\n", encoding="utf-8")
        except OSError as err:
            print(f"gsdt eval: error: could not write the JSON report to {out}: {err}", file=sys.stderr)
            return 2
        print(f"gsdt eval: wrote {out}", file=sys.stderr)
    return 0
