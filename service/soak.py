"""Soak test: N concurrent streams of real JPEG frames against a running server for a fixed time.

Built beside ``service.bench`` (the end-to-end benchmark, which starts its own server): here the server is
already running at ``url`` -- one ``gsdt serve``, or a proxy in front of several replicas -- and the question is
whether it holds up: frames/s, p50/p99 latency and errors by kind every interval, and whether the server's
resident memory stays flat once warm. The RSS comes from ``/metrics`` (``process_resident_memory_bytes``: it
works through a proxy, where it is the answering replica's), or from ``/proc/<pid>/status`` for a local PID.

Every stream is one thread with its own session, sending the frames of one sequence in a loop (REST ``POST
.../frames?frame_index=N``, or a WebSocket with ``on_full=wait``), each frame after the previous one's result. Each
loop is bounded in count and time; latency is kept in fixed log-spaced histograms (no list grows with the run).
Only loopback is contacted unless the caller allows another host explicitly.
"""

from __future__ import annotations

import bisect
import math
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np

from api_schemas import FrameResponse, OnFull, SessionOptions, StreamError
from gsdt_core.procfs import proc_status_mib
from service.client import ServiceError, ServiceUnavailable, StreamClient, StreamClosed, TrackingClient

REPO = Path(__file__).resolve().parents[1]
DEFAULT_FRAME_DIRS = (
    REPO / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1",
    REPO / "tests" / "data" / "service" / "TUD-Stadtmitte" / "img1",
    REPO / "tests" / "data" / "service" / "MOT17-05-FRCNN" / "img1",
)
LOOPBACK_NAMES = frozenset({"localhost", "localhost.", "ip6-localhost"})
MAX_ERROR_KINDS = 32  # distinct error kinds kept by name; any further ones count as "other"
MAX_DURATION_S = 24 * 3600.0
MAX_STREAMS = 1024
_RSS_LINE = re.compile(r"^process_resident_memory_bytes(?:\{[^}]*\})?\s+([0-9.eE+]+)\s*$", re.MULTILINE)


class SoakTransport(str, Enum):
    REST = "rest"
    WS = "ws"


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine's loopback: 127.0.0.0/8, ::1, localhost."""
    import ipaddress

    name = host.strip("[]").lower()
    if name in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def check_url(url: str, allow_remote: bool = False) -> str:
    """The base URL without a trailing slash; ValueError for a non-http URL or a host other than loopback
    (unless ``allow_remote``)."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(f"--url: expected http://HOST:PORT, got {url!r}")
    if not allow_remote and not is_loopback(parts.hostname):
        raise ValueError(
            f"--url {url!r}: refusing to send load to {parts.hostname!r}, which is not this machine's loopback "
            "(127.0.0.1, ::1, localhost); pass --allow-remote to target another host on purpose"
        )
    return url.rstrip("/")


class LatencyHistogram:
    """Counts of latencies in log-spaced buckets (0.5 ms to ~20 min, 2% wide): fixed memory, any run length.

    Quantiles are read at a bucket's upper edge, so within 2% of the exact value."""

    RATIO = 1.02
    LOW_MS = 0.5

    def __init__(self) -> None:
        n = int(math.log(2.4e6 / self.LOW_MS) / math.log(self.RATIO)) + 1
        self.edges = [self.LOW_MS * self.RATIO**i for i in range(n)]
        self.counts = [0] * (n + 1)
        self.total = 0
        self.sum_ms = 0.0
        self.max_ms = 0.0

    def add(self, ms: float) -> None:
        self.counts[bisect.bisect_left(self.edges, ms)] += 1
        self.total += 1
        self.sum_ms += ms
        self.max_ms = max(self.max_ms, ms)

    def merge(self, other: LatencyHistogram) -> None:
        for i, c in enumerate(other.counts):
            self.counts[i] += c
        self.total += other.total
        self.sum_ms += other.sum_ms
        self.max_ms = max(self.max_ms, other.max_ms)

    def quantile(self, q: float) -> float:
        if self.total == 0:
            return 0.0
        rank = max(1, math.ceil(q * self.total))
        seen = 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return min(self.edges[i] if i < len(self.edges) else self.max_ms, self.max_ms)
        return self.max_ms


