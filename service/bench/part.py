"""The service part of ``gsdt bench``: one server per variant (the baseline and the headline one), every
(concurrency, transport) against it, and the in-process ``gsdt track`` figure of the same frames measured in
rounds between the service's (``bench_service(inprocess=...)``), so that each service figure has a baseline
from the same minutes of a shared host. ``run_service_bench`` adds it all to the model-only report of
``gsdt_core.bench.run_model_bench`` under ``service``."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from gsdt_core.bench.engines import make_engines
from gsdt_core.bench.frames import sample_jpegs
from gsdt_core.bench.run import BenchPlan
from gsdt_core.bench.track import TrackRun, track_fps
from gsdt_core.pipeline import Engine
from service.bench.load import ONE_STREAM_ROUNDS, LoadResult, frames_per_round, merge_rounds, parse_transport, run_load
from service.bench.server import BenchServer

DEFAULT_TRANSPORTS = ("rest", "rest-w2", "ws", "ws-w2")


def _no_log(_msg: str) -> None:
    pass


@dataclass(frozen=True)
class ServicePlan:
    """What the service part measures, checked before anything is timed.

    Attributes:
        streams: the concurrency levels.
        transports: ``parse_transport`` names, each run at every concurrency.
        frames_per_stream: timed frames per stream and run.
        min_frames: at least this many timed frames in all per run (spread over the streams).
        warmup: untimed frames each stream sends first (in which it chooses its input size); the in-process
            figure skips as many.
        max_batch: the server's ``GSDT_MAX_BATCH`` (None: the service's default).
        one_stream_rounds: rounds the one-stream runs are split into, the transports taking turns.
    """

    streams: tuple[int, ...] = (1, 4, 16)
    transports: tuple[str, ...] = DEFAULT_TRANSPORTS
    frames_per_stream: int = 4
    min_frames: int = 36  # one stream: ONE_STREAM_ROUNDS (3) rounds of 12 per transport
    warmup: int = 8
    max_batch: int | None = None
    one_stream_rounds: int = ONE_STREAM_ROUNDS

    def __post_init__(self) -> None:
        if self.frames_per_stream < 1 or self.warmup < 0:
            raise ValueError(f"--service-frames must be at least 1 and --service-warmup at least 0, got "
                             f"{self.frames_per_stream} and {self.warmup}")
        for t in self.transports:
            parse_transport(t)  # fail before any measurement, naming what is accepted

    @classmethod
    def create(cls, *, quick: bool = False, streams: Sequence[int] | None = None,
               transports: Sequence[str] | None = None, frames_per_stream: int | None = None,
               warmup: int | None = None, max_batch: int | None = None) -> ServicePlan:
        """A plan with the counts of a full run, or of a quick one (``quick``: streams 1 and 4, no one-stream
        rounds, 2 warm-up frames), unless given."""
        return cls(streams=tuple(streams or ((1, 4) if quick else (1, 4, 16))),
                   transports=tuple(transports or DEFAULT_TRANSPORTS),
                   frames_per_stream=frames_per_stream or 4, min_frames=0 if quick else 36,
                   warmup=warmup if warmup is not None else (2 if quick else 8), max_batch=max_batch,
                   one_stream_rounds=1 if quick else ONE_STREAM_ROUNDS)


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


def _bench_variant(plan: BenchPlan, splan: ServicePlan, variant: str, jpegs: Sequence[bytes],
                   log: Callable[[str], None]) -> tuple[ServiceBench, dict[str, Any]]:
    """One variant's server and its runs, and the in-process ``gsdt track`` figure they are held to: one stream
    as gsdt track runs it (JPEG decode + step, the sessions' input-size policy), the same frames after the same
    warm-up, in rounds before, between and after the service's rounds (``bench_service``)."""
    from service.settings import Settings

    cfg = plan.config("light")
    # Sessions choose their input size (auto) as the service's do without GSDT_INPUT_SIZE, unless the plan
    # fixes it (then the service would run with GSDT_INPUT_SIZE set to it).
    auto_size = plan.light_input is None
    one_frames = frames_per_round(splan.frames_per_stream, splan.min_frames, 1, splan.one_stream_rounds)
    engine = make_engines(cfg, [variant], weights=plan.weights, device=plan.device,
                          calibration=plan.calibration)[variant]
    engine.auto_input_size = auto_size
    engine.warmup()
    tracks: list[TrackRun] = []

    def inprocess_round(engine: Engine = engine) -> float:
        tracks.append(track_fps(engine, jpegs, one_frames, warmup=splan.warmup))
        return tracks[-1].fps

    log(f"service ({variant}): streams {list(splan.streams)} over {list(splan.transports)}, in-process rounds "
        "between")
    server_batch = splan.max_batch or Settings(device=plan.device).max_batch  # unset: the service's default
    spec = {"config": cfg.to_dict(), "variant": variant, "weights": plan.weights, "threads": plan.threads,
            "auto_input_size": auto_size, "device": plan.device, "max_batch": splan.max_batch,
            "warmup_batches": sorted({1, min(server_batch, max(splan.streams))})}
    result = bench_service(spec, jpegs, splan.streams, splan.frames_per_stream, splan.transports,
                           splan.min_frames, warmup=splan.warmup, one_stream_rounds=splan.one_stream_rounds,
                           inprocess=inprocess_round)
    track = asdict(tracks[0]) | {"fps": float(np.median([t.fps for t in tracks])),
                                 "round_fps": [t.fps for t in tracks],
                                 "cpu_ms_per_frame": float(np.median([t.cpu_ms_per_frame for t in tracks]))}
    w, h = track["input_size"]
    log(f"in-process track ({variant}): {track['fps']:.2f} frames/s over {one_frames} frames after "
        f"{splan.warmup}, median of {len(tracks)} rounds (input {w}x{h})")
    return result, track


def run_service_bench(plan: BenchPlan, splan: ServicePlan, report: dict[str, Any],
                      log: Callable[[str], None] = _no_log) -> dict[str, Any]:
    """The service part for the baseline and the headline variant of ``plan`` (light configuration), added to
    ``report`` (``run_model_bench``'s) as ``report["service"]``, which is also returned. Each run's ratio to the
    in-process rounds around it is ``vs_inprocess_track``; the one-stream runs are also given against the
    model-only step of the same report (``one_stream_vs_inprocess``) and against the server's own step in the
    same run (``one_stream_vs_server_step``)."""
    plan.apply()
    jpegs = sample_jpegs()
    cfg = plan.config("light")
    service: dict[str, Any] = {"input": list(cfg.input_size), "streams": list(splan.streams),
                               "transports": list(splan.transports), "input_size_auto": plan.light_input is None,
                               "frames_per_stream": splan.frames_per_stream, "warmup_frames": splan.warmup,
                               "variants": {}, "inprocess_track": {}}
    variants = plan.variants
    for v in (variants[0], variants[-1]) if len(variants) > 1 else variants:
        result, track = _bench_variant(plan, splan, v, jpegs, log)
        service["inprocess_track"][v] = track
        service["variants"][v] = result.to_dict()
    light = report.get("configs", {}).get("light")
    if light is not None:
        inproc = {v: 1000.0 / (r["stage_ms"]["total"] + r["stage_ms"]["image_decode"])
                  for v, r in light["variants"].items()}
        service["inprocess_fps_with_decode"] = inproc
        for v, res in service["variants"].items():
            one = [r for r in res["runs"] if r["streams"] == 1]
            res["one_stream_vs_inprocess"] = {r["transport"]: r["throughput_fps"] / inproc[v]
                                              for r in one if inproc.get(v)}
    for res in service["variants"].values():
        # Against gsdt track's in-process figure (the yardstick): every run, one stream and in all,
        # each held to the in-process rounds measured around it (LoadResult.inprocess_fps).
        res["vs_inprocess_track"] = {f"{r['transport']}x{r['streams']}": r["throughput_fps"] / r["inprocess_fps"]
                                     for r in res["runs"] if r["inprocess_fps"] > 0}
        # The same ratio against the server's own step time in that run (not confounded by load drift).
        res["one_stream_vs_server_step"] = {
            r["transport"]: r["throughput_fps"] * r["server_step_ms"] / 1000.0
            for r in res["runs"] if r["streams"] == 1 and r["server_step_ms"] > 0}
    report["service"] = service
    return service
