"""``gsdt eval`` / ``info`` / ``track`` as real processes print only what matters: no TrackEval BURST notice, no
warnings, no progress-bar carriage returns in a log, every diagnostic line whole and prefixed ``gsdt <command>:``."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from gsdt_core.evaluation.evaluator import drop_known_import_notice
from gsdt_core.models.checkpoint import save_checkpoint
from gsdt_core.pipeline import Engine

from service_helpers import TUD

REPO = Path(__file__).resolve().parents[3]
TUD_GT = REPO / "tests" / "data" / "TUD-Stadtmitte" / "gt" / "gt.txt"
NOISE = re.compile(r"BURST|pycocotools|setuptools|WARN|[Ww]arning|Traceback|\r")


def _run(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=180, cwd=cwd)


def _assert_clean(done: subprocess.CompletedProcess[str], command: str) -> None:
    assert done.returncode == 0, done.stderr
    for stream in (done.stdout, done.stderr):
        assert not NOISE.search(stream), stream
    for line in done.stderr.splitlines():
        assert line.startswith(f"gsdt {command}: "), f"unexpected stderr line {line!r}"


def test_gsdt_eval_prints_the_table_and_its_notes_only() -> None:
    done = _run("-m", "service.cli", "eval", "--gt", str(TUD_GT), "--pred", str(TUD_GT))
    _assert_clean(done, "eval")
    lines = done.stdout.splitlines()
    assert lines[0].split()[:4] == ["Sequence", "HOTA", "DetA", "AssA"] and len(lines) == 4
    assert lines[1].startswith("TUD-Stadtmitte  100.000")


def test_gsdt_info_prints_the_model_only() -> None:
    done = _run("-m", "service.cli", "info", "--config", "light")
    _assert_clean(done, "info")
    assert done.stdout.startswith("model:") and "parameters:" in done.stdout and "FLOPs:" in done.stdout


def test_gsdt_track_in_a_log_has_whole_lines_only(engine: Engine, tmp_path: Path) -> None:
    weights = tmp_path / "w.pt"
    save_checkpoint(engine.model, weights)
    done = _run("-m", "service.cli", "track", str(TUD), "--weights", str(weights), "--project", str(tmp_path),
                "--eval", str(TUD_GT), cwd=tmp_path)
    _assert_clean(done, "track")
    assert f"gsdt track: results -> {tmp_path / 'exp' / 'TUD-Stadtmitte.txt'}" in done.stderr.splitlines()
    assert done.stdout.splitlines()[0].startswith("Sequence")


def test_only_the_known_trackeval_notice_is_dropped() -> None:
    plain = _run("-c", "import trackeval")  # what TrackEval itself prints here
    assert plain.returncode == 0, plain.stderr
    if "Error importing BURST" not in plain.stdout:
        pytest.skip("this TrackEval install prints no BURST notice (pycocotools present)")
    assert drop_known_import_notice(plain.stdout) == ""
    assert drop_known_import_notice(plain.stdout + "a real problem\n") == "a real problem\n"
    ours = _run("-c", "from gsdt_core.evaluation import import_trackeval; import_trackeval()")
    assert ours.returncode == 0 and ours.stdout == "" and ours.stderr == ""
