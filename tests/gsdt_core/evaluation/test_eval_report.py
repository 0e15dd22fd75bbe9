"""EvalReport serialisation and table layout."""

from __future__ import annotations

import json
import math

import pytest

from gsdt_core.evaluation.report import COMBINED, METRIC_NAMES, PERCENT_METRICS, EvalReport


def _metrics(scale: float) -> dict[str, float | int]:
    return {
        name: (scale * (k + 1) if name in PERCENT_METRICS else int(10 * scale) + k)
        for k, name in enumerate(METRIC_NAMES)
    }


def test_json_round_trip_and_nan_as_null() -> None:
    seq = _metrics(1.5)
    seq["MOTP"] = math.nan
    report = EvalReport(sequences={"a": seq, "b": _metrics(2.0)}, combined=_metrics(1.75), gt="g", pred="p")
    data = json.loads(report.to_json())
    assert data["sequences"]["a"]["MOTP"] is None
    assert data["combined"]["HOTA"] == 1.75 and data["gt"] == "g" and data["pred"] == "p"
    back = EvalReport.from_dict(data)
    assert math.isnan(back.sequences["a"]["MOTP"])
    assert back.sequences["b"] == report.sequences["b"] and back.combined == report.combined


def test_table_rows_and_formats() -> None:
    seq = _metrics(1.0)
    seq["MOTP"] = math.nan
    report = EvalReport(sequences={"MOT17-05-FRCNN": seq}, combined=_metrics(2.0))
    lines = report.format_table().splitlines()
    assert lines[0].split() == [
        "Sequence", "HOTA", "DetA", "AssA", "MOTA", "MOTP", "IDF1", "Rcll", "Prcn", "IDSW", "FP", "FN"
    ]
    assert lines[1].split()[:4] == ["MOT17-05-FRCNN", "1.000", "2.000", "3.000"]
    assert lines[1].split()[5] == "-"  # NaN MOTP
    assert set(lines[2]) == {"-"}
    assert lines[3].split()[0] == COMBINED and lines[3].split()[1] == "2.000"
    assert lines[3].split()[-1] == str(report.combined["FN"])
    assert len({len(line) for line in lines}) == 1  # fixed width


def test_unknown_table_column_is_rejected() -> None:
    report = EvalReport(sequences={}, combined=_metrics(1.0))
    with pytest.raises(ValueError, match="HOTA2"):
        report.format_table(columns=("HOTA", "HOTA2"))


def test_from_dict_requires_sections() -> None:
    with pytest.raises(ValueError, match="'sequences' and 'combined'"):
        EvalReport.from_dict({"combined": {}})
