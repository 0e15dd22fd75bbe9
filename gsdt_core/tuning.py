"""Choosing a model's tracker thresholds on validation sequences (``gsdt tune``).

Every grid point runs the whole per-stream step again on every sequence: the network is not cached between grid
points because its output depends on the thresholds too (the GNN's graph nodes are the tracks the tracker kept
in the previous frame, so another ``det_thresh`` gives other nodes, other heatmaps, other detections). The
numbers of a grid point are therefore exactly what a stream with those options would get.

Each point is scored with TrackEval (:func:`gsdt_core.evaluation.evaluate`); the selection score is the mean of
HOTA, MOTA and IDF1 over the sequences (the model card's), ties going to the earlier point.
"""

from __future__ import annotations

import itertools
import json
import math
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from gsdt_core.pipeline import STORED_THRESHOLD_KEYS, TRACKER_KEYS, Engine, StreamOptions

# Per-sequence figures kept for each grid point (TrackEval names), and the distinct ids of the output.
REPORTED = ("HOTA", "MOTA", "IDF1", "DetA", "AssA", "FP", "FN", "IDSW", "IDs")
SCORED = ("HOTA", "MOTA", "IDF1")


def parse_grid(specs: Sequence[str]) -> dict[str, list[float]]:
    """``["det_thresh=0.1,0.2", "high_thresh=0.5"]`` -> ``{"det_thresh": [0.1, 0.2], "high_thresh": [0.5]}``.

    Names are :data:`~gsdt_core.pipeline.TRACKER_KEYS` and ``prior_thresh`` (a model with a person prior); each
    at most once; values are numbers.

    Raises:
        ValueError: a malformed item, an unknown or repeated name, a value that is not a number.
    """
    grid: dict[str, list[float]] = {}
    for spec in specs:
        name, sep, values = spec.partition("=")
        name = name.strip()
        if not sep or not name or not values.strip():
            raise ValueError(f"--grid: expected NAME=V1,V2,... (e.g. det_thresh=0.2,0.3), got {spec!r}")
        if name not in STORED_THRESHOLD_KEYS:
            raise ValueError(f"--grid: unknown threshold {name!r}; expected one of {', '.join(STORED_THRESHOLD_KEYS)}")
        if name in grid:
            raise ValueError(f"--grid: {name} given twice")
        parsed = []
        for text in values.split(","):
            try:
                value = float(text)
            except ValueError:
                raise ValueError(f"--grid: {name}: expected numbers, got {text.strip()!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"--grid: {name}: expected finite numbers, got {text.strip()!r}")
            parsed.append(value)
        grid[name] = list(dict.fromkeys(parsed))  # a repeated value once
    return grid


def grid_points(grid: dict[str, list[float]]) -> list[dict[str, float]]:
    """Every combination of the grid's values, in the order given (the last name varies fastest)."""
    names = list(grid)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(grid[n] for n in names))]


@dataclass
class PointResult:
    """One grid point: the values it set, the thresholds the streams ran with (resolved against the model's),
    the figures per sequence and the selection score (None when the point was not valid)."""

    values: dict[str, float]
    thresholds: dict[str, float] = field(default_factory=dict)
    sequences: dict[str, dict[str, float]] = field(default_factory=dict)
    score: float | None = None
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"values": self.values, "thresholds": self.thresholds, "sequences": self.sequences,
                "score": self.score, "error": self.error}


