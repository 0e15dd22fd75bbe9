"""The tracker flags that ``gsdt track`` and ``gsdt stream`` share (the per-stream options): thresholds and camera
motion."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

# flag name (without --) -> (option name, lowest, highest, help)
THRESHOLD_FLAGS: dict[str, tuple[str, float, float, str]] = {
    "det-thresh": ("det_thresh", 0.0, 1.0,
                   "low detection threshold: detections at or below it are dropped; those below --high-thresh only "
                   "continue tracks (default: the model's, chosen on validation frames; else 0.4)"),
    "high-thresh": ("high_thresh", 0.0, 1.0,
                    "detections scoring at least this are matched by embedding + motion and may start tracks "
                    "(default: the model's; else --det-thresh)"),
    "new-track-thresh": ("new_track_thresh", 0.0, 1.0,
                         "a new track needs a detection scoring at least this (default: the model's; else "
                         "--high-thresh)"),
    "part-height-ratio": ("part_height_ratio", 0.0, 1.0,
                          "part-box suppression: drop a detection lying mostly inside a higher-scoring one and at "
                          "most this fraction of its height (a head or legs box); 0: off (default: the model's; "
                          "else off)"),
    "part-containment": ("part_containment", 0.0, 1.0,
                         "part-box suppression: fraction of the part's area inside the larger box (default: the "
                         "model's; else 0.9)"),
    "part-similarity": ("part_similarity", -1.0, 1.0,
                        "part-box suppression: least cosine similarity of the two embeddings, -1: any (default: "
                        "the model's; else -1)"),
    "prior-thresh": ("prior_thresh", 0.0, 1.0,
                     "person prior: drop a detection the model's person prior (the SSDLite source detector's "
                     "person score at its centre) puts below this; 0: off (default: the model's; else off)"),
}


def _bounded(lo: float, hi: float) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number in [{lo:g}, {hi:g}], got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"expected a number in [{lo:g}, {hi:g}], got {text}")
        return value

    return parse


def add_tracker_flags(p: argparse.ArgumentParser) -> None:
    """``--det-thresh``, ``--high-thresh``, ``--new-track-thresh``, ``--part-*`` (each default None: the model's)
    and ``--camera-motion``."""
    for flag, (dest, lo, hi, text) in THRESHOLD_FLAGS.items():
        p.add_argument(f"--{flag}", dest=dest, type=_bounded(lo, hi), default=None, metavar="X", help=text)
    p.add_argument("--camera-motion", action="store_true",
                   help="follow the camera's own motion (a panning, shaking or carried camera): the tracks move with "
                        "the image before each frame is matched (~3 ms a frame; off for a fixed camera)")


def tracker_options(args: argparse.Namespace) -> dict[str, Any]:
    """The thresholds given on the command line and ``--camera-motion``, as ``StreamOptions`` /
    ``SessionOptions`` keywords."""
    given = {dest: getattr(args, dest) for dest, *_ in THRESHOLD_FLAGS.values() if getattr(args, dest) is not None}
    return {**given, "camera_motion": True} if args.camera_motion else given
