"""End-to-end service benchmark: a real uvicorn server in a subprocess on 127.0.0.1, N concurrent streams.

The server process builds the benchmark engine (``gsdt_core.bench.make_engines``: the same network as the
model-only figures), warms it up before it listens, and serves ``service.app.create_app``. This process plays
the clients: one thread per stream, each with its own session, sending the bundled TUD-Stadtmitte JPEG frames
one after another (REST ``POST /v1/sessions/{id}/frames`` or the WebSocket ``/v1/sessions/{id}/stream``). A
transport (``parse_transport``) is ``rest`` or ``ws``, each frame waiting for its result, or ``ws-wN``: a
WebSocket stream that keeps N frames sent ahead of their results (``on_full=wait``), as ``gsdt stream --window N``
sends a file. Each stream first sends ``warmup`` frames that are not timed (a stream's first frames choose its
input size, ``gsdt_core.input_sizer``): the figures are a running stream's, as ``gsdt_core.bench.track_fps``
measures the in-process step they are compared with. That in-process figure can be measured in the same run,
in rounds between the service's (``bench_service(inprocess=...)``), so that each service figure has a baseline
from the same minutes of a shared host. Every request loop is bounded in count and time; only loopback is
contacted.

Run as a module (``python -m service.bench --serve CONFIG_JSON``) it is the server process.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

READY_LINE = "GSDT-BENCH-SERVER-READY"


def parse_transport(name: str) -> tuple[str, int]:
    """A benchmark transport -> ``(kind, window)``: ``rest`` and ``ws`` send each frame after the previous one's
    result (window 1), ``ws-wN`` keeps N >= 1 frames of a WebSocket stream sent ahead of their results.

    Raises ValueError naming what is accepted."""
    if name == "rest":
        return "rest", 1
    if name == "ws":
        return "ws", 1
    window = name[len("ws-w"):] if name.startswith("ws-w") else ""
    if window.isdigit() and int(window) >= 1:
        return "ws", int(window)
    raise ValueError(f"unknown transport {name!r}; expected rest, ws or ws-wN (N >= 1 frames ahead, e.g. ws-w2)")


@dataclass
class LoadResult:
    """One transport at one concurrency.

    Attributes:
        transport: ``"rest"``, ``"ws"`` or ``"ws-wN"`` (``parse_transport``).
        streams: concurrent streams (one session each).
        frames: frames sent in all (``streams * frames_per_stream``).
        throughput_fps: frames answered per second, all streams together (first send to last answer).
        per_stream_fps_min, per_stream_fps_max: the slowest and fastest stream's own frames/s.
        p50_ms, p95_ms, p99_ms: latency of one frame (send to result; with a window, the time it waits behind the
            frames ahead of it included), all streams pooled.
        rss_peak_mb: the server's largest resident memory seen during the run (sampled every 20 ms).
        rss_per_session_mb: (rss_peak_mb - the server's RSS just before the run) / streams: what the live
            sessions and the batches they make add (the serialised session state itself is a few kB).
        server_step_ms: mean of the server's own ``engine`` (batched step) + ``image_decode`` time per frame,
            read from the responses' ``timings_ms``: the in-process work, measured under the same load.
        overhead_ms: mean round trip - server_step_ms (HTTP/WebSocket, event loop, queueing, client).
        server_cpu_ms, client_cpu_ms: CPU time per answered frame of the server process (all its threads, from
            ``/proc/<pid>/stat``) and of this one (the client threads, ``time.process_time``) over the run. On a
            shared host, CPU time says what a frame costs where wall time also carries the host's other load;
            the server's against ``gsdt_core.bench.TrackRun.cpu_ms_per_frame`` is the service's own overhead.
        errors: requests that failed.
        round_fps: with rounds (``merge_rounds``), each round's throughput in order; ``throughput_fps`` is then
            their median, the latencies and ``server_step_ms`` / ``overhead_ms`` the frame-weighted means of the
            rounds', the peaks and errors over all of them.
        inprocess_fps: the in-process figure this run is held to (``bench_service(inprocess=...)``): the median of
            the in-process rounds measured just before, between and just after this concurrency's service rounds;
            0 when none was measured.
    """

    transport: str
    streams: int
    frames: int
    throughput_fps: float
    per_stream_fps_min: float
    per_stream_fps_max: float
    p50_ms: float
    p95_ms: float
    p99_ms: float
    rss_peak_mb: float
    rss_per_session_mb: float
    server_step_ms: float = 0.0
    overhead_ms: float = 0.0
    errors: int = 0
    round_fps: list[float] = field(default_factory=list)
    inprocess_fps: float = 0.0
    server_cpu_ms: float = 0.0
    client_cpu_ms: float = 0.0


@dataclass
class ServiceBench:
    """One server's runs; ``inprocess_round_fps``: the in-process rounds in the order they ran (none without
    ``inprocess``)."""

    variant: str
    input: list[int]
    rss_idle_mb: float
    rss_hwm_mb: float
    startup_s: float
    runs: list[LoadResult] = field(default_factory=list)
    warmup_frames: int = 0
    inprocess_round_fps: list[float] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _proc_status(pid: int, key: str) -> float:
    """A ``/proc/<pid>/status`` memory field (``VmRSS``, ``VmHWM``) in MiB; 0 where unavailable."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def _proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads) from ``/proc/<pid>/stat``; 0 where unavailable."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
    except (OSError, IndexError):
        return 0.0
    # fields[0] is the state (field 3 of proc(5)); utime and stime are fields 14 and 15
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _RssSampler:
    """Samples a process's RSS in a thread; ``peak`` is the largest seen."""

    def __init__(self, pid: int, interval_s: float = 0.02) -> None:
        self.pid, self.interval_s, self.peak = pid, interval_s, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _proc_status(self.pid, "VmRSS"))
            self._stop.wait(self.interval_s)

    def __enter__(self) -> _RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)


