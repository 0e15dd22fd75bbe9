"""The benchmark's clients: N concurrent streams against a ``BenchServer``, one thread per stream, each with its
own session, sending the bundled TUD-Stadtmitte JPEG frames one after another (REST ``POST
/v1/sessions/{id}/frames`` or the WebSocket ``/v1/sessions/{id}/stream``). A transport (``parse_transport``) is
``rest`` or ``ws``, each frame waiting for its result, ``ws-wN``: a WebSocket stream that keeps N frames sent
ahead of their results (``on_full=wait``), as ``gsdt stream --window N`` sends a file, or ``rest-wN``: N REST
requests of the stream in flight, each with its ``frame_index`` (the server takes them in order). Each stream
first sends ``warmup`` frames that are not timed (a stream's first frames choose its input size,
``gsdt_core.input_sizer``): the figures are a running stream's, as ``gsdt_core.bench.track_fps`` measures the
in-process step they are compared with. Every request loop is bounded in count and time; only loopback is contacted."""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from gsdt_core.procfs import proc_cpu_s
from service.bench.server import BenchServer, RssSampler


def parse_transport(name: str) -> tuple[str, int]:
    """A benchmark transport -> ``(kind, window)``: ``rest`` and ``ws`` send each frame after the previous one's
    result (window 1), ``ws-wN`` / ``rest-wN`` keep N >= 1 frames of the stream sent ahead of their results.

    Raises ValueError naming what is accepted."""
    for kind in ("rest", "ws"):
        if name == kind:
            return kind, 1
        window = name[len(kind) + 2:] if name.startswith(f"{kind}-w") else ""
        if window.isdigit() and int(window) >= 1:
            return kind, int(window)
    raise ValueError(f"unknown transport {name!r}; expected rest, ws, rest-wN or ws-wN (N >= 1 frames ahead, e.g. "
                     "ws-w2)")


@dataclass
class LoadResult:
    """One transport at one concurrency.

    Attributes:
        transport: ``"rest"``, ``"ws"``, ``"rest-wN"`` or ``"ws-wN"`` (``parse_transport``).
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
                # ``window`` requests in flight (each on a pool thread, over the client's connection pool), their
                # answers read in order; window 1: each frame after the previous one's result
                with ThreadPoolExecutor(window, thread_name_prefix="bench-rest") as pool:
                    pending: deque[tuple[float, Future[FrameResponse]]] = deque()
                    i = warmup
                    while True:
                        while i < warmup + frames and len(pending) < window and time.perf_counter() <= deadline:
                            pending.append((time.perf_counter(), pool.submit(
                                client.track, sid, jpegs[(offset + i) % len(jpegs)], frame_index=i + 1)))
                            i += 1
                        if not pending:
                            break
                        t, answer = pending.popleft()
                        try:
                            resp = answer.result()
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
        cpu_at_start[:] = [proc_cpu_s(pid), time.process_time()]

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
    with RssSampler(pid) as sampler:
        for t in threads:
            t.start()
        for t in threads:
            t.join(max_seconds + 240)
    # from the timed start to the last stream's end (its session's deletion and the RSS sampler included)
    server_cpu, client_cpu = ((proc_cpu_s(pid) - cpu_at_start[0], time.process_time() - cpu_at_start[1])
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
