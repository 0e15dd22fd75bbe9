"""The project's own checks, ruff and mypy (pyproject.toml's [tool.ruff] and [tool.mypy]), pass on the tree.

They run as CI does (.ci/run), from the repository root with the environment's tools, so that the README's test
command covers them too. Each is first shown a file with a known finding, so that a configuration that checks
nothing (no files, every rule off) fails here instead of passing.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "pyproject.toml"

# One finding for each tool: B023 (a closure capturing a loop variable) and a str assigned to an int.
BAD_SOURCE = '''\
def callbacks() -> list[object]:
    out = []
    for i in range(3):
        out.append(lambda: i)
    return out


count: int = "three"
'''


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_ruff_finds_a_known_bug_with_the_project_rules(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text(BAD_SOURCE)
    result = _run("ruff", "check", "--no-cache", "--config", str(CONFIG), "--output-format", "concise", str(bad))
    assert result.returncode == 1 and "B023" in result.stdout, result.stdout + result.stderr


def test_ruff_check_passes_on_the_tree() -> None:
    result = _run("ruff", "check", "--output-format", "concise", ".")
    assert result.returncode == 0, f"ruff check . found problems:\n{result.stdout}{result.stderr}"


def test_mypy_finds_a_known_type_error_with_the_project_settings(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text(BAD_SOURCE)
    result = _run("mypy", "--config-file", str(CONFIG), "--cache-dir", str(tmp_path / "cache"), str(bad))
    assert result.returncode == 1 and "[assignment]" in result.stdout, result.stdout + result.stderr


def test_mypy_passes_on_the_configured_packages() -> None:
    result = _run("mypy")  # the files of [tool.mypy]: gsdt_core, service, api_schemas, docker
    assert result.returncode == 0, f"mypy found problems:\n{result.stdout}{result.stderr}"
    assert "Success: no issues found" in result.stdout, result.stdout
