"""``gsdt bench``: model-only speed per stage against the machine's matmul peak (bf16; fp32 on a CPU without
bf16), and end-to-end service throughput / latency / memory with 1, 4 and 16 streams over REST and WebSocket;
every figure beside the fp32 eager baseline measured in the same run."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any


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
    p.add_argument("--paper-frames", type=int, default=None,
                   help="timed frames of the paper config (default 8, one a round: the median of 8)")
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
                   help="service transports (default rest,rest-w2,ws,ws-w2: REST and WebSocket with each frame "
                   "waiting for its result, and with 2 frames sent ahead, as gsdt stream sends a file; rest-wN / "
                   "ws-wN for N); with --soak the streams take them in turn (default rest)")
    p.add_argument("--max-batch", type=int, default=None,
                   help="the server's GSDT_MAX_BATCH (default: the service's, 2 on a CPU and 8 on a GPU)")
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
    """``gsdt bench``: the flags as plans (every option checked before anything is measured), the model-only
    part (``gsdt_core.bench.run_model_bench``), the service part (``service.bench.run_service_bench``), then
    one JSON object or the tables."""
    if args.soak:
        return run_soak(args)
    from gsdt_core.bench import BenchPlan, run_model_bench

    plan = BenchPlan.create(
        quick=args.quick, light_frames=args.frames, paper_frames=args.paper_frames, rounds=args.rounds,
        device=args.device, threads=args.threads, batch=args.batch,
        variants=tuple(v.strip() for v in args.variants.split(",") if v.strip()),
        configs=tuple(c.strip() for c in args.configs.split(",") if c.strip()),
        light_input=args.light_input, paper_input=args.paper_input, weights=_light_weights(args.weights),
        calibration=args.calibration, peak_seconds=args.peak_seconds)
    service_plan = None
    if not args.skip_service:
        from service.bench import ServicePlan

        service_plan = ServicePlan.create(
            quick=args.quick, streams=args.streams, frames_per_stream=args.service_frames,
            warmup=args.service_warmup, max_batch=args.max_batch,
            transports=[t.strip() for t in args.transports.split(",") if t.strip()] if args.transports else None)

    def log(msg: str) -> None:
        print(f"gsdt bench: {msg}", file=sys.stderr, flush=True)

    started = time.perf_counter()
    report = run_model_bench(plan, log)
    if service_plan is not None:
        from service.bench import run_service_bench

        run_service_bench(plan, service_plan, report, log)
    report["wall_s"] = time.perf_counter() - started
    if args.json:
        print(json.dumps(report, indent=None, sort_keys=False))
    else:
        print(format_report(report))
    return 0


def format_report(report: dict[str, Any]) -> str:
    """The tables ``gsdt bench`` prints: the model-only part's, the service part's, the wall time."""
    from gsdt_core.bench import format_model_report
    from service.bench import format_service_report

    lines = format_model_report(report)
    if report.get("service"):
        lines += format_service_report(report["service"])
    lines.append(f"\nwall time {report['wall_s']:.0f} s")
    return "\n".join(lines)
