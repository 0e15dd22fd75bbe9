"""Model-only benchmark: frames/s, per-stage milliseconds and the fraction of the machine's matmul peak.

Everything here runs in this process on real JPEG frames of the bundled TUD-Stadtmitte clip. The engines'
steps are interleaved in rounds (``bench_engines``) so that a burst of another process's load on a shared host
moves one round of every variant, not one variant.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from gsdt_core.bench.frames import decode_jpeg
from gsdt_core.flops import count_flops
from gsdt_core.pipeline import Engine, StreamOptions, StreamState

# Stage names of the report, in order, and the Engine timings that make them up.
STAGES: tuple[str, ...] = ("image_decode", "letterbox", "backbone", "graph_gnn", "heads_decode", "association",
                           "node_cache")


@dataclass
class ModelBench:
    """One engine variant on one configuration.

    Attributes:
        variant: e.g. ``"bf16"`` or ``"fp32-eager"``.
        input: [w, h] of the network input.
        frames: frames timed (after the warm-up), ``batch`` streams per step.
        model_fps: frames per second of the whole per-frame step (letterbox to node cache, JPEG decode excluded).
        ms_per_frame: 1000 / model_fps.
        stage_ms: milliseconds per frame of each stage in ``STAGES`` (a batched step's time divided by the
            batch), plus ``network`` (backbone + graph/GNN + heads) and ``total`` (the step): the median over the
            rounds (``bench_engines``) of each round's mean.
        gflop_per_frame: operator-counted FLOPs of one network forward at this input, with ``mean_tracks`` nodes.
        achieved_gflops: gflop_per_frame * model_fps (``extra``: the same for the network part alone).
        fraction_of_peak: achieved_gflops / the matmul peak of the same run (bf16; fp32 on a CPU without bf16,
            fp16 on a GPU).
        mean_tracks: tracks output per frame, on average (graph size and association work).
        round_fps: model_fps of each round, in order (their spread is the host's noise).
    """

    variant: str
    input: list[int]
    frames: int
    batch: int
    model_fps: float
    ms_per_frame: float
    stage_ms: dict[str, float]
    gflop_per_frame: float
    achieved_gflops: float
    fraction_of_peak: float
    mean_tracks: float
    warmup_s: float
    extra: dict[str, float] = field(default_factory=dict)
    round_fps: list[float] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Timed:
    """One engine's streams and its per-round sums while ``bench_engines`` runs."""

    engine: Engine
    states: list[StreamState]
    step: int = 0
    warmup_s: float = 0.0
    tracks: int = 0
    rounds: list[dict[str, float]] = field(default_factory=list)  # per round: stage -> ms summed, "frames"


def _split(frames: int, rounds: int) -> list[int]:
    """``frames`` split into ``rounds`` near-equal positive chunks (fewer rounds when frames < rounds)."""
    rounds = max(1, min(rounds, frames))
    return [frames // rounds + (1 if r < frames % rounds else 0) for r in range(rounds)]


def bench_engines(engines: dict[str, Engine], jpegs: Sequence[bytes], frames: int, peak_gflops: float,
                  labels: dict[str, str] | None = None, batch: int = 1, warmup_frames: int = 2,
                  options: StreamOptions | None = None, rounds: int = 5) -> dict[str, ModelBench]:
    """Time ``frames`` frames (per stream) of ``batch`` streams of every engine through ``engine.step_batch``,
    the engines interleaved: ``rounds`` rounds, in each of which every engine steps through its next share of
    the frames in turn (the order rotated from round to round).

    Why interleaved: on a shared host a burst of someone else's load lasts seconds; timed one after another,
    one variant took it all (two variants running the same int8 network differed by 1.5x in one run). Each
    figure is the median over the rounds of the round's mean per frame, so such a burst moves one round of
    every variant, not a whole variant. Each stream reads the clip from its own offset; the first
    ``warmup_frames`` steps of each engine are not timed (they build the fused inference copy and oneDNN's
    primitives). Turns on ``engine.stage_sync``. ``labels``: the reported variant name of each key (default the
    key). FLOPs are counted once per kind of engine (``engine.optimize``): the eager reference runs every head
    densely, the fast path three of the four at the peaks only.
    """
    options = options or StreamOptions(fps=25.0)
    labels = labels or {}
    flops: dict[bool, float] = {}
    n = len(jpegs)

    def frame(i: int) -> tuple[np.ndarray, float]:
        t = time.perf_counter()
        img = decode_jpeg(jpegs[i % n])
        return img, (time.perf_counter() - t) * 1e3

    runs: dict[str, _Timed] = {}
    for name, engine in engines.items():
        engine.stage_sync = True  # true per-stage times on a GPU (each stage waits for the device)
        run = _Timed(engine, [engine.new_stream(options) for _ in range(batch)])
        start = time.perf_counter()
        for _ in range(warmup_frames):
            engine.step_batch(run.states, [frame(run.step + b * 7)[0] for b in range(batch)])
            run.step += 1
        run.warmup_s = time.perf_counter() - start
        runs[name] = run

    names = list(runs)
    for r, chunk in enumerate(_split(frames, rounds)):
        for name in names[r % len(names):] + names[:r % len(names)]:
            run = runs[name]
            sums = {k: 0.0 for k in (*STAGES, "network", "total")}
            for _ in range(chunk):
                decoded = [frame(run.step + b * 7) for b in range(batch)]
                results = run.engine.step_batch(run.states, [d[0] for d in decoded])
                run.step += 1
                t = results[0].timings_ms
                sums["image_decode"] += sum(d[1] for d in decoded)
                sums["letterbox"] += t["letterbox"]
                sums["backbone"] += t["backbone"]
                sums["graph_gnn"] += t["graph_gnn"]
                sums["heads_decode"] += t["heads"] + t["decode"]
                sums["association"] += t["association"]
                sums["node_cache"] += t["node_cache"]
                sums["network"] += t["backbone"] + t["gnn_heads"]
                sums["total"] += t["total"]
                run.tracks += sum(len(res.tracks) for res in results)
            sums["frames"] = float(chunk * batch)
            run.rounds.append(sums)

    out: dict[str, ModelBench] = {}
    for name, run in runs.items():
        engine = run.engine
        per_round = [{k: v / rs["frames"] for k, v in rs.items() if k != "frames"} for rs in run.rounds]
        stage_ms = {k: median([pr[k] for pr in per_round]) for k in per_round[0]}
        mean_tracks = run.tracks / (frames * batch)
        if engine.optimize not in flops:
            # What this engine computes: the fast path runs three of the four heads at the top-K peaks only.
            flops[engine.optimize] = count_flops(engine.model, *engine.config.input_size,
                                                 num_tracklets=int(round(mean_tracks)),
                                                 sparse_heads_k=options.top_k if engine.optimize else None) / 1e9
        gflop = flops[engine.optimize]
        model_fps = 1000.0 / stage_ms["total"] if stage_ms["total"] > 0 else 0.0
        net_fps = 1000.0 / stage_ms["network"] if stage_ms["network"] > 0 else 0.0
        achieved = gflop * model_fps
        out[name] = ModelBench(
            variant=labels.get(name, name),
            input=list(engine.config.input_size),
            frames=frames,
            batch=batch,
            model_fps=model_fps,
            ms_per_frame=stage_ms["total"],
            stage_ms=stage_ms,
            gflop_per_frame=gflop,
            achieved_gflops=achieved,
            fraction_of_peak=achieved / peak_gflops if peak_gflops > 0 else 0.0,
            mean_tracks=mean_tracks,
            warmup_s=run.warmup_s,
            extra={
                "fps_per_stream": model_fps / batch,
                "network_fps": net_fps,
                "network_gflops": gflop * net_fps,
                "network_fraction_of_peak": gflop * net_fps / peak_gflops if peak_gflops > 0 else 0.0,
            },
            round_fps=[1000.0 / pr["total"] if pr["total"] > 0 else 0.0 for pr in per_round],
        )
    return out


def median(values: Sequence[float]) -> float:
    return float(statistics.median(values)) if values else 0.0
