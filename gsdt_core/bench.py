"""Model-only benchmark: frames/s, per-stage milliseconds and the fraction of the machine's matmul peak.

Everything here runs in this process on real JPEG frames of the bundled TUD-Stadtmitte clip. A network is either
randomly initialised (its heads turned so that it reports person-sized boxes, as the service tests do: random
heads give a flat heatmap) or loaded from a checkpoint; the speed of the network does not depend on its weights,
but the number of detections does (it sets the size of the graph and the work of association), so every result
says how many tracks a frame had on average.
"""

from __future__ import annotations

import resource
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import cast

import cv2
import numpy as np
import torch

from gsdt_core.config import ModelConfig
from gsdt_core.flops import count_flops
from gsdt_core.models.factory import build_model
from gsdt_core.models.gsdt import GSDT
from gsdt_core.models.heads import HeadSet, conv_bias
from gsdt_core.pipeline import Engine, StreamOptions, StreamState
from gsdt_core.precision import PRECISION_MODES, parse_precision_mode
from gsdt_core.quantization import calibration_for

SAMPLE_FRAMES = Path(__file__).resolve().parent / "samples" / "TUD-Stadtmitte-141-179" / "img1"

# Stage names of the report, in order, and the Engine timings that make them up.
STAGES: tuple[str, ...] = ("image_decode", "letterbox", "backbone", "graph_gnn", "heads_decode", "association",
                           "node_cache")


def sample_jpegs(folder: Path = SAMPLE_FRAMES, limit: int | None = None) -> list[bytes]:
    """The JPEG bytes of a folder's frames, in name order (default: the bundled 39-frame TUD clip)."""
    files = sorted(folder.glob("*.jpg"))
    if not files:
        raise FileNotFoundError(f"no JPEG frames in {folder}")
    return [p.read_bytes() for p in files[:limit]]


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes -> BGR uint8 ``[H, W, 3]`` (OpenCV, as the service decodes)."""
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("not a decodable image")
    return image


def _decoders() -> dict[str, Callable[[bytes], np.ndarray]]:
    """JPEG -> BGR uint8 decoders that are importable here: OpenCV always; simplejpeg and PyTurboJPEG if present."""
    out: dict[str, Callable[[bytes], np.ndarray]] = {"cv2.imdecode": decode_jpeg}
    try:
        import simplejpeg

        out["simplejpeg"] = lambda data: simplejpeg.decode_jpeg(data, colorspace="BGR")
    except ImportError:
        pass
    try:
        from turbojpeg import TurboJPEG

        tj = TurboJPEG()
        out["PyTurboJPEG"] = lambda data: tj.decode(data)  # BGR by default
    except (ImportError, RuntimeError, OSError):  # the wrapper needs the system libturbojpeg
        pass
    return out


def compare_decoders(jpegs: Sequence[bytes], rounds: int = 3) -> dict[str, dict[str, float]]:
    """Milliseconds per frame (best of ``rounds`` passes over ``jpegs``, this thread only) of each available
    decoder, and the largest pixel difference from OpenCV's output."""
    reference = [decode_jpeg(d) for d in jpegs]
    out: dict[str, dict[str, float]] = {}
    for name, fn in _decoders().items():
        best = float("inf")
        for _ in range(rounds):
            start = time.perf_counter()
            for d in jpegs:
                fn(d)
            best = min(best, (time.perf_counter() - start) / len(jpegs) * 1e3)
        diff = max(int(np.abs(fn(d).astype(np.int16) - r.astype(np.int16)).max())
                   for d, r in zip(jpegs, reference, strict=True))
        out[name] = {"ms_per_frame": best, "max_abs_diff_vs_cv2": float(diff)}
    return out


def matmul_peak_gflops(dtype: torch.dtype = torch.bfloat16, size: int = 2048, seconds: float = 1.0,
                       device: str = "cpu") -> float:
    """Sustained GFLOP/s of ``size x size`` matrix products in ``dtype`` on all of torch's threads.

    The best of several timed rounds (each about ``seconds / 4``) after a warm-up, so that a short disturbance by
    another process lowers no figure; ``2 * size**3`` FLOPs per product.
    """
    dev = torch.device(device)
    a = torch.randn(size, size, device=dev).to(dtype)
    b = torch.randn(size, size, device=dev).to(dtype)
    out = torch.empty(size, size, device=dev, dtype=dtype)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    with torch.inference_mode():
        for _ in range(3):
            torch.mm(a, b, out=out)
        sync()
        start = time.perf_counter()
        torch.mm(a, b, out=out)
        sync()
        one = max(time.perf_counter() - start, 1e-6)
        reps = max(1, int(seconds / 4 / one))
        best = float("inf")
        deadline = time.perf_counter() + seconds
        while True:
            start = time.perf_counter()
            for _ in range(reps):
                torch.mm(a, b, out=out)
            sync()
            best = min(best, (time.perf_counter() - start) / reps)
            if time.perf_counter() > deadline:
                break
    return 2.0 * size ** 3 / best / 1e9