@dataclass
class TuneReport:
    """What :func:`tune` measured: the model's own thresholds first (``baseline``), then every grid point."""

    weights: str
    precision: str
    sequences: list[str]
    grid: dict[str, list[float]]
    baseline: PointResult
    points: list[PointResult]

    @property
    def best(self) -> PointResult:
        """The scored point (baseline included) with the highest score; the earlier one on a tie."""
        scored = [p for p in [self.baseline, *self.points] if p.score is not None]
        if not scored:
            raise ValueError("no grid point could be scored")
        return max(scored, key=lambda p: p.score if p.score is not None else -math.inf)

    def to_dict(self) -> dict[str, Any]:
        return {"weights": self.weights, "precision": self.precision, "sequences": self.sequences,
                "grid": self.grid, "selection": "mean of HOTA, MOTA, IDF1 over the sequences",
                "baseline": self.baseline.to_dict(), "points": [p.to_dict() for p in self.points],
                "best": self.best.to_dict()}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def format_table(self) -> str:
        """One row per point: its values, the score, and HOTA / MOTA / IDF1 / FP / FN / IDSW / ids per sequence."""
        names = list(self.grid)
        head = [*names, "score"]
        for seq in self.sequences:
            head += [f"{seq[:18]}:{m}" for m in ("HOTA", "MOTA", "IDF1", "FP", "FN", "IDSW", "IDs")]
        rows = [head]
        best = self.best
        for p in [self.baseline, *self.points]:
            if p is self.baseline:
                cells = ["model"] + [""] * (len(names) - 1)
            else:
                cells = [_num(p.values[n]) for n in names]
            cells.append("-" if p.score is None else f"{p.score:.2f}" + (" *" if p is best else ""))
            for seq in self.sequences:
                m = p.sequences.get(seq)
                cells += ["-"] * 7 if m is None else [f"{m['HOTA']:.2f}", f"{m['MOTA']:.2f}", f"{m['IDF1']:.2f}",
                                                       str(int(m["FP"])), str(int(m["FN"])), str(int(m["IDSW"])),
                                                       str(int(m["IDs"]))]
            rows.append(cells)
        widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
        lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
        lines.append(f"model: the checkpoint's own thresholds {_fmt(self.baseline.thresholds)}; * best: "
                     f"{_fmt(best.thresholds)}")
        return "\n".join(lines)


def _num(v: float) -> str:
    return f"{v:g}"


def _fmt(values: dict[str, float]) -> str:
    return ", ".join(f"{k}={_num(v)}" for k, v in values.items())


def tune(engine: Engine, sequences: Sequence[Path], grid: dict[str, list[float]],
         fps: float | None = None, on_point: Callable[[PointResult], None] | None = None) -> TuneReport:
    """Track every sequence with the model's own thresholds and at every grid point, and score each.

    Args:
        engine: the loaded model (its precision and device are what is measured).
        sequences: MOT sequence folders (``seqinfo.ini``, ``img1/``, ``gt/gt.txt``).
        grid: from :func:`parse_grid`; names it does not set take the model's value at every point (resolved
            as a stream resolves them: :meth:`~gsdt_core.pipeline.StreamOptions.resolve`).
        fps: frame rate of the streams (default: each sequence's own, else 30).
        on_point: called with each point once it is scored (progress).

    Returns:
        the report; a point whose values do not fit together (``det_thresh > high_thresh``) has ``error`` set
        and no score.
    """
    from gsdt_core.evaluation import evaluate
    from gsdt_core.io.sources import open_source
    from gsdt_core.offline import track_source

    if not grid:
        raise ValueError("tune: expected a grid of at least one threshold")
    seqs = [Path(s) for s in sequences]
    if not seqs:
        raise ValueError("tune: expected at least one validation sequence")
    for seq in seqs:
        if not (seq / "gt" / "gt.txt").is_file():
            raise FileNotFoundError(f"validation sequence {seq}: expected a MOT sequence folder with gt/gt.txt")
    names = [seq.name for seq in seqs]
    if len(set(names)) != len(names):
        raise ValueError(f"validation sequences need distinct folder names, got {names}")
    defaults = engine.stream_defaults
    stored = STORED_THRESHOLD_KEYS if engine.model.person_prior is not None else TRACKER_KEYS

    def run(values: dict[str, float]) -> PointResult:
        result = PointResult(values=dict(values))
        try:
            given: dict[str, Any] = dict(values)
            options = StreamOptions(**given).resolve(defaults)
            options.tracker_config()
        except ValueError as exc:
            result.error = str(exc)
            return result
        result.thresholds = {k: float(getattr(options, k)) for k in stored}
        with tempfile.TemporaryDirectory(prefix="gsdt-tune-") as tmp:
            for seq in seqs:
                out = Path(tmp) / f"{seq.name}.txt"
                with open_source(seq) as source:
                    stream = replace(options, fps=fps or source.fps or 30.0)
                    summary = track_source(engine, source, out, stream, progress=False)
                m = evaluate(seq / "gt" / "gt.txt", out).combined
                figures = {k: float(m[k]) for k in REPORTED if k != "IDs"}
                figures["IDs"] = float(summary.unique_ids)
                result.sequences[seq.name] = figures
        result.score = sum(result.sequences[s][k] for s in names for k in SCORED) / (len(SCORED) * len(names))
        if on_point is not None:
            on_point(result)
        return result

    baseline = run({})
    points = [run(values) for values in grid_points(grid)]
    return TuneReport(weights=engine.weights_description, precision=engine.precision_mode, sequences=names,
                      grid=grid, baseline=baseline, points=points)
