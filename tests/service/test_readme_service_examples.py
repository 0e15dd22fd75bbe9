"""The README's service examples run as written against a live server: the curl lines and the Python client."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import httpx

from service_helpers import LiveServer

REPO = Path(__file__).resolve().parents[2]
SAMPLE_FRAMES = len(list((REPO / "gsdt_core/samples/TUD-Stadtmitte-141-179/img1").glob("*.jpg")))


def _block(heading: str, language: str) -> str:
    """The first ``language`` code block after ``heading`` in the README."""
    text = (REPO / "README.md").read_text()
    section = text[text.index(heading + "\n"):]
    match = re.search(rf"```{language}\n(.*?)```", section, re.S)
    assert match, f"no {language} block after {heading!r}"
    return match.group(1)


def test_readme_curl_example(server: LiveServer) -> None:
    script = _block("## The service", "bash")
    lines = [line for line in script.splitlines() if not line.startswith(".venv/bin/gsdt serve")]
    assert len(lines) < len(script.splitlines()), "the example no longer starts the server"
    shell = "\n".join(lines).replace("localhost:8000", f"127.0.0.1:{server.port}")
    before = {s["session_id"] for s in httpx.get(f"{server.url}/v1/sessions").json()["sessions"]}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", shell], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert '"frame_index":1' in done.stdout and '"tracks":' in done.stdout, done.stdout
    assert '"frame_index":2' in done.stdout, done.stdout  # the form upload
    after = {s["session_id"] for s in httpx.get(f"{server.url}/v1/sessions").json()["sessions"]}
    assert after == before  # $SID was set: the DELETE found the session


def test_readme_python_client_example(server: LiveServer) -> None:
    code = _block("### Python client (SDK)", "python")
    assert "http://127.0.0.1:8000" in code
    done = subprocess.run(
        [sys.executable, "-c", code.replace("http://127.0.0.1:8000", server.url)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert [int(line.split()[0]) for line in lines[:-1]] == list(range(1, SAMPLE_FRAMES + 1))
    assert lines[-1] == f"{SAMPLE_FRAMES - 3} frames over the WebSocket"
    assert httpx.get(f"{server.url}/v1/sessions").json()["sessions"] == []


def test_readme_asyncio_client_example(server: LiveServer) -> None:
    text = (REPO / "README.md").read_text()
    section = text[text.index("### Python client (SDK)\n"):]
    blocks = re.findall(r"```python\n(.*?)```", section[:section.index("\n### ")], re.S)
    code = next(b for b in blocks if "AsyncTrackingClient" in b)
    assert "http://127.0.0.1:8000" in code
    done = subprocess.run(
        [sys.executable, "-c", code.replace("http://127.0.0.1:8000", server.url)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert [int(line.split()[0]) for line in done.stdout.splitlines()] == list(range(1, SAMPLE_FRAMES + 1))
    assert httpx.get(f"{server.url}/v1/sessions").json()["sessions"] == []
