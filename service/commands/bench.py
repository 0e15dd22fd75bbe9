"""``gsdt bench``: model-only speed per stage against the machine's matmul peak (bf16; fp32 on a CPU without
bf16), and end-to-end service throughput / latency / memory with 1, 4 and 16 streams over REST and WebSocket;
every figure beside the fp32 eager baseline measured in the same run."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, cast


def _size(text: str) -> tuple[int, int]:
    parts = text.lower().replace(",", "x").split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 768x576, got {text!r}")
    w, h = int(parts[0]), int(parts[1])
    if w % 32 or h % 32 or w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"input size must be positive multiples of 32, got {w}x{h}")
    return w, h


def _ints(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from exc
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bench",
        help="benchmark the model (per stage, vs the bf16 matmul peak; fp32 on a CPU without bf16, fp16 on a "
        "GPU) and the service (1/4/16 streams)",
        description="Model-only frames/s and per-stage ms for the paper configuration (DLA-34 + DCN, 3 GraphConv, "
        "1088x608) and the light default, the achieved GFLOP/s as a fraction of a bf16 matmul peak (fp32 on a CPU "
        "without bf16, fp16 on a GPU) measured in the same run, then end-to-end service throughput and "
        "p50/p95/p99 latency (a uvicorn server on 127.0.0.1 in a subprocess, light model) with 1, 4 and 16 "
        "streams over REST and WebSocket, and the server's resident memory. Every figure has the fp32 eager "
        "baseline beside it.",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    p.add_argument("--quick", action="store_true",
                   help="fewer frames (light 4, paper 1, service 4 per stream, streams 1,4) for a fast check")
    p.add_argument("--frames", type=int, default=None, help="timed frames of the light config (default 30)")
    p.add_argument("--rounds", type=int, default=None,
                   help="rounds the variants take turns in (default 10; each variant's frames split among them, "
                        "figures the median round)")
    p.add_argument("--paper-frames", type=int, default=None, help="timed frames of the paper config (default 2)")
    p.add_argument("--configs", default="paper,light", help="comma-separated: paper, light (default both)")
    p.add_argument("--variants", default="fp32-eager,fp32,bf16,int8,auto",
                   help="engines to compare; fp32-eager is the unoptimised reference, the precision modes (fp32, "
                   "bf16, bf16-mixed: bf16 encoder, graph, GNN and heads in fp32, auto: as the service runs, int8 "
                   "where the weights have their calibration artefact, else bf16-mixed where bf16 is fast, else "
                   "fp32) the fast path, +compile adds torch.compile of the backbone, "
                   "e.g. bf16+compile, int8: the light backbone quantized (light config with weights only; "
                   "its calibration artefact W.int8.pt beside the weights, or --calibration); a variant "
                   "this machine cannot run (bf16 on an AVX2-only CPU) is skipped with its reason; the last one "
                   "is the headline figure and the one the service part runs (default fp32-eager,fp32,bf16,int8,auto)")
    p.add_argument("--calibration", default=None, metavar="W.int8.pt",
                   help="int8's calibration artefact (default: W.int8.pt beside the light weights)")
    p.add_argument("--light-input", type=_size, default=None, metavar="WxH", help="light input (default: its own)")
    p.add_argument("--paper-input", type=_size, default=None, metavar="WxH", help="paper input (default 1088x608)")
    p.add_argument("--weights", default=None,
                   help="light checkpoint (default: the bundled model if present, else random init)")
    p.add_argument("--batch", type=int, default=1,
                   help="streams per model-only step, batched into one forward (default 1); frames/s are given "
                   "in all and per stream")
    p.add_argument("--device", default="cpu",
                   help="torch device of the engines and the server, e.g. cuda or cuda:0 (default cpu); on a GPU "
                   "the peak is the fp16 matmul peak")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--peak-seconds", type=float, default=2.0, help="time spent measuring the matmul peak")
    p.add_argument("--skip-service", action="store_true", help="model-only figures")
    p.add_argument("--streams", type=_ints, default=None,
                   help="service concurrency levels (default 1,4,16); with --soak one number (default 64)")
    p.add_argument("--transports", default=None,
                   help="service transports (default rest,ws,ws-w2: REST and WebSocket with each frame waiting "
                   "for its result, and a WebSocket stream with 2 frames sent ahead, as gsdt stream sends a "
                   "file; ws-wN for N); with --soak the streams take them in turn "
                   "(default rest)")
    p.add_argument("--max-batch", type=int, default=None,
                   help="the server's GSDT_MAX_BATCH (default: the service's, 1 on a CPU and 8 on a GPU)")
    p.add_argument("--service-frames", type=int, default=None,
                   help="timed frames per stream (default 4; one stream: at least 36, in 3 rounds the transports "
                   "take turns in)")
    p.add_argument("--service-warmup", type=int, default=None,
                   help="untimed frames each service stream sends first, in which it chooses its input size "
                   "(default 8, --quick 2); the in-process gsdt track figure the one-stream runs are compared "
                   "with skips as many")
    soak = p.add_argument_group(
        "soak", "gsdt bench --soak --url URL: N concurrent streams of real frames against a running server (one "
        "gsdt serve or a proxy) for a duration, a line every --interval (frames/s, p50/p99, errors by kind, the "
        "server's RSS) and a summary with the RSS slope over the second half; only loopback unless --allow-remote")
    soak.add_argument("--soak", action="store_true", help="run the soak instead of the benchmark")
    soak.add_argument("--url", default="http://127.0.0.1:8000", help="the server (default http://127.0.0.1:8000)")
    soak.add_argument("--duration", type=float, default=600.0, help="seconds of load (default 600)")
    soak.add_argument("--interval", type=float, default=30.0, help="seconds between report lines (default 30)")
    soak.add_argument("--api-key", default=None, help="the key to send (a key without a session quota, or one "
                      "whose GSDT_MAX_SESSIONS_PER_KEY covers --streams)")
    soak.add_argument("--pid", type=int, default=None,
                      help="read the RSS from /proc/PID of a local server instead of its /metrics")
    soak.add_argument("--fps", type=float, default=None,
                      help="frames/s per stream (default: each frame as soon as the previous one is answered)")
    soak.add_argument("--frames-dir", action="append", type=Path, default=None, metavar="DIR",
                      help="a folder of .jpg frames, one sequence (repeatable; default: the bundled TUD clip and "
                      "the test sequences, looped)")
    soak.add_argument("--request-timeout", type=float, default=120.0, help="seconds per request (default 120)")
    soak.add_argument("--allow-remote", action="store_true",
                      help="allow a --url host other than 127.0.0.1/::1/localhost (off: such traffic is refused)")
    p.set_defaults(run=run)


def run_soak(args: argparse.Namespace) -> int:
    """``gsdt bench --soak``: the front-end of :class:`service.soak.Soak`."""
    from service.soak import Soak, SoakError, SoakTransport, format_soak_report

    if args.streams is not None and len(args.streams) != 1:
        raise ValueError(f"--soak takes one --streams number, got {','.join(map(str, args.streams))}")
    names = [t.strip().lower() for t in (args.transports or "rest").split(",") if t.strip()]
    try:
        transports = [SoakTransport(t) for t in names]
    except ValueError:
        raise ValueError(f"--transports: expected rest and/or ws, got {args.transports!r}") from None
    soak = Soak(
        args.url,
        streams=args.streams[0] if args.streams else 64,
        duration_s=args.duration,
        interval_s=args.interval,
        transports=transports,
        frame_dirs=args.frames_dir,
        api_key=args.api_key,
        pid=args.pid,
        fps_per_stream=args.fps,
        request_timeout_s=args.request_timeout,
        allow_remote=args.allow_remote,
    )
    try:
        report = soak.run(lambda line: print(line, flush=True))
    except SoakError as exc:
        print(f"gsdt bench --soak: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(format_soak_report(report), flush=True)
    return 0 if report.frames > 0 else 1


def _light_weights(arg: str | None) -> str | None:
    if arg is not None:
        return arg
    from gsdt_core.weights import DEFAULT_WEIGHTS

    return str(DEFAULT_WEIGHTS) if DEFAULT_WEIGHTS.is_file() else None


def run(args: argparse.Namespace) -> int:
    if args.soak:
        return run_soak(args)
    import numpy as np
    import torch

    from gsdt_core.bench import (
        TrackRun,
        bench_engines,
        compare_decoders,
        decode_jpeg,
        fixed_load_options,
        make_engines,
        matmul_peak_gflops,
        parse_variant,
        peak_rss_mb,
        sample_jpegs,
        track_fps,
    )
    from gsdt_core.config import light_config, paper_config
    from gsdt_core.flops import count_flops
    from gsdt_core.pipeline import Engine, StreamOptions
    from gsdt_core.precision import cpu_has_fast_bf16

    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {args.device}: torch {torch.__version__} sees no CUDA device")
    if args.batch < 1:
        raise ValueError(f"--batch must be at least 1, got {args.batch}")
    # The peak the fractions are of: the GPU's fp16, the CPU's bf16 where oneDNN runs bf16, else (an AVX2-only
    # CPU) fp32, the fastest float matmul that machine has.
    if device.type == "cuda":
        peak_dtype, peak_name = torch.float16, "fp16"
    elif cpu_has_fast_bf16():
        peak_dtype, peak_name = torch.bfloat16, "bf16"
    else:
        peak_dtype, peak_name = torch.float32, "fp32"
    quick = args.quick
    light_frames = args.frames or (4 if quick else 30)
    rounds = args.rounds or (2 if quick else 10)
    paper_frames = args.paper_frames or (1 if quick else 2)
    streams = args.streams or ([1, 4] if quick else [1, 4, 16])
    service_frames = args.service_frames or 4
    min_service_frames = 0 if quick else 36  # one stream: ONE_STREAM_ROUNDS (3) rounds of 12 per transport
    service_warmup = args.service_warmup if args.service_warmup is not None else (2 if quick else 8)
    if service_frames < 1 or service_warmup < 0:
        raise ValueError(f"--service-frames must be at least 1 and --service-warmup at least 0, got "
                         f"{service_frames} and {service_warmup}")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for v in variants:
        if v != "fp32-eager":
            parse_variant(v)  # fail before any measurement
    if "fp32-eager" not in variants:
        variants.insert(0, "fp32-eager")
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    for c in configs:
        if c not in ("paper", "light"):
            raise ValueError(f"unknown config {c!r}; expected paper or light")
    transports = [t.strip() for t in (args.transports or "rest,ws,ws-w2").split(",") if t.strip()]
    from service.bench import parse_transport

    for t in transports:
        parse_transport(t)  # fail before any measurement

    def log(msg: str) -> None:
        print(f"gsdt bench: {msg}", file=sys.stderr, flush=True)

    started = time.perf_counter()
    jpegs = sample_jpegs()
    log(f"measuring the {peak_name} matmul peak on {device} ({torch.get_num_threads()} threads)")
    peak = matmul_peak_gflops(peak_dtype, seconds=args.peak_seconds, device=str(device))
    peak_fp32 = matmul_peak_gflops(torch.float32, seconds=max(0.5, args.peak_seconds / 2), device=str(device))
    report: dict[str, Any] = {
        "device": str(device),
        "batch": args.batch,
        "peak_dtype": peak_name,
        "peak_gflops": peak,
        "peak_fp32_gflops": peak_fp32,
        "threads": torch.get_num_threads(),
        "cpu_fast_bf16": cpu_has_fast_bf16(),
        "torch": torch.__version__,
        "configs": {},
    }
    light_weights = _light_weights(args.weights)
    log("comparing JPEG decoders")
    report["image_decoders"] = compare_decoders(jpegs, rounds=2 if quick else 5)
    for name in configs:
        if name == "paper":
            cfg = paper_config()
            if args.paper_input:
                cfg = cfg.replace(input_width=args.paper_input[0], input_height=args.paper_input[1])
            frames, weights = paper_frames, None
        else:
            cfg = light_config()
            if args.light_input:
                cfg = cfg.replace(input_width=args.light_input[0], input_height=args.light_input[1])
            frames, weights = light_frames, light_weights
        # What this machine and configuration cannot run is reported as skipped, with the reason.
        reasons = {v: r for v in variants
                   if (r := unavailable_variant(v, name, weights, device, args.calibration)) is not None}
        usable = [v for v in variants if v not in reasons]
        skipped = list(reasons)
        log(f"{name} {cfg.input_width}x{cfg.input_height}: {frames} frames x {len(usable)} variants"
            + "".join(f"; {v} skipped: {r}" for v, r in reasons.items()))
        engines = make_engines(cfg, usable, weights=weights, device=str(device), calibration=args.calibration)
        entry: dict[str, Any] = {"input": list(cfg.input_size), "weights": weights or "random init",
                                 "variants": {}, "skipped_variants": skipped, "skipped_reasons": reasons}
        labels = {v: v if not v.startswith("auto") else v.replace("auto", f"auto({e.precision_mode})", 1)
                  for v, e in engines.items()}
        # Random init: every variant gets the same load, the 15 best peaks of each frame as detections.
        results = bench_engines(engines, jpegs, frames, peak, labels, batch=args.batch,
                                options=None if weights else fixed_load_options(), rounds=rounds)
        for v, res in results.items():
            entry["variants"][v] = res.to_dict()
            spread = f"{min(res.round_fps):.2f}-{max(res.round_fps):.2f}"
            log(f"  {labels[v]}: {res.model_fps:.2f} frames/s, {res.ms_per_frame:.1f} ms/frame "
                f"(rounds {spread} frames/s)")
        fast = usable[-1]
        best = entry["variants"][fast]
        entry.update(
            model_fps=best["model_fps"],
            ms_per_frame=best["ms_per_frame"],
            gflop_per_frame=best["gflop_per_frame"],
            achieved_gflops=best["achieved_gflops"],
            fraction_of_peak=best["fraction_of_peak"],
            stage_ms=best["stage_ms"],
            variant=best["variant"],
            baseline=entry["variants"]["fp32-eager"],
            gflop_no_tracklets=count_flops(engines[fast].model, *cfg.input_size,
                                           sparse_heads_k=StreamOptions().top_k) / 1e9,
        )
        if name == "light":
            state = engines[fast].new_stream()
            for data in jpegs[:5]:
                engines[fast].step(state, decode_jpeg(data))
            entry["state_bytes_per_session"] = len(state.to_bytes())
        report["configs"][name] = entry
        del engines
    report["model_peak_rss_mb"] = peak_rss_mb()
    # The peak again after the model runs: another process's burst lowers one measurement; the fractions use
    # the higher of the two (both are in the report).
    peak_end = matmul_peak_gflops(peak_dtype, seconds=args.peak_seconds, device=str(device))
    report["peak_gflops_start_end"] = [peak, peak_end]
    if peak_end > peak:
        report["peak_gflops"] = peak_end
        for entry in report["configs"].values():
            for res in entry["variants"].values():
                res["fraction_of_peak"] = res["achieved_gflops"] / peak_end
                res["extra"]["network_fraction_of_peak"] = res["extra"]["network_gflops"] / peak_end
            entry["fraction_of_peak"] = entry["variants"][list(entry["variants"])[-1]]["fraction_of_peak"]

    if not args.skip_service:
        from service.bench import ONE_STREAM_ROUNDS, bench_service, frames_per_round
        from service.settings import Settings

        cfg = light_config()
        if args.light_input:
            cfg = cfg.replace(input_width=args.light_input[0], input_height=args.light_input[1])
        # Sessions choose their input size (auto) as the service's do without GSDT_INPUT_SIZE, unless
        # --light-input fixes it (then the service would run with GSDT_INPUT_SIZE set to it).
        auto_size = not args.light_input
        service: dict[str, Any] = {"input": list(cfg.input_size), "streams": streams, "transports": transports,
                                   "input_size_auto": auto_size,
                                   "frames_per_stream": service_frames, "warmup_frames": service_warmup,
                                   "variants": {}, "inprocess_track": {}}
        stream_rounds = 1 if quick else ONE_STREAM_ROUNDS  # the one-stream runs': a stream each, the median round
        one_frames = frames_per_round(service_frames, min_service_frames, 1, stream_rounds)
        for v in (variants[0], variants[-1]) if len(variants) > 1 else variants:
            # The in-process figure the service is held to: one stream as gsdt track runs it (JPEG decode +
            # step, the sessions' input-size policy), the same frames after the same warm-up, just before this
            # variant's server.
            # The in-process figure the service is held to: one stream as gsdt track runs it (JPEG decode +
            # step, the sessions' input-size policy), the same frames after the same warm-up, in rounds before,
            # between and after the service's rounds (bench_service), each run held to the rounds around it.
            track_engine = make_engines(cfg, [v], weights=light_weights, device=str(device),
                                        calibration=args.calibration)[v]
            track_engine.auto_input_size = auto_size
            track_engine.warmup()
            tracks: list[TrackRun] = []

            def inprocess_round(engine: Engine = track_engine, runs: list[TrackRun] = tracks) -> float:
                runs.append(track_fps(engine, jpegs, one_frames, warmup=service_warmup))
                return runs[-1].fps

            log(f"service ({v}): streams {streams} over {transports}, in-process rounds between")
            server_batch = args.max_batch or Settings(device=str(device)).max_batch  # unset: the service's default
            spec = {"config": cfg.to_dict(), "variant": v, "weights": light_weights, "threads": args.threads,
                    "auto_input_size": auto_size,
                    "device": str(device),
                    "max_batch": args.max_batch,
                    "warmup_batches": sorted({1, min(server_batch, max(streams))})}
            service_res = bench_service(spec, jpegs, streams, service_frames, transports, min_service_frames,
                                        warmup=service_warmup, one_stream_rounds=stream_rounds,
                                        inprocess=inprocess_round)
            del track_engine
            track = vars(tracks[0]) | {"fps": float(np.median([t.fps for t in tracks])),
                                       "round_fps": [t.fps for t in tracks],
                                       "cpu_ms_per_frame": float(np.median([t.cpu_ms_per_frame for t in tracks]))}
            service["inprocess_track"][v] = track
            w, h = track["input_size"]
            log(f"in-process track ({v}): {track['fps']:.2f} frames/s over {one_frames} frames after "
                f"{service_warmup}, median of {len(tracks)} rounds (input {w}x{h})")
            service["variants"][v] = service_res.to_dict()
        light = report["configs"].get("light")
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
        for res in service["variants"].values():
            # The same ratio against the server's own step time in that run (not confounded by load drift).
            res["one_stream_vs_server_step"] = {
                r["transport"]: r["throughput_fps"] * r["server_step_ms"] / 1000.0
                for r in res["runs"] if r["streams"] == 1 and r["server_step_ms"] > 0}
        report["service"] = service
    report["wall_s"] = time.perf_counter() - started

    if args.json:
        print(json.dumps(report, indent=None, sort_keys=False))
    else:
        print(format_report(report))
    return 0


def _fmt(v: float, digits: int = 1) -> str:
    return f"{v:.{digits}f}"


def format_report(report: dict[str, Any]) -> str:
    """The tables ``gsdt bench`` prints (fp32 eager baseline column first)."""
    lines = [
        f"{report.get('peak_dtype', 'bf16')} matmul peak (2048x2048, {report.get('device', 'cpu')}, "
        f"{report['threads']} threads): {report['peak_gflops']:.0f} GFLOP/s "
        f"(best of the measurements before/after the model runs: "
        f"{', '.join(f'{x:.0f}' for x in report.get('peak_gflops_start_end', [report['peak_gflops']]))}); "
        f"fp32: {report['peak_fp32_gflops']:.0f} GFLOP/s; fast bf16 CPU: {report['cpu_fast_bf16']}; "
        f"torch {report['torch']}",
    ]
    decoders = report.get("image_decoders")
    if decoders:
        lines.append("JPEG decode of the 640x480 TUD frames, one thread: " + ", ".join(
            f"{n} {d['ms_per_frame']:.2f} ms (max |diff| vs cv2 {d['max_abs_diff_vs_cv2']:.0f})"
            for n, d in decoders.items()))
    for name, entry in report["configs"].items():
        vs = entry["variants"]
        names = list(vs)
        w, h = entry["input"]
        lines.append("")
        lines.append(f"model only: {name} {w}x{h} ({entry['weights']}), {vs[names[0]]['frames']} timed frames, "
                     f"{vs[names[-1]]['mean_tracks']:.1f} tracks/frame")
        header = f"  {'':28s}" + "".join(f"{vs[n]['variant']:>16s}" for n in names) + f"{'speed-up':>10s}"
        lines.append(header)

        def row(label: str, values: list[float], digits: int = 1, ratio: bool = True, inverse: bool = False) -> None:
            cells = "".join(f"{_fmt(v, digits):>16s}" for v in values)
            extra = ""
            if ratio and len(values) > 1 and values[0] > 0 and values[-1] > 0:
                extra = f"{(values[0] / values[-1] if inverse else values[-1] / values[0]):>9.2f}x"
            lines.append(f"  {label:28s}{cells}{extra}")

        row("frames/s" + (f" (in all, {report['batch']} streams)" if report.get("batch", 1) > 1 else ""),
            [vs[n]["model_fps"] for n in names], 2)
        if report.get("batch", 1) > 1:
            row("  frames/s per stream", [vs[n]["extra"]["fps_per_stream"] for n in names], 2)
        row("ms/frame", [vs[n]["ms_per_frame"] for n in names], 1, inverse=True)
        for stage in ("image_decode", "letterbox", "backbone", "graph_gnn", "heads_decode", "association",
                      "node_cache", "network"):
            row(f"  {stage} ms", [vs[n]["stage_ms"][stage] for n in names], 1, inverse=True)
        row("GFLOP/frame computed", [vs[n]["gflop_per_frame"] for n in names], 1, ratio=False)
        row("GFLOP/s achieved", [vs[n]["achieved_gflops"] for n in names], 0)
        row(f"fraction of {report.get('peak_dtype', 'bf16')} peak", [vs[n]["fraction_of_peak"] for n in names], 3)
        row("  network alone", [vs[n]["extra"]["network_fraction_of_peak"] for n in names], 3)
        if "state_bytes_per_session" in entry:
            lines.append(f"  serialised session state: {entry['state_bytes_per_session']} bytes")
    if "model_peak_rss_mb" in report:
        lines.append(f"\nbenchmark process peak RSS (model-only part): {report['model_peak_rss_mb']:.0f} MiB")
    service = report.get("service")
    if service:
        w, h = service["input"]
        lines.append("")
        lines.append(f"service end to end: light {w}x{h}, uvicorn on 127.0.0.1 (subprocess), JPEG frames, "
                     f"rest/ws: each stream waits for its result before the next frame, ws-wN: N frames ahead; "
                     f"timed after "
                     f"{service.get('warmup_frames', 0)} untimed frames")
        names = list(service["variants"])
        lines.append(f"  {'transport streams':20s}" + "".join(
            f"{'|':>2s} {n:>10s}: {'fps':>6s} {'p50':>7s} {'p95':>7s} {'p99':>7s} {'min/max fps':>12s} "
            f"{'RSS MiB':>8s} {'/sess':>6s}" for n in names))
        runs = {n: {(r["transport"], r["streams"]): r for r in service["variants"][n]["runs"]} for n in names}
        for key in runs[names[0]]:
            cells = ""
            for n in names:
                r = runs[n].get(key)
                if r is None:
                    continue
                cells += (f"{'|':>2s} {'':>10s}  {r['throughput_fps']:6.2f} {r['p50_ms']:7.0f} {r['p95_ms']:7.0f} "
                          f"{r['p99_ms']:7.0f} {r['per_stream_fps_min']:5.2f}/{r['per_stream_fps_max']:<6.2f} "
                          f"{r['rss_peak_mb']:8.0f} {r['rss_per_session_mb']:6.1f}")
                if r["errors"]:
                    cells += f" ({r['errors']} errors)"
            lines.append(f"  {key[0]:>9s} {key[1]:>10d}" + cells)
        lines.append(
            "  server-side step (engine + JPEG decode, from the responses) and the rest of the round trip, ms; CPU "
            "ms per frame of the server and of the clients (this process):"
        )
        for key in runs[names[0]]:
            cells = "".join(f"   {n}: step {runs[n][key]['server_step_ms']:7.1f} + overhead "
                            f"{runs[n][key]['overhead_ms']:7.1f}, CPU {runs[n][key].get('server_cpu_ms', 0.0):6.1f}"
                            f" / {runs[n][key].get('client_cpu_ms', 0.0):5.1f}" for n in names if key in runs[n])
            lines.append(f"  {key[0]:>9s} {key[1]:>10d}" + cells)
        for n in names:
            res = service["variants"][n]
            ratio = ", ".join(f"{t}: {v:.2f}" for t, v in res.get("one_stream_vs_inprocess", {}).items())
            ratio2 = ", ".join(f"{t}: {v:.2f}" for t, v in res.get("one_stream_vs_server_step", {}).items())
            lines.append(f"  {n}: idle server RSS {res['rss_idle_mb']:.0f} MiB, peak (VmHWM) {res['rss_hwm_mb']:.0f} "
                         f"MiB, start-up + warm-up {res['startup_s']:.1f} s; one stream frames/s over the "
                         f"model-only in-process step: {ratio or 'n/a'}; over the server's own step in the same "
                         f"run: {ratio2 or 'n/a'}")
            track = service.get("inprocess_track", {}).get(n)
            if track:
                ratio3 = ", ".join(f"{k}: {v:.2f}" for k, v in res.get("vs_inprocess_track", {}).items())
                rounds = ", ".join(f"{x:.1f}" for x in track.get("round_fps", []))
                lines.append(f"  {n}: in-process, as gsdt track runs a stream (decode + step, the service's input "
                             f"size policy): "
                             f"{track['fps']:.2f} frames/s over {track['frames']} frames after {track['warmup']} "
                             f"(input {track['input_size'][0]}x{track['input_size'][1]}; rounds between the "
                             f"service's: {rounds}; CPU {track.get('cpu_ms_per_frame', 0.0):.1f} ms per frame); "
                             f"service frames/s in all over the rounds around each run: "
                             f"{ratio3 or 'n/a'}")
    lines.append(f"\nwall time {report['wall_s']:.0f} s")
    return "\n".join(lines)


def unavailable_variant(variant: str, config_name: str, weights: str | None, device: Any,
                        calibration: str | None) -> str | None:
    """Why ``variant`` cannot be measured here, or None: int8 needs the light configuration with trained weights
    and their calibration artefact (``calibration``, or ``W.int8.pt`` beside the weights) on a CPU; bf16 on a CPU
    needs oneDNN's bf16 convolutions (not on an AVX2-only CPU): the refusal of ``resolve_precision``."""
    import torch

    from gsdt_core.bench import parse_variant
    from gsdt_core.precision import resolve_precision
    from gsdt_core.quantization import calibration_for

    if variant == "fp32-eager":
        return None
    precision = parse_variant(variant)[0]
    if precision == "int8":
        if config_name != "light" or weights is None or getattr(device, "type", str(device)) != "cpu":
            return "light weights with a calibration artefact on a CPU only"
        path = Path(cast(str | Path, calibration_for("int8", Path(weights), calibration)))
        return None if path.is_file() else f"no calibration artefact at {path} (gsdt quantize makes it)"
    try:
        resolve_precision(precision, torch.device(device))
    except ValueError as exc:  # e.g. bf16 on an AVX2-only CPU
        return str(exc)
    return None
