"""``gsdt quantize``: calibrate a light checkpoint's int8 backbone on training frames and write its artefact.

Example::

    gsdt quantize --weights runs/v2m_L3/model.pt \\
        --calib ../shared/data/TUD-Stadtmitte:1-140 ../shared/data/MOT17-mini   # -> runs/v2m_L3/model.int8.pt

``gsdt track --precision int8`` and the service (``GSDT_PRECISION=int8``) then find ``W.int8.pt`` beside
``W.pt`` (or ``--calibration`` / ``GSDT_INT8_CALIBRATION``). Never calibrate on validation frames or on the
blind benchmark (PETS09-S2L1, refused).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("quantize", help="calibrate the int8 backbone of a light checkpoint on training frames")
    p.add_argument("--weights", type=Path, default=None, help="checkpoint (default: the bundled model)")
    p.add_argument("--calib", nargs="+", required=True, metavar="SEQ[:FIRST-LAST]",
                   help="training sequences to calibrate on: MOT sequence folders (img1/), folders of images or "
                        "of sequences, each with an optional 1-based frame range, e.g. "
                        "../shared/data/TUD-Stadtmitte:1-140 ../shared/data/MOT17-mini")
    p.add_argument("--frames", type=int, default=32,
                   help="frames to calibrate on, spread evenly over the sequences (default 32)")
    p.add_argument("--input-size", default=None, metavar="WxH",
                   help="network input during calibration (default: the checkpoint's)")
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="artefact to write (default: W.int8.pt beside the weights W.pt)")
    p.add_argument("--exist-ok", action="store_true", help="overwrite an existing artefact")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from gsdt_core.quantization import default_calibration_path, quantize_weights
    from gsdt_core.sizes import parse_wxh
    from gsdt_core.weights import default_weights_path

    weights = args.weights if args.weights is not None else default_weights_path()
    if not weights.is_file():
        raise FileNotFoundError(f"--weights {weights}: no such file")
    output = args.output or default_calibration_path(weights)
    if output.exists() and not args.exist_ok:
        raise ValueError(f"{output} exists; pass --exist-ok to overwrite it")
    size = parse_wxh(args.input_size, "--input-size") if args.input_size else None
    start = time.perf_counter()

    def progress(done: int, total: int) -> None:
        print(f"\rcalibrating: frame {done}/{total}", end="", file=sys.stderr, flush=True)

    calibration = quantize_weights(weights, args.calib, output, frames=args.frames, input_size=size,
                                   progress=progress)
    print(file=sys.stderr)
    print(f"wrote {output}: {len(calibration.state) // 2} activation ranges from {calibration.frames} frames of "
          f"{', '.join(calibration.sources)} at {calibration.input_size[0]}x{calibration.input_size[1]} "
          f"({time.perf_counter() - start:.0f} s); weights fingerprint {calibration.fingerprint[:12]}")
    return 0