class BenchServer:
    """The server subprocess: ``with BenchServer(spec) as srv: srv.url``.

    ``spec``: ``{"config": ModelConfig dict, "variant": str, "weights": str | None, "threads": int | None,
    "max_batch": int, "warmup_batches": [int]}``.
    """

    def __init__(self, spec: dict, start_timeout_s: float = 240.0) -> None:
        self.spec = dict(spec)
        self.port = _free_port()
        self.spec["port"] = self.port
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen[str] | None = None
        self.startup_s = 0.0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> BenchServer:
        start = time.perf_counter()
        env = dict(os.environ)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.bench", "--serve", json.dumps(self.spec)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )
        ready = threading.Event()
        lines: list[str] = []

        def read() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:
                lines.append(line)
                if line.startswith(READY_LINE):
                    ready.set()

        threading.Thread(target=read, name="bench-server-stdout", daemon=True).start()
        deadline = time.monotonic() + self.start_timeout_s
        while not ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                err = self.proc.stderr.read() if self.proc.stderr and self.proc.poll() is not None else ""
                self.__exit__(None, None, None)
                raise RuntimeError(f"the benchmark server did not start: {err[-2000:]}")
        self.startup_s = time.perf_counter() - start
        return self

    def rss_mb(self) -> float:
        return _proc_status(self.proc.pid, "VmRSS") if self.proc else 0.0

    def hwm_mb(self) -> float:
        return _proc_status(self.proc.pid, "VmHWM") if self.proc else 0.0

    def __exit__(self, *exc: object) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        if self.proc.stderr:
            threading.Thread(target=self.proc.stderr.read, daemon=True).start()


def _stream_worker(url: str, transport: str, jpegs: Sequence[bytes], offset: int, frames: int,
                   barrier: threading.Barrier, out: dict, deadline: float, warmup: int = 0) -> None:
    """One stream: a session, ``warmup`` untimed frames, then ``frames`` frames in order (each waits for its
    result), latencies into ``out``; a stream that fails records ``error`` (and its frames count as errors)
    instead of raising."""
    try:
        _stream(url, transport, jpegs, offset, frames, barrier, out, deadline, warmup)
    except Exception as exc:  # noqa: BLE001 - reported in the result
        out["error"] = f"{type(exc).__name__}: {exc}"
        try:
            barrier.abort()
        except threading.BrokenBarrierError:
            pass


