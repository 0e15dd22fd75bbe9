"""``gsdt tune`` on a short real clip with the bundled model: the report, the choice, the tuned checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gsdt_core.evaluation import evaluate
from gsdt_core.io.sources import open_source
from gsdt_core.offline import track_source
from gsdt_core.pipeline import Engine, StreamOptions
from gsdt_core.training.subsequence import make_subsequence
from gsdt_core.weights import default_weights_path
from service.cli import main

SAMPLE = Path(__file__).resolve().parents[3] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bundled clip's first 8 frames as a MOT sequence with its ground truth."""
    return make_subsequence(SAMPLE, 1, 8, tmp_path_factory.mktemp("val"))


def test_tune_picks_the_best_point_and_writes_it_into_a_copy(clip: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    bundled = default_weights_path()
    before = bundled.read_bytes()
    out, report_path = tmp_path / "tuned.pt", tmp_path / "report.json"
    code = main(["tune", "--val", str(clip), "--grid", "det_thresh=0.2,0.3", "high_thresh=0.3,0.5",
                 "--precision", "fp32", "-o", str(out), "--json", str(report_path)])
    assert code == 0
    table = capsys.readouterr().out
    assert "score" in table and "model" in table and " *" in table
    assert bundled.read_bytes() == before
    report = json.loads(report_path.read_text())
    points = report["points"]
    assert [p["values"] for p in points] == [{"det_thresh": d, "high_thresh": h}
                                             for d in (0.2, 0.3) for h in (0.3, 0.5)]
    assert points[2]["error"] is None and points[1]["error"] is None
    scored = [p for p in [report["baseline"], *points] if p["score"] is not None]
    assert len(scored) == 5
    best = max(scored, key=lambda p: p["score"])
    assert report["best"] == best
    for p in scored:  # the selection score: the mean of HOTA, MOTA, IDF1 (one sequence here)
        m = p["sequences"][clip.name]
        assert p["score"] == pytest.approx((m["HOTA"] + m["MOTA"] + m["IDF1"]) / 3)
    # the point's figures are those of a stream run with its thresholds, tracked and scored again here
    engine = Engine.load(out, precision="fp32")
    # the bundled model has a person prior: its threshold is tuned and stored with the tracker's
    assert {**engine.tracker_defaults, "prior_thresh": engine.prior_default} == best["thresholds"]
    with open_source(clip) as source:
        summary = track_source(engine, source, tmp_path / "again.txt", StreamOptions(fps=source.fps or 25.0),
                               progress=False)
    again = evaluate(clip / "gt" / "gt.txt", tmp_path / "again.txt").combined
    got = best["sequences"][clip.name]
    assert (again["HOTA"], again["MOTA"], again["IDF1"], again["FP"], summary.unique_ids) == pytest.approx(
        (got["HOTA"], got["MOTA"], got["IDF1"], got["FP"], got["IDs"]))


def test_tune_skips_points_out_of_order_and_refuses_bad_input(clip: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    report_path = tmp_path / "r.json"
    assert main(["tune", "--val", str(clip), "--grid", "det_thresh=0.5", "high_thresh=0.4",
                 "--precision", "fp32", "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["points"][0]["score"] is None
    assert "must not be above high_thresh" in report["points"][0]["error"]
    assert report["best"] == report["baseline"]  # only the model's own was scored
    assert "skipped" in capsys.readouterr().err
    for argv, message in (
        (["--grid", "det=0.2"], "unknown threshold 'det'"),
        (["--grid", "det_thresh"], "expected NAME=V1,V2"),
        (["--grid", "det_thresh=a"], "det_thresh: expected numbers, got 'a'"),
        (["--grid", "det_thresh=0.2", "det_thresh=0.3"], "det_thresh given twice"),
    ):
        assert main(["tune", "--val", str(clip), *argv]) == 2
        assert message in capsys.readouterr().err
    assert main(["tune", "--val", str(tmp_path), "--grid", "det_thresh=0.2"]) == 2
    assert "expected a MOT sequence folder with gt/gt.txt" in capsys.readouterr().err
    existing = tmp_path / "exists.pt"
    existing.write_bytes(b"")
    assert main(["tune", "--val", str(clip), "--grid", "det_thresh=0.2", "-o", str(existing)]) == 2
    assert "exists already" in capsys.readouterr().err