def detecting_model(config: ModelConfig, seed: int = 0, target_detections: int = 15,
                    det_thresh: float = 0.4, image: np.ndarray | None = None,
                    min_detections: int | None = None) -> GSDT:
    """A random-init network whose heads report about ``target_detections`` person-sized boxes per frame.

    Random heads give a flat heatmap and zero-sized boxes; here the size head gets a constant person-like box
    (24 x 56 input pixels) and the heatmap of every head set is scaled and shifted so that, on ``image``
    (default: the first bundled frame), between ``min_detections`` (default ``target_detections / 2``) and
    ``2 * target_detections`` local maxima score above ``det_thresh``, with the threshold in the widest gap
    between peak scores -- a realistic
    graph size and association load for a pedestrian scene.
    """
    from gsdt_core.decode import heatmap_nms
    from gsdt_core.letterbox import letterbox_image

    torch.manual_seed(seed)
    model = build_model(config).eval()
    if image is None:
        image = decode_jpeg(sample_jpegs(limit=1)[0])
    chw, _ = letterbox_image(image, config.input_width, config.input_height)
    logit_thresh = float(np.log(det_thresh / (1.0 - det_thresh)))
    with torch.inference_mode():
        out = model(torch.from_numpy(chw)[None], None)  # every layer's heads, no tracklets
        for layer, module in enumerate(model.heads):
            head = cast(HeadSet, module)
            wh_last, hm_last = cast(torch.nn.Conv2d, head.wh[2]), cast(torch.nn.Conv2d, head.hm[2])
            wh_last.weight.mul_(0.1)
            conv_bias(wh_last).copy_(torch.tensor([6.0, 14.0]))
            logits = out.layers[layer]["hm"]  # [1, 1, h, w]; scaling hm's last conv scales these exactly
            scale = 4.0 / float(logits.std().clamp(min=1e-6))
            peaks = heatmap_nms(logits * scale - (logits * scale).min() + 1.0).flatten()  # > 0 at local maxima
            order = peaks.argsort(descending=True)[: 2 * target_detections + 1]
            top = (logits * scale).flatten()[order]  # peak logits, best first
            if top.numel() > 2:
                # Cut in the widest gap between ranks target/2 and 2*target: no score sits near the threshold,
                # so that small numeric differences (bf16) cannot move a detection across it.
                lo = max(1, target_detections // 2 if min_detections is None else min_detections)
                gaps = top[lo - 1:-1] - top[lo:]
                g = int(gaps.argmax())
                cut = float((top[lo - 1 + g] + top[lo + g]) / 2)
            else:
                cut = float(top[-1]) - 1.0
            hm_last.weight.mul_(scale)
            conv_bias(hm_last).mul_(scale).add_(logit_thresh - cut)
    return model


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


def fixed_load_options(detections: int = 15, fps: float = 25.0) -> StreamOptions:
    """Stream options that make every frame give exactly ``detections`` detections: the best peaks, whatever
    their scores (``top_k = detections``, a threshold of ~0).

    For random-init networks only: their heatmaps are nearly flat (the paper configuration's best peaks differ
    by 1e-5, all on the map's border), so bf16 rounding ties them and any score threshold would give one
    variant dozens of tracks and another none -- unequal work. A fixed count gives every variant the same
    graph and association load.
    """
    return StreamOptions(fps=fps, det_thresh=1e-6, top_k=detections)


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


@dataclass
class TrackRun:
    """One stream run as ``gsdt track`` runs it (``track_fps``).

    Attributes:
        fps: timed frames per second, JPEG decode and ``Engine.step`` of each.
        frames: timed frames; warmup: untimed frames before them.
        input_size: the stream's network input after them (what ``auto`` chose).
        cpu_ms_per_frame: CPU time of this process (all its threads, ``time.process_time``) per timed frame: the
            work a frame costs, which a busy shared host stretches in wall time but much less in CPU time.
    """

    fps: float
    frames: int
    warmup: int
    input_size: list[int]
    cpu_ms_per_frame: float = 0.0


def track_fps(engine: Engine, jpegs: Sequence[bytes], frames: int, warmup: int = 0, offset: int = 0,
              fps: float = 25.0) -> TrackRun:
    """Frames/s of one stream in this process, as ``gsdt track`` runs it: each JPEG decoded, then
    ``Engine.step``, the stream's own input size (the engine's policy: ``auto`` where the engine was loaded with
    ``auto_input_size``). ``jpegs`` from ``offset`` on, cycled; ``warmup`` frames first, not timed (the frames a
    stream chooses its input size in), then ``frames`` timed: the in-process figure a service stream sending the
    same frames after the same warm-up is compared with (``service.bench``)."""
    if frames < 1 or not jpegs:
        raise ValueError(f"need frames >= 1 and some JPEGs, got {frames} and {len(jpegs)}")
    state = engine.new_stream(StreamOptions(fps=fps))
    for i in range(warmup):
        engine.step(state, decode_jpeg(jpegs[(offset + i) % len(jpegs)]))
    start, cpu = time.perf_counter(), time.process_time()
    for i in range(warmup, warmup + frames):
        engine.step(state, decode_jpeg(jpegs[(offset + i) % len(jpegs)]))
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    return TrackRun(frames / elapsed, frames, warmup, list(engine.input_size_of(state)), cpu * 1e3 / frames)


def make_engines(config: ModelConfig, variants: Sequence[str], weights: str | Path | None = None,
                 device: str = "cpu", seed: int = 0, calibration: str | Path | None = None) -> dict[str, Engine]:
    """Engines sharing one network: ``"fp32-eager"`` (the unoptimised reference), or a precision mode of
    ``gsdt_core.precision.PRECISION_MODES`` (fused copies: ``fp32``, ``bf16``, ``bf16-mixed`` = bf16 encoder with
    graph, GNN and heads in fp32, ``auto`` = as the service runs (int8 with the weights' artefact, else bf16-mixed
    where bf16 is fast, else fp32), ``int8`` = the
    light backbone quantized with the weights' calibration ``calibration``, default ``W.int8.pt`` beside
    ``weights``), optionally with ``"+compile"`` (the backbone through ``torch.compile``); see ``parse_variant``.

    Raises:
        ValueError: ``int8`` without weights (a random network has no calibration).
        CalibrationError: ``int8`` and the calibration artefact is missing or made for other weights.
    """
    if weights is not None:
        base = Engine.load(weights, device=device, input_size=config.input_size)
        model = base.model
        description = base.weights_description
    else:
        model = detecting_model(config, seed)
        description = f"random initialisation of '{config.name}' (seed {seed}), heads turned to detect"
    engines: dict[str, Engine] = {}
    for v in variants:
        if v == "fp32-eager":
            engines[v] = Engine(model, device, "fp32", description, optimize=False)
        else:
            precision, mixed, compile = parse_variant(v)
            if precision == "int8" and weights is None:
                raise ValueError("the int8 variant needs trained weights and their calibration artefact; "
                                 "a randomly initialised network has none")
            # auto: int8 where the weights' artefact is there, as the service runs it
            calib = calibration_for(precision, Path(weights), calibration) if weights is not None else None
            engines[v] = Engine(model, device, precision, description, optimize=True, compile=compile, mixed=mixed,
                                calibration=calib)
    return engines


def parse_variant(variant: str) -> tuple[str, bool, bool]:
    """A fast-path benchmark variant ``MODE[+compile]`` -> Engine's ``(precision, mixed, compile)``.

    Raises ValueError naming what is accepted (``fp32-eager``, the reference, is not a fast-path variant).
    """
    mode, *suffixes = variant.split("+")
    if mode not in PRECISION_MODES or not set(suffixes) <= {"compile"}:
        raise ValueError(f"unknown variant {variant!r}: expected fp32-eager or MODE[+compile], MODE one of "
                         f"{', '.join(PRECISION_MODES)}")
    precision, mixed = parse_precision_mode(mode)
    return precision, mixed, "compile" in suffixes


def peak_rss_mb() -> float:
    """This process's peak resident memory so far (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb(pid: int | str = "self") -> float:
    """Resident memory now (MiB) of a process (Linux ``/proc``); 0 where unavailable."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def median(values: Sequence[float]) -> float:
    return float(statistics.median(values)) if values else 0.0
