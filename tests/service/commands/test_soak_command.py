"""``gsdt bench --soak`` against a live server: it prints the figures, deletes its sessions and exits 0; it sends
nothing to a host other than loopback; a refused session (quota) stops it at once with the server's words."""

from __future__ import annotations

import re

import httpx
import numpy as np
import pytest

from service.cli import main
from service.soak import LatencyHistogram, check_url, is_loopback, rss_from_metrics

from service_helpers import LiveServer


def test_soak_prints_the_figures_and_cleans_up(server: LiveServer, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["bench", "--soak", "--url", server.url, "--streams", "4", "--duration", "8", "--interval", "2",
               "--transports", "rest,ws"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "soak: 4 streams (rest, ws)" in out and "MiB before" in out
    rows = [line for line in out.splitlines() if re.match(r"^\s+\d+\s+\d+\s+[\d.]+\s+\d+\s+\d+\s+\d+\s", line)]
    assert len(rows) >= 3, out  # a line every 2 s: frames, f/s, p50, p99, RSS, errors
    frames = int(re.search(r"frames\s+(\d+)", out.split("soak summary")[1]).group(1))  # type: ignore[union-attr]
    assert frames >= 8, out
    assert re.search(r"latency ms\s+p50 \d+, p99 \d+", out) and re.search(r"errors\s+0 \(-\)", out), out
    assert "sessions created 4, deleted at the end 4" in out
    assert re.search(r"RSS 2nd half\s+slope [-+][\d.]+ MiB/min, max-min [\d.]+ MiB", out), out
    assert httpx.get(f"{server.url}/v1/sessions", timeout=30).json()["sessions"] == []


@pytest.mark.parametrize("url", ["http://10.0.0.1:8000", "http://example.com", "http://[2001:db8::1]:80",
                                 "http://127.0.0.1.example.com:8000"])
def test_soak_refuses_a_host_other_than_loopback(url: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--soak", "--url", url, "--streams", "1", "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "refusing to send load" in err and "--allow-remote" in err


def test_loopback_names() -> None:
    for host in ("127.0.0.1", "127.1.2.3", "::1", "[::1]", "localhost", "LOCALHOST"):
        assert is_loopback(host), host
    for host in ("0.0.0.0", "10.0.0.1", "localhost.example.com", "example.com", ""):
        assert not is_loopback(host), host
    assert check_url("http://localhost:8000/") == "http://localhost:8000"
    with pytest.raises(ValueError, match="expected http"):
        check_url("ftp://127.0.0.1/")


def test_soak_over_quota_stops_at_once_and_leaves_nothing(make_server: object,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    live: LiveServer = make_server(api_keys="k-one,k-two", max_sessions_per_key=2)  # type: ignore[operator]
    rc = main(["bench", "--soak", "--url", live.url, "--api-key", "k-one", "--streams", "3", "--duration", "5"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "session 3 of 3 refused: 429 session_quota_exceeded" in err and "GSDT_MAX_SESSIONS_PER_KEY" in err
    listed = httpx.get(f"{live.url}/v1/sessions", headers={"X-API-Key": "k-one"}, timeout=30).json()
    assert listed["sessions"] == []  # the two it had made are deleted


def test_latency_histogram_quantiles_and_rss_parsing() -> None:
    rng = np.random.default_rng(0)
    values = rng.lognormal(mean=5.0, sigma=1.0, size=5000)  # ~150 ms, a long tail
    hist = LatencyHistogram()
    for v in values:
        hist.add(float(v))
    for q in (0.5, 0.99):
        exact = float(np.quantile(values, q))
        assert abs(hist.quantile(q) - exact) / exact < 0.03, q
    assert hist.total == 5000 and len(hist.counts) < 1000  # fixed size, whatever the count
    text = "# HELP x\nprocess_resident_memory_bytes 5.24288e+08\nprocess_virtual_memory_bytes 1e9\n"
    assert rss_from_metrics(text) == 500.0
    assert rss_from_metrics("nothing") is None
