"""The result of scoring tracking output against ground truth: metrics per sequence and combined."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

COMBINED = "COMBINED"

# Rates in percent (0-100), in reporting order. HOTA-family values are averaged over the 19 IoU thresholds
# alpha = 0.05..0.95, as TrackEval reports them; CLEAR and Identity values use IoU >= 0.5.
PERCENT_METRICS: tuple[str, ...] = (
    "HOTA",
    "DetA",
    "AssA",
    "DetRe",
    "DetPr",
    "AssRe",
    "AssPr",
    "LocA",
    "MOTA",
    "MOTP",
    "MODA",
    "IDF1",
    "IDR",
    "IDP",
    "Recall",
    "Precision",
)
# Counts (integers).
COUNT_METRICS: tuple[str, ...] = (
    "TP",
    "FP",
    "FN",
    "IDSW",
    "Frag",
    "MT",
    "PT",
    "ML",
    "IDTP",
    "IDFP",
    "IDFN",
    "GT_Dets",
    "GT_IDs",
    "Dets",
    "IDs",
    "Frames",
)
METRIC_NAMES: tuple[str, ...] = PERCENT_METRICS + COUNT_METRICS

TABLE_COLUMNS: tuple[str, ...] = (
    "HOTA", "DetA", "AssA", "MOTA", "MOTP", "IDF1", "Recall", "Precision", "IDSW", "FP", "FN"
)
_TABLE_HEADERS = {"Recall": "Rcll", "Precision": "Prcn"}


@dataclass(frozen=True)
class EvalReport:
    """Metrics of one evaluation.

    Attributes:
        sequences: ``{sequence name: {metric: value}}`` in sequence-name order.
        combined: ``{metric: value}`` over all sequences (TrackEval's COMBINED_SEQ: counts summed, HOTA
            recomputed from summed per-threshold counts, MOTP weighted by TP).
        gt: the ground-truth path that was scored against.
        pred: the prediction path that was scored.
    Metric keys are :data:`METRIC_NAMES`; :data:`PERCENT_METRICS` are in percent (0-100), :data:`COUNT_METRICS`
    are integers.
    """

    sequences: dict[str, dict[str, float | int]]
    combined: dict[str, float | int]
    gt: str = ""
    pred: str = ""
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict ``{"gt", "pred", "sequences", "combined", "notes"}``; non-finite numbers become None."""

        def clean(metrics: dict[str, float | int]) -> dict[str, float | int | None]:
            return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in metrics.items()}

        return {
            "gt": self.gt,
            "pred": self.pred,
            "sequences": {name: clean(m) for name, m in self.sequences.items()},
            "combined": clean(self.combined),
            "notes": list(self.notes),
        }

    def to_json(self, indent: int | None = 2) -> str:
        """The report as JSON text (see :meth:`to_dict`)."""
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvalReport:
        """Rebuild a report from :meth:`to_dict` output.

        Raises:
            ValueError: ``data`` lacks ``sequences`` or ``combined``.
        """
        if "sequences" not in data or "combined" not in data:
            raise ValueError(f"expected a dict with 'sequences' and 'combined', got keys {sorted(data)}")
        restore = lambda m: {k: (math.nan if v is None else v) for k, v in m.items()}  # noqa: E731
        return cls(
            sequences={name: restore(m) for name, m in data["sequences"].items()},
            combined=restore(data["combined"]),
            gt=str(data.get("gt", "")),
            pred=str(data.get("pred", "")),
            notes=list(data.get("notes", [])),
        )

    def format_table(self, columns: tuple[str, ...] = TABLE_COLUMNS) -> str:
        """A fixed-width text table: one row per sequence, then COMBINED; percentages with 3 decimals.

        Raises:
            ValueError: a column that is not a metric name.
        """
        unknown = [c for c in columns if c not in METRIC_NAMES]
        if unknown:
            raise ValueError(f"expected columns among {', '.join(METRIC_NAMES)}, got {', '.join(unknown)}")
        rows: list[tuple[str, dict[str, float | int]]] = list(self.sequences.items()) + [(COMBINED, self.combined)]
        name_width = max(len("Sequence"), *(len(name) for name, _ in rows))

        def cell(metric: str, value: float | int | None) -> str:
            if value is None or (isinstance(value, float) and not math.isfinite(value)):
                return "-"
            if metric in PERCENT_METRICS:
                return f"{float(value):.3f}"
            return str(int(value))

        headers = [_TABLE_HEADERS.get(c, c) for c in columns]
        cells = [[cell(c, metrics.get(c)) for c in columns] for _, metrics in rows]
        widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(headers)]
        header = [f"{h:>{w}}" for h, w in zip(headers, widths, strict=True)]
        lines = ["  ".join([f"{'Sequence':<{name_width}}"] + header)]
        for (name, _), row in zip(rows, cells, strict=True):
            if name == COMBINED:
                lines.append("-" * len(lines[0]))
            lines.append("  ".join([f"{name:<{name_width}}"] + [f"{v:>{w}}" for v, w in zip(row, widths, strict=True)]))
        return "\n".join(lines)
