"""Helpers of the store and failover tests: real redis-server, `gsdt serve` and haproxy processes on 127.0.0.1.

Every process is started by the test on a free loopback port and stopped by it (SIGKILL where the test says so).
A missing redis-server or haproxy fails the test under CI (``CI=true``) and skips it with the reason elsewhere.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import TracebackType

import httpx
import pytest
import redis

ROOT = Path(__file__).resolve().parents[2]
HAPROXY_CFG = ROOT / "docker" / "haproxy.cfg"
LOOPBACK = "127.0.0.1"


def require_tool(name: str, install: str) -> str:
    """The path of ``name``; a failure under CI (the suite must run everything), a skip with the reason elsewhere."""
    path = shutil.which(name) or next(
        (str(p) for p in (Path("/usr/sbin") / name, Path("/usr/bin") / name) if p.exists()), None
    )
    if path is None:
        message = f"{name} is not installed ({install}; .ci/run installs it via .ci/cluster)"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    return path


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((LOOPBACK, 0))
        return int(sock.getsockname()[1])


def _wait(predicate: object, what: str, deadline_s: float, owner: _Process | None = None) -> None:
    end = time.monotonic() + deadline_s
    while True:
        if owner is not None and owner.process is not None and owner.process.poll() is not None:
            raise RuntimeError(f"{what}: the process exited with {owner.process.returncode}:\n{owner.output()[-3000:]}")
        if predicate():  # type: ignore[operator]
            return
        if time.monotonic() > end:
            raise RuntimeError(f"gave up waiting for {what}")
        time.sleep(0.05)


class _Process:
    """A child process whose output goes to a log file (read when it fails; a pipe nobody reads would block it)."""

    process: subprocess.Popen[bytes] | None = None
    log_path: Path | None = None

    def _spawn(self, args: list[str], env: dict[str, str], cwd: Path | None = None) -> None:
        if self.log_path is not None:  # a restart after a kill
            self.log_path.unlink(missing_ok=True)
        fd, path = tempfile.mkstemp(prefix=f"gsdt-{Path(args[0]).name}-", suffix=".log")
        self.log_path = Path(path)
        with os.fdopen(fd, "wb") as log:
            self.process = subprocess.Popen(args, env=env, cwd=cwd, stdout=log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path and self.log_path.exists() else ""

    def kill(self) -> None:
        """SIGKILL, as a crash would (its log is kept until :meth:`stop` or the next start)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(30)

    terminated = False  # sent SIGTERM (it drains, then exits) and not started again since

    def terminate(self) -> None:
        """SIGTERM, as a container runtime stopping it sends (not waited for: see :meth:`wait_exit`)."""
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.terminated = True

    def wait_exit(self, timeout_s: float) -> int | None:
        """Its exit code once it has exited (None: it was never started). Not exited within ``timeout_s``: fails
        with the end of its log, and for a ``gsdt serve`` process every thread's stack (SIGUSR1) in it."""
        if self.process is None:
            return None
        try:
            code = self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.dump_stacks()
            raise AssertionError(f"{self} (pid {self.process.pid}) did not exit within {timeout_s} s; the end of "
                                 f"its log:\n{self.output()[-8000:]}") from None
        self.terminated = False
        return code

    def dump_stacks(self) -> None:
        """Have the process write what its threads are doing into its log, where it can (here: nothing)."""

    def __str__(self) -> str:
        return type(self).__name__

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(30)
        self.process = None
        if self.log_path is not None:
            self.log_path.unlink(missing_ok=True)
            self.log_path = None

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


class RedisServer(_Process):
    """``redis-server`` on a free loopback port, no persistence (``--save '' --appendonly no``)."""

    def __init__(self, port: int | None = None) -> None:
        self.binary = require_tool("redis-server", "apt-get install redis-server")
        self.port = port or free_port()

    @property
    def url(self) -> str:
        return f"redis://{LOOPBACK}:{self.port}/0"

    def client(self) -> redis.Redis:
        return redis.Redis(host=LOOPBACK, port=self.port, socket_timeout=5)

    def start(self) -> RedisServer:
        self._spawn(
            [self.binary, "--bind", LOOPBACK, "--port", str(self.port), "--save", "", "--appendonly", "no",
             "--protected-mode", "yes", "--loglevel", "warning"],
            dict(os.environ),
        )
        _wait(self._answers, f"redis-server on port {self.port}", 30, self)
        return self

    def _answers(self) -> bool:
        try:
            return bool(self.client().ping())
        except redis.RedisError:
            return False

    def __enter__(self) -> RedisServer:
        return self.start()


class Replica(_Process):
    """``python -m service.cli serve`` (what ``gsdt serve`` runs) with ``GSDT_*`` settings, on a free port."""

    def __init__(self, name: str, redis_url: str | None, **settings: str) -> None:
        self.name = name
        self.port = free_port()
        self.env = {
            **os.environ,
            "GSDT_HOST": LOOPBACK,
            "GSDT_PORT": str(self.port),
            "GSDT_WARMUP": "false",
            "GSDT_MAX_BATCH": "1",
            "GSDT_TORCH_THREADS": "1",
            "GSDT_LOG_LEVEL": "warning",
            "GSDT_REDIS_RETRY_S": "0.2",
            **({"GSDT_REDIS_URL": redis_url} if redis_url else {}),
            **settings,
        }

    @property
    def url(self) -> str:
        return f"http://{LOOPBACK}:{self.port}"

    def start(self) -> Replica:
        self._spawn([sys.executable, "-m", "service.cli", "serve", "--host", LOOPBACK, "--port", str(self.port)],
                    self.env, ROOT)
        return self

    def wait_ready(self, deadline_s: float = 180) -> None:
        _wait(self._ready, f"replica {self.name} ready on port {self.port}", deadline_s, self)

    def dump_stacks(self) -> None:
        """SIGUSR1: gsdt serve writes every thread's Python stack to its stderr, this log (faulthandler)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGUSR1)
            time.sleep(2)

    def __str__(self) -> str:
        return f"replica {self.name} on port {self.port}"

    def _ready(self) -> bool:
        try:
            return httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    def __enter__(self) -> Replica:
        self.start()
        self.wait_ready()
        return self


class HAProxy(_Process):
    """``haproxy -f docker/haproxy.cfg`` (the shipped file, unchanged) with the replicas' addresses in its
    environment."""

    def __init__(self, replicas: list[Replica]) -> None:
        self.binary = require_tool("haproxy", "apt-get install haproxy")
        assert len(replicas) == 3, "docker/haproxy.cfg names three replicas"
        self.port = free_port()
        self.env = {**os.environ, "GSDT_PROXY_BIND": f"{LOOPBACK}:{self.port}"}
        for i, replica in enumerate(replicas, start=1):
            self.env[f"GSDT_REPLICA_{i}"] = f"{LOOPBACK}:{replica.port}"

    @property
    def url(self) -> str:
        return f"http://{LOOPBACK}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://{LOOPBACK}:{self.port}"

    def check(self) -> subprocess.CompletedProcess[str]:
        return subprocess.run([self.binary, "-c", "-f", str(HAPROXY_CFG)], env=self.env, capture_output=True,
                              text=True, timeout=30)

    def start(self) -> HAProxy:
        # -db: stay in the foreground (no daemon), so that the test owns the process
        self._spawn([self.binary, "-db", "-f", str(HAPROXY_CFG)], self.env)
        _wait(self._answers, f"haproxy on port {self.port}", 30, self)
        return self

    def _answers(self) -> bool:
        try:
            return httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    def __enter__(self) -> HAProxy:
        return self.start()