def _stream(url: str, transport: str, jpegs: Sequence[bytes], offset: int, frames: int,
            barrier: threading.Barrier, out: dict, deadline: float, warmup: int = 0) -> None:
    import httpx

    from api_schemas import FrameResponse, OnFull
    from service.client import StreamClient, TrackingClient

    lat: list[float] = []
    server: list[float] = []
    errors = 0
    start = end = time.perf_counter()
    with TrackingClient(url, timeout_s=120.0) as client:
        # Only the frame rate is set: every other option keeps the server's default.
        created = httpx.post(f"{url}/v1/sessions", json={"fps": 25.0}, headers={"Accept": "application/json"},
                             timeout=60.0)
        created.raise_for_status()
        sid = str(created.json()["session_id"])
        try:
            kind, window = parse_transport(transport)
            if kind == "ws":
                # on_full=wait, as gsdt stream sends a file: a frame sent ahead waits in the server's queue
                with StreamClient.connect(url, sid, on_full=OnFull.WAIT) as ws:
                    for i in range(warmup):
                        ws.send(jpegs[(offset + i) % len(jpegs)])
                        if not isinstance(ws.recv(timeout_s=120.0), FrameResponse):
                            raise RuntimeError(f"warm-up frame {i + 1} got no result")
                    barrier.wait(120)
                    start = time.perf_counter()
                    sent_at: deque[float] = deque()  # the frames in flight, oldest first (results come in order)
                    i = warmup
                    while True:
                        while i < warmup + frames and len(sent_at) < window and time.perf_counter() <= deadline:
                            sent_at.append(time.perf_counter())
                            ws.send(jpegs[(offset + i) % len(jpegs)])
                            i += 1
                        if not sent_at:
                            break
                        msg = ws.recv(timeout_s=120.0)
                        t = sent_at.popleft()
                        if isinstance(msg, FrameResponse):
                            lat.append((time.perf_counter() - t) * 1e3)
                            server.append(_server_step(msg.timings_ms))
                        else:
                            errors += 1
                    end = time.perf_counter()
                    ws.end()
            else:
                for i in range(warmup):
                    client.track(sid, jpegs[(offset + i) % len(jpegs)], frame_index=i + 1)
                barrier.wait(120)
                start = time.perf_counter()
                for i in range(warmup, warmup + frames):
                    if time.perf_counter() > deadline:
                        break
                    t = time.perf_counter()
                    try:
                        resp = client.track(sid, jpegs[(offset + i) % len(jpegs)], frame_index=i + 1)
                        lat.append((time.perf_counter() - t) * 1e3)
                        server.append(_server_step(resp.timings_ms))
                    except Exception:  # noqa: BLE001 - counted, the run goes on
                        errors += 1
                end = time.perf_counter()
        finally:
            try:
                client.delete_session(sid)
            except Exception:  # noqa: BLE001
                pass
    out.update(lat=lat, server=server, errors=errors, start=start, end=end)


def _server_step(timings: dict[str, float]) -> float:
    """The server's in-process work for one frame: its batched engine step and its JPEG decode (ms)."""
    return float(timings.get("engine", 0.0)) + float(timings.get("image_decode", 0.0))