class Stats:
    """What the streams report, one interval at a time (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._interval = LatencyHistogram()
        self._errors: Counter[str] = Counter()
        self.total = LatencyHistogram()
        self.errors: Counter[str] = Counter()

    def frame(self, ms: float) -> None:
        with self._lock:
            self._interval.add(ms)

    def error(self, kind: str) -> None:
        with self._lock:
            known = kind in self.errors or kind in self._errors
            if not known and len(self.errors.keys() | self._errors.keys()) >= MAX_ERROR_KINDS:
                kind = "other"
            self._errors[kind] += 1

    def take(self) -> tuple[LatencyHistogram, Counter[str]]:
        """The interval's latencies and errors, folded into the totals; a fresh interval starts."""
        with self._lock:
            hist, errors = self._interval, self._errors
            self._interval, self._errors = LatencyHistogram(), Counter()
            self.total.merge(hist)
            self.errors.update(errors)
        return hist, errors


@dataclass
class Interval:
    """One reporting interval: ``t_s`` seconds after the streams started (its end)."""

    t_s: float
    frames: int
    fps: float
    p50_ms: float
    p99_ms: float
    errors: dict[str, int]
    rss_mib: float | None


@dataclass
class SoakReport:
    url: str
    streams: int
    transports: list[str]
    duration_s: float
    elapsed_s: float
    frames: int
    fps: float
    p50_ms: float
    p99_ms: float
    max_ms: float
    errors: dict[str, int]
    rss_source: str
    intervals: list[Interval] = field(default_factory=list)
    rss_slope_mib_per_min: float | None = None  # over the second half of the run (after warm-up)
    rss_range_mib: float | None = None  # max - min over the second half
    rss_first_mib: float | None = None
    rss_last_mib: float | None = None
    rss_flat: bool | None = None
    sessions_created: int = 0
    sessions_deleted: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def rss_from_metrics(text: str) -> float | None:
    """``process_resident_memory_bytes`` of a Prometheus exposition, in MiB."""
    m = _RSS_LINE.search(text)
    return float(m.group(1)) / 2**20 if m else None


def _error_kind(exc: BaseException) -> str:
    """A short, bounded name of what went wrong: ``HTTP 429 too_many_sessions``, ``ws close 4404``, ..."""
    if isinstance(exc, StreamClosed):
        return f"ws close {exc.code}"
    if isinstance(exc, ServiceUnavailable):
        cause = exc.__cause__
        return f"unreachable {type(cause).__name__ if cause is not None else ''}".strip()
    if isinstance(exc, ServiceError):
        kind = exc.body.error.value if exc.body is not None else "no body"
        return f"HTTP {exc.status} {kind}"
    if isinstance(exc, TimeoutError):
        return "timeout"
    return type(exc).__name__


class SoakError(RuntimeError):
    """The soak could not start (e.g. the server refused its sessions); nothing is left behind."""


def _session_gone(exc: BaseException) -> bool:
    if isinstance(exc, StreamClosed):
        return exc.code == 4404
    return isinstance(exc, ServiceError) and exc.status == 404


class _Stream:
    """One stream: its session, its frames in a loop, until ``stop`` or its frame count."""

    def __init__(self, index: int, soak: Soak, transport: SoakTransport, jpegs: Sequence[bytes]) -> None:
        self.index, self.soak, self.transport, self.jpegs = index, soak, transport, jpegs
        self.session_id: str | None = None
        self.next_index = 1  # REST: the frame_index of the session's next frame
        self.frames = 0

    def run(self) -> None:
        try:
            self._run()
        except Exception as exc:  # noqa: BLE001 - a stream that cannot go on is reported, the others go on
            self.soak.stats.error(f"stream stopped: {_error_kind(exc)}")

    def _run(self) -> None:
        soak = self.soak
        with TrackingClient(soak.url, api_key=soak.api_key, timeout_s=soak.request_timeout_s) as client:
            soak.started.wait()
            reconnects = 0
            while not soak.stop.is_set() and self.frames < soak.max_frames_per_stream:
                try:
                    if self.session_id is None:
                        self.session_id = soak.create_session(client)
                        self.next_index = 1
                    if self.transport is SoakTransport.WS:
                        self._ws()
                    else:
                        self._rest(client)
                except Exception as exc:  # counted; the stream reconnects (bounded)
                    soak.stats.error(_error_kind(exc))
                    reconnects += 1
                    if reconnects > soak.max_reconnects:
                        raise
                    if _session_gone(exc):
                        self.session_id = None  # gone (evicted, or the replica lost it): a new one
                    soak.stop.wait(min(5.0, 0.2 * reconnects))

    def _next_jpeg(self) -> bytes:
        return self.jpegs[(self.index * 7 + self.frames) % len(self.jpegs)]

    def _rest(self, client: TrackingClient) -> None:
        soak, sid = self.soak, self.session_id
        assert sid is not None
        while not soak.stop.is_set() and self.frames < soak.max_frames_per_stream:
            soak.pace(self)
            t = time.perf_counter()
            try:
                response = client.track(sid, self._next_jpeg(), frame_index=self.next_index)
            except ServiceError as exc:
                body = exc.body
                if body is not None and body.expected_frame_index is not None:  # e.g. after a lost response
                    soak.stats.error(_error_kind(exc))
                    self.next_index = body.expected_frame_index
                    continue
                raise
            soak.stats.frame((time.perf_counter() - t) * 1e3)
            self.frames += 1
            self.next_index = response.frame_index + 1

    def _ws(self) -> None:
        soak, sid = self.soak, self.session_id
        assert sid is not None
        with StreamClient.connect(soak.url, sid, api_key=soak.api_key, on_full=OnFull.WAIT) as ws:
            while not soak.stop.is_set() and self.frames < soak.max_frames_per_stream:
                soak.pace(self)
                t = time.perf_counter()
                ws.send(self._next_jpeg())
                message = ws.recv(timeout_s=soak.request_timeout_s)
                if isinstance(message, FrameResponse):
                    soak.stats.frame((time.perf_counter() - t) * 1e3)
                    self.frames += 1
                elif isinstance(message, StreamError):
                    soak.stats.error(f"ws error {message.error.value}")
                else:
                    return
            ws.end()


