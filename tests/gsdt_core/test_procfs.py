"""``gsdt_core.procfs``: memory and CPU time of this process and of another one, read from the real ``/proc``."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from gsdt_core.procfs import current_rss_mb, peak_rss_mb, proc_cpu_s, proc_status_mib

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads Linux's /proc")

# A child that burns ~0.4 s of CPU, holds ~64 MiB, says so, then waits to be read.
CHILD = ("import sys, time\nblock = bytearray(64 * 2**20)\nend = time.process_time() + 0.4\n"
         "while time.process_time() < end: pass\nprint('ready', flush=True)\nsys.stdin.read()\n")


def test_this_process_memory_is_read_and_the_peak_is_at_least_the_current() -> None:
    rss = proc_status_mib("self", "VmRSS")
    assert rss is not None and rss > 10
    assert current_rss_mb() == pytest.approx(rss, rel=0.2)
    assert peak_rss_mb() >= rss * 0.8  # ru_maxrss and VmRSS are read a moment apart


def test_another_process_memory_and_cpu_time_then_nothing_once_it_has_ended() -> None:
    child = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        assert (proc_status_mib(child.pid, "VmRSS") or 0) > 64
        assert (proc_status_mib(child.pid, "VmHWM") or 0) >= (proc_status_mib(child.pid, "VmRSS") or 0)
        assert proc_cpu_s(child.pid) >= 0.3  # utime + stime in clock ticks, counted from the child's start
        assert proc_status_mib(child.pid, "NoSuchField") is None
    finally:
        child.communicate("", timeout=30)
    deadline = time.monotonic() + 5
    while proc_status_mib(child.pid, "VmRSS") is not None and time.monotonic() < deadline:  # reaped: gone
        time.sleep(0.05)
    assert proc_status_mib(child.pid, "VmRSS") is None
    assert current_rss_mb(child.pid) == 0.0 and proc_cpu_s(child.pid) == 0.0