def run_load(server: BenchServer, transport: str, streams: int, frames_per_stream: int,
             jpegs: Sequence[bytes], idle_rss_mb: float, max_seconds: float = 120.0, warmup: int = 0) -> LoadResult:
    """``streams`` concurrent streams of ``frames_per_stream`` timed frames each over ``transport``, each after
    ``warmup`` untimed ones."""
    if server.proc is None:
        raise RuntimeError("the bench server is not running (use it as a context manager)")
    pid = server.proc.pid
    cpu_at_start: list[float] = []  # server, client: when every stream is warm, as the timed frames start

    def timed_start() -> None:
        cpu_at_start[:] = [_proc_cpu_s(pid), time.process_time()]

    barrier = threading.Barrier(streams, action=timed_start)
    outs: list[dict] = [{} for _ in range(streams)]
    deadline = time.perf_counter() + max_seconds
    threads = [
        threading.Thread(target=_stream_worker, name=f"bench-stream-{i}",
                         args=(server.url, transport, jpegs, i * 5, frames_per_stream, barrier, outs[i], deadline,
                               warmup),
                         daemon=True)
        for i in range(streams)
    ]
    before = server.rss_mb()
    with _RssSampler(pid) as sampler:
        for t in threads:
            t.start()
        for t in threads:
            t.join(max_seconds + 240)
    # from the timed start to the last stream's end (its session's deletion and the RSS sampler included)
    server_cpu, client_cpu = ((_proc_cpu_s(pid) - cpu_at_start[0], time.process_time() - cpu_at_start[1])
                              if cpu_at_start else (0.0, 0.0))
    done = [o for o in outs if "lat" in o]
    lat = [x for o in done for x in o["lat"]]
    steps = [x for o in done for x in o.get("server", [])]
    errors = sum(o["errors"] for o in done) + (streams - len(done)) * frames_per_stream
    if not done or not lat:
        return LoadResult(transport, streams, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, sampler.peak, 0.0, errors)
    span = max(o["end"] for o in done) - min(o["start"] for o in done)
    per_stream = [len(o["lat"]) / (o["end"] - o["start"]) for o in done if o["end"] > o["start"]]
    pct = np.percentile(np.asarray(lat), [50, 95, 99])
    return LoadResult(
        transport=transport,
        streams=streams,
        frames=len(lat),
        throughput_fps=len(lat) / span if span > 0 else 0.0,
        per_stream_fps_min=min(per_stream) if per_stream else 0.0,
        per_stream_fps_max=max(per_stream) if per_stream else 0.0,
        p50_ms=float(pct[0]),
        p95_ms=float(pct[1]),
        p99_ms=float(pct[2]),
        rss_peak_mb=sampler.peak,
        rss_per_session_mb=max(0.0, sampler.peak - before) / streams,
        server_step_ms=float(np.mean(steps)) if steps else 0.0,
        overhead_ms=float(np.mean(lat)) - float(np.mean(steps)) if steps else 0.0,
        errors=errors,
        server_cpu_ms=server_cpu * 1e3 / len(lat),
        client_cpu_ms=client_cpu * 1e3 / len(lat),
    )


ONE_STREAM_ROUNDS = 3  # gsdt bench's one-stream runs, service and in-process alike (not --quick)