class Soak:
    """``Soak(url, ...).run(print)``: the streams, the interval lines, the report."""

    def __init__(
        self,
        url: str,
        streams: int = 64,
        duration_s: float = 600.0,
        interval_s: float = 30.0,
        transports: Sequence[SoakTransport] = (SoakTransport.REST,),
        frame_dirs: Sequence[Path] | None = None,
        api_key: str | None = None,
        pid: int | None = None,
        fps_per_stream: float | None = None,
        request_timeout_s: float = 120.0,
        allow_remote: bool = False,
        rss_flat_mib_per_min: float = 1.0,
        max_reconnects: int = 20,
    ) -> None:
        self.url = check_url(url, allow_remote)
        if not 1 <= streams <= MAX_STREAMS:
            raise ValueError(f"--streams: expected 1 to {MAX_STREAMS} streams, got {streams}")
        if not 0 < duration_s <= MAX_DURATION_S:
            raise ValueError(f"--duration: expected 0 < seconds <= {MAX_DURATION_S:g}, got {duration_s:g}")
        if not 0 < interval_s:
            raise ValueError(f"--interval: expected seconds > 0, got {interval_s:g}")
        if fps_per_stream is not None and fps_per_stream <= 0:
            raise ValueError(f"--fps: expected frames/s > 0, got {fps_per_stream:g}")
        if not transports:
            raise ValueError("expected at least one transport (rest, ws)")
        self.streams, self.duration_s, self.interval_s = streams, duration_s, interval_s
        self.transports = list(transports)
        self.api_key, self.pid = api_key, pid
        self.fps_per_stream = fps_per_stream
        self.request_timeout_s = request_timeout_s
        self.rss_flat_mib_per_min = rss_flat_mib_per_min
        self.max_reconnects = max_reconnects
        # Bounded in count as well as in time: no stream sends more than 100 frames/s for the whole duration.
        self.max_frames_per_stream = int(math.ceil(duration_s * 100))
        self.sequences = load_sequences(frame_dirs or [d for d in DEFAULT_FRAME_DIRS if d.is_dir()])
        self.stats = Stats()
        self.stop = threading.Event()
        self.started = threading.Event()
        self._t0 = 0.0
        self._sessions_lock = threading.Lock()
        self._sessions: set[str] = set()
        self.sessions_created = 0
        self.sessions_deleted = 0
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=30.0)

    # -- sessions --------------------------------------------------------------------------------------------
    def create_session(self, client: TrackingClient) -> str:
        session = client.create_session(SessionOptions(fps=25.0))
        with self._sessions_lock:
            self._sessions.add(session.session_id)
            self.sessions_created += 1
        return str(session.session_id)

    def _open_sessions(self, streams: Sequence[_Stream]) -> None:
        """One session per stream, before any frame: a refusal (429: the server's cap or this key's quota)
        stops the soak at once with the server's words, after deleting the sessions it had made."""
        with TrackingClient(self.url, api_key=self.api_key, timeout_s=self.request_timeout_s) as client:
            for stream in streams:
                try:
                    stream.session_id = self.create_session(client)
                except ServiceError as exc:
                    self._delete_sessions()
                    self._http.close()
                    hint = ""
                    if exc.status == 429:
                        hint = (" (the soak needs one session per stream: use fewer --streams, a key without a "
                                "quota, or raise GSDT_MAX_SESSIONS / GSDT_MAX_SESSIONS_PER_KEY)")
                    raise SoakError(f"session {self.sessions_created + 1} of {len(streams)} refused: {exc}{hint}") \
                        from exc

    def _delete_sessions(self) -> None:
        with self._sessions_lock:
            sessions = sorted(self._sessions)
            self._sessions.clear()
        for sid in sessions:
            try:
                response = self._http.delete(f"/v1/sessions/{sid}")
                if response.status_code in (204, 404):
                    self.sessions_deleted += response.status_code == 204
            except httpx.HTTPError:
                self.stats.error("delete failed")

    def pace(self, stream: _Stream) -> None:
        """With ``fps_per_stream``, wait until this stream's next frame is due."""
        if self.fps_per_stream is None:
            return
        due = self._t0 + stream.frames / self.fps_per_stream
        delay = due - time.perf_counter()
        if delay > 0:
            self.stop.wait(delay)

    # -- memory ----------------------------------------------------------------------------------------------
    @property
    def rss_source(self) -> str:
        return f"/proc/{self.pid}/status VmRSS" if self.pid else f"{self.url}/metrics process_resident_memory_bytes"

    def rss_mib(self) -> float | None:
        if self.pid:
            return proc_status_mib(self.pid, "VmRSS")
        try:
            response = self._http.get("/metrics")
        except httpx.HTTPError:
            self.stats.error("metrics unreachable")
            return None
        if response.status_code != 200:
            self.stats.error(f"metrics HTTP {response.status_code}")
            return None
        return rss_from_metrics(response.text)

    # -- the run ---------------------------------------------------------------------------------------------
    def run(self, emit: Callable[[str], None] = print) -> SoakReport:
        threads: list[threading.Thread] = []
        streams = [
            _Stream(i, self, self.transports[i % len(self.transports)], self.sequences[i % len(self.sequences)])
            for i in range(self.streams)
        ]
        self._open_sessions(streams)
        rss0 = self.rss_mib()
        emit(f"soak: {self.streams} streams ({', '.join(t.value for t in self.transports)}) of "
             f"{sum(len(s) for s in self.sequences)} real frames ({len(self.sequences)} sequences, looped) against "
             f"{self.url} for {self.duration_s:g} s; RSS from {self.rss_source}: "
             f"{'n/a' if rss0 is None else f'{rss0:.0f} MiB'} before")
        emit(f"{'t s':>6s} {'frames':>7s} {'f/s':>7s} {'p50 ms':>8s} {'p99 ms':>8s} {'RSS MiB':>8s}  errors")
        intervals: list[Interval] = []
        try:
            for s in streams:
                t = threading.Thread(target=s.run, name=f"soak-stream-{s.index}", daemon=True)
                t.start()
                threads.append(t)
            self._t0 = time.perf_counter()
            self.started.set()
            end = self._t0 + self.duration_s
            last = self._t0
            while True:
                now = time.perf_counter()
                if now >= end or all(not t.is_alive() for t in threads):
                    break
                self.stop.wait(min(self.interval_s - (now - last), end - now, self.interval_s))
                now = time.perf_counter()
                if now - last >= self.interval_s - 1e-3 or now >= end:
                    intervals.append(self._interval(now, now - last))
                    emit(_interval_line(intervals[-1]))
                    last = now
        except KeyboardInterrupt:
            emit("soak: interrupted; stopping the streams")
        finally:
            self.stop.set()
            for t in threads:
                t.join(self.request_timeout_s + 10)
            elapsed = time.perf_counter() - self._t0 if self._t0 else 0.0
            if self._t0 and (not intervals or elapsed - intervals[-1].t_s > 0.5):
                intervals.append(self._interval(time.perf_counter(), elapsed - (intervals[-1].t_s if intervals else 0)))
                emit(_interval_line(intervals[-1]))
            self._delete_sessions()
            self._http.close()
        return self._report(intervals, elapsed)

    def _interval(self, now: float, span: float) -> Interval:
        hist, errors = self.stats.take()
        return Interval(
            t_s=round(now - self._t0, 1),
            frames=hist.total,
            fps=hist.total / span if span > 0 else 0.0,
            p50_ms=hist.quantile(0.50),
            p99_ms=hist.quantile(0.99),
            errors=dict(errors),
            rss_mib=self.rss_mib(),
        )

    def _report(self, intervals: list[Interval], elapsed: float) -> SoakReport:
        total = self.stats.total
        report = SoakReport(
            url=self.url,
            streams=self.streams,
            transports=[t.value for t in self.transports],
            duration_s=self.duration_s,
            elapsed_s=elapsed,
            frames=total.total,
            fps=total.total / elapsed if elapsed > 0 else 0.0,
            p50_ms=total.quantile(0.50),
            p99_ms=total.quantile(0.99),
            max_ms=total.max_ms,
            errors=dict(self.stats.errors),
            rss_source=self.rss_source,
            intervals=intervals,
            sessions_created=self.sessions_created,
            sessions_deleted=self.sessions_deleted,
        )
        rss = [(i.t_s, i.rss_mib) for i in intervals if i.rss_mib is not None]
        if rss:
            report.rss_first_mib, report.rss_last_mib = rss[0][1], rss[-1][1]
        half = [(t, m) for t, m in rss if t >= elapsed / 2]
        if len(half) >= 2:
            ts, ms = np.asarray([t for t, _ in half]), np.asarray([m for _, m in half])
            report.rss_slope_mib_per_min = float(np.polyfit(ts / 60.0, ms, 1)[0])
            report.rss_range_mib = float(ms.max() - ms.min())
            report.rss_flat = abs(report.rss_slope_mib_per_min) <= self.rss_flat_mib_per_min
        return report


