"""Offline evaluation: MOTChallenge results scored against ground truth with TrackEval (HOTA, CLEAR, Identity)."""

from gsdt_core.evaluation.evaluator import TRACKEVAL_INSTALL, evaluate, import_trackeval
from gsdt_core.evaluation.pairing import SequencePair, list_gt_sequences, pair_sequences
from gsdt_core.evaluation.report import COMBINED, COUNT_METRICS, METRIC_NAMES, PERCENT_METRICS, EvalReport

__all__ = [
    "COMBINED",
    "COUNT_METRICS",
    "METRIC_NAMES",
    "PERCENT_METRICS",
    "TRACKEVAL_INSTALL",
    "EvalReport",
    "SequencePair",
    "evaluate",
    "import_trackeval",
    "list_gt_sequences",
    "pair_sequences",
]