def frames_per_round(frames_per_stream: int, min_frames: int, streams: int, rounds: int) -> int:
    """Timed frames each stream sends in one round: ``frames_per_stream``, at least ``min_frames`` in all over the
    streams, split equally over ``rounds`` (the in-process ``gsdt track`` figure takes as many, ``track_fps``)."""
    per_stream = max(frames_per_stream, -(-min_frames // streams))
    return max(1, -(-per_stream // rounds))


def merge_rounds(rounds: Sequence[LoadResult]) -> LoadResult:
    """One transport's rounds at one concurrency as one result (``LoadResult.round_fps``): a burst of load from
    elsewhere on the host spoils one round, not the figure."""
    if not rounds:
        raise ValueError("no rounds to merge")
    frames = sum(r.frames for r in rounds)

    def weighted(values: Sequence[float]) -> float:
        return float(sum(v * r.frames for v, r in zip(values, rounds, strict=True)) / frames) if frames else 0.0

    first = rounds[0]
    return LoadResult(
        transport=first.transport, streams=first.streams, frames=frames,
        throughput_fps=float(np.median([r.throughput_fps for r in rounds])),
        per_stream_fps_min=min(r.per_stream_fps_min for r in rounds),
        per_stream_fps_max=max(r.per_stream_fps_max for r in rounds),
        p50_ms=weighted([r.p50_ms for r in rounds]), p95_ms=weighted([r.p95_ms for r in rounds]),
        p99_ms=weighted([r.p99_ms for r in rounds]),
        rss_peak_mb=max(r.rss_peak_mb for r in rounds),
        rss_per_session_mb=max(r.rss_per_session_mb for r in rounds),
        server_step_ms=weighted([r.server_step_ms for r in rounds]),
        overhead_ms=weighted([r.overhead_ms for r in rounds]),
        errors=sum(r.errors for r in rounds),
        round_fps=[r.throughput_fps for r in rounds],
        server_cpu_ms=weighted([r.server_cpu_ms for r in rounds]),
        client_cpu_ms=weighted([r.client_cpu_ms for r in rounds]),
    )


def bench_service(spec: dict, jpegs: Sequence[bytes], concurrency: Sequence[int], frames_per_stream: int,
                  transports: Sequence[str] = ("rest", "ws"), min_frames: int = 0, warmup: int = 0,
                  one_stream_rounds: int = 1, inprocess: Callable[[], float] | None = None) -> ServiceBench:
    """Start one server for ``spec`` and run every (concurrency, transport); ``frames_per_stream`` timed frames
    each (at least ``min_frames`` in all per run, spread over the streams), after ``warmup`` untimed ones per
    stream. One stream runs in ``one_stream_rounds`` rounds that the transports take turns in, each a new
    session (its own warm-up) with an equal share of the frames (``merge_rounds``).

    ``inprocess``: one round of the in-process figure the runs are held to (frames/s; it runs in this process
    while the server idles), called before the first round and after every round, so that each run's
    ``LoadResult.inprocess_fps`` comes from the same minutes as its own frames."""
    for t in transports:
        parse_transport(t)  # fail before the server starts
    from gsdt_core.config import ModelConfig

    cfg = ModelConfig.from_dict(spec["config"])
    with BenchServer(spec) as server:
        time.sleep(0.5)
        idle = server.rss_mb()
        result = ServiceBench(variant=spec["variant"], input=list(cfg.input_size), rss_idle_mb=idle,
                              rss_hwm_mb=0.0, startup_s=server.startup_s, warmup_frames=warmup)
        # Each concurrency over every transport back to back, so that the transports of one row meet the same
        # spell of the host's load (one stream's REST and WS figures ran ~20 s apart before and differed by up
        # to 1.5x on this shared host; back to back, alternating by hand: 19.1 / 20.2 frames/s).
        baseline = result.inprocess_round_fps

        def measure_inprocess() -> None:
            if inprocess is not None:
                baseline.append(float(inprocess()))
                time.sleep(0.2)  # the in-process step's OpenMP threads stop spinning before the server's turn

        measure_inprocess()
        for n in concurrency:
            rounds = max(1, one_stream_rounds) if n == 1 else 1
            frames = frames_per_round(frames_per_stream, min_frames, n, rounds)
            first = len(baseline) - 1  # the round just before this concurrency's (shared with the one before)
            done: dict[str, list[LoadResult]] = {t: [] for t in transports}
            for r in range(rounds):
                for transport in (transports if r % 2 == 0 else list(reversed(transports))):
                    done[transport].append(run_load(server, transport, n, frames, jpegs, idle, warmup=warmup))
                measure_inprocess()
            around = baseline[max(0, first):]
            runs = [merge_rounds(done[t]) if rounds > 1 else done[t][0] for t in transports]
            for run in runs:
                run.inprocess_fps = float(np.median(around)) if around else 0.0
            result.runs.extend(runs)
        result.rss_hwm_mb = server.hwm_mb()
    return result


def _serve(spec: dict) -> int:
    """The server process: build and warm up the engine, then serve until SIGINT/SIGTERM."""
    import torch
    import uvicorn

    from gsdt_core.bench import make_engines
    from gsdt_core.config import ModelConfig
    from gsdt_core.pipeline import Engine
    from service.app import create_app
    from service.server import uvicorn_config
    from service.settings import Settings

    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    cfg = ModelConfig.from_dict(spec["config"])

    def build(_settings: Settings) -> Engine:
        # Built by the app's lifespan on a thread that then ends, as the service builds its own (service.threads)
        engine = make_engines(cfg, [spec["variant"]], weights=spec.get("weights"),
                              device=spec.get("device", "cpu"))[spec["variant"]]
        # as the service runs without GSDT_INPUT_SIZE: each session's input size its own (auto)
        engine.auto_input_size = bool(spec.get("auto_input_size", True))
        engine.warmup(batch_sizes=tuple(spec.get("warmup_batches", (1,))), frames=2)
        return engine

    # Passed only when set: an unset max_batch is the service's own default (1 on a CPU, 8 on a GPU).
    batch: dict[str, Any] = {"max_batch": int(spec["max_batch"])} if spec.get("max_batch") else {}
    settings = Settings(host="127.0.0.1", port=int(spec["port"]), device=spec.get("device", "cpu"), **batch,
                        max_sessions=max(64, int(spec.get("max_sessions", 64))), log_level="warning")
    app = create_app(settings, engine=build)
    server = uvicorn.Server(uvicorn_config(app, settings, log_level="warning"))

    def announce() -> None:
        while not server.started and not server.should_exit:
            time.sleep(0.02)
        if server.started:
            print(READY_LINE, flush=True)

    threading.Thread(target=announce, daemon=True).start()
    server.run()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="the gsdt bench server process (internal)")
    parser.add_argument("--serve", required=True, help="JSON spec")
    args = parser.parse_args(argv)
    return _serve(json.loads(args.serve))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