def load_sequences(dirs: Sequence[Path]) -> list[list[bytes]]:
    """The JPEG bytes of each folder's frames in name order; ValueError when a folder has none."""
    out: list[list[bytes]] = []
    for d in dirs:
        files = sorted(Path(d).glob("*.jpg"))
        if not files:
            raise ValueError(f"--frames-dir {d}: expected a folder of .jpg frames, found none")
        out.append([p.read_bytes() for p in files])
    if not out:
        raise ValueError("no frame folders: pass --frames-dir DIR (a folder of .jpg frames)")
    return out


def _errors_text(errors: dict[str, int]) -> str:
    return ", ".join(f"{k}: {v}" for k, v in sorted(errors.items())) or "-"


def _interval_line(i: Interval) -> str:
    rss = "n/a" if i.rss_mib is None else f"{i.rss_mib:.0f}"
    errors = _errors_text(i.errors)
    return f"{i.t_s:6.0f} {i.frames:7d} {i.fps:7.2f} {i.p50_ms:8.0f} {i.p99_ms:8.0f} {rss:>8s}  {errors}"


def format_soak_report(r: SoakReport) -> str:
    lines = [
        "",
        f"soak summary: {r.streams} streams ({', '.join(r.transports)}) against {r.url}, {r.elapsed_s:.0f} s "
        f"(asked {r.duration_s:g} s); sessions created {r.sessions_created}, deleted at the end {r.sessions_deleted}",
        f"  {'frames':>14s}  {r.frames}",
        f"  {'frames/s':>14s}  {r.fps:.2f} in all, {r.fps / max(1, r.streams):.3f} per stream",
        f"  {'latency ms':>14s}  p50 {r.p50_ms:.0f}, p99 {r.p99_ms:.0f}, max {r.max_ms:.0f}",
        f"  {'errors':>14s}  {sum(r.errors.values())} ({_errors_text(r.errors)})",
    ]
    if r.rss_first_mib is not None and r.rss_last_mib is not None:
        lines.append(f"  {'RSS MiB':>14s}  first interval {r.rss_first_mib:.0f}, last {r.rss_last_mib:.0f} "
                     f"({r.rss_source})")
    if r.rss_slope_mib_per_min is not None and r.rss_range_mib is not None:
        verdict = "flat" if r.rss_flat else "NOT flat"
        lines.append(f"  {'RSS 2nd half':>14s}  slope {r.rss_slope_mib_per_min:+.2f} MiB/min, max-min "
                     f"{r.rss_range_mib:.1f} MiB: {verdict} after warm-up")
    else:
        lines.append(f"  {'RSS 2nd half':>14s}  too few samples for a slope (run longer than two intervals)")
    return "\n".join(lines)
