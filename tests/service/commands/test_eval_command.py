"""The ``gsdt eval`` sub-command on real ground truth (MOT17-05)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gsdt_core.io.mot import MotTracks, read_mot_ground_truth, write_mot_results
from service.commands import eval as eval_command

REPO = Path(__file__).resolve().parents[3]
DATA = REPO / "tests" / "data"
MOT17_05 = DATA / "MOT17-05-FRCNN"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gsdt")
    eval_command.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser


def _prediction(tmp_path: Path) -> Path:
    gt = read_mot_ground_truth(MOT17_05 / "gt" / "gt.txt")
    keep = np.flatnonzero((gt.classes == 1) & (gt.conf == 1) & (gt.frames <= 4))  # frames 5-6 missed
    tracks = MotTracks(frames=gt.frames[keep], ids=gt.ids[keep], boxes=gt.boxes[keep], scores=np.ones(keep.size))
    return write_mot_results(tmp_path / "pred" / "MOT17-05-FRCNN.txt", tracks)


def test_eval_prints_table_and_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pred = _prediction(tmp_path)
    out = tmp_path / "reports" / "metrics.json"
    args = _parser().parse_args(["eval", "--gt", str(MOT17_05), "--pred", str(pred.parent), "--json", str(out)])
    assert args.run is eval_command.run
    assert eval_command.run(args) == 0
    printed = capsys.readouterr().out
    assert "MOT17-05-FRCNN" in printed and "COMBINED" in printed
    report = json.loads(out.read_text())
    combined = report["combined"]
    missed = sum(1 for line in (MOT17_05 / "gt" / "gt.txt").read_text().split()
                 if line.split(",")[7] == "1" and int(line.split(",")[0]) > 4)
    assert combined["FN"] == missed > 0 and combined["FP"] == 0 and combined["IDSW"] == 0
    assert combined["MOTA"] == pytest.approx(100.0 * (1 - missed / 45))
    assert f"{combined['MOTA']:.3f}" in printed


def test_eval_without_json_writes_nothing(tmp_path: Path) -> None:
    pred = _prediction(tmp_path)
    args = _parser().parse_args(["eval", "--gt", str(MOT17_05), "--pred", str(pred)])
    assert args.json is None
    assert eval_command.run(args) == 0
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["MOT17-05-FRCNN.txt", "pred"]


def test_eval_reports_bad_input_on_stderr(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = _parser().parse_args(["eval", "--gt", str(MOT17_05), "--pred", str(tmp_path / "missing")])
    assert eval_command.run(args) == 2
    assert "missing" in capsys.readouterr().err


def test_eval_requires_gt_and_pred() -> None:
    with pytest.raises(SystemExit):
        _parser().parse_args(["eval", "--gt", "x"])


def test_gsdt_cli_dispatches_eval(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main

    pred = _prediction(tmp_path)
    assert main(["eval", "--gt", str(MOT17_05), "--pred", str(pred)]) == 0
    assert "COMBINED" in capsys.readouterr().out


SHARED_TUD = Path("/work/shared/data/TUD-Stadtmitte")


@pytest.mark.parametrize("sequence", [DATA / "TUD-Stadtmitte", SHARED_TUD], ids=["tests-data", "shared"])
def test_gsdt_eval_mot15_ground_truth_against_itself_is_perfect(sequence: Path, tmp_path: Path) -> None:
    """``gsdt eval --gt GT --pred GT`` on MOT15 files (columns 8-10 world coordinates), as a real process."""
    if not sequence.is_dir():
        pytest.skip(f"{sequence} is not on this machine")
    gt = sequence / "gt" / "gt.txt"
    out = tmp_path / "metrics.json"
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", "eval", "--gt", str(gt), "--pred", str(gt), "--json", str(out)],
        capture_output=True, text=True, timeout=120, cwd=REPO,
    )
    assert done.returncode == 0, done.stderr
    combined = json.loads(out.read_text())["combined"]
    for key in ("HOTA", "MOTA", "IDF1"):
        assert combined[key] == pytest.approx(100.0), key
    assert combined["TP"] == 1156 and combined["FP"] == combined["FN"] == combined["IDSW"] == 0
    assert "TUD-Stadtmitte  100.000  100.000  100.000  100.000" in done.stdout
