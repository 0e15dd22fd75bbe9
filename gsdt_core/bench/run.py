"""The model-only part of ``gsdt bench``: what to measure (``BenchPlan``) and the run that measures it
(``run_model_bench``), giving the report's dict: the matmul peak before and after, the JPEG decoders, and per
configuration every variant beside the fp32 eager baseline. The command (``service.commands.bench``) parses its
flags into a plan and prints; the service part (``service.bench.run_service_bench``) adds its figures to the same
report."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from gsdt_core.bench.engines import fixed_load_options, make_engines, parse_variant, unavailable_variant
from gsdt_core.bench.frames import compare_decoders, decode_jpeg, sample_jpegs
from gsdt_core.bench.model import bench_engines
from gsdt_core.bench.peak import matmul_peak_gflops, matmul_peaks
from gsdt_core.config import ModelConfig, light_config, paper_config
from gsdt_core.flops import count_flops
from gsdt_core.pipeline import StreamOptions
from gsdt_core.precision import cpu_has_fast_bf16
from gsdt_core.procfs import peak_rss_mb

CONFIGS = ("paper", "light")
DEFAULT_VARIANTS = ("fp32-eager", "fp32", "bf16", "int8", "auto")
BASELINE = "fp32-eager"


def _no_log(_msg: str) -> None:
    pass


@dataclass(frozen=True)
class BenchPlan:
    """What one ``gsdt bench`` run measures, every option resolved and checked before anything is timed.

    Attributes:
        device: torch device of the engines (and of the service part's server).
        threads: torch threads (None: torch's own).
        batch: streams per model-only step, batched into one forward.
        quick: the short run (fewer frames and rounds, no one-stream service rounds).
        light_frames, paper_frames: timed frames per variant of each configuration.
        rounds: rounds the variants take turns in (``bench_engines``).
        variants: the engines compared, ``fp32-eager`` (the baseline) first, the headline one last.
        configs: ``paper`` and/or ``light``.
        light_input, paper_input: network input (width, height) instead of the configuration's own.
        weights: the light checkpoint (None: random init, heads turned to detect); the paper configuration is
            always random init (its speed does not depend on its weights).
        calibration: int8's artefact (None: ``W.int8.pt`` beside the weights).
        peak_seconds: time spent on each matmul peak measurement.
    """

    device: str = "cpu"
    threads: int | None = None
    batch: int = 1
    quick: bool = False
    light_frames: int = 30
    paper_frames: int = 8
    rounds: int = 10
    variants: tuple[str, ...] = DEFAULT_VARIANTS
    configs: tuple[str, ...] = CONFIGS
    light_input: tuple[int, int] | None = None
    paper_input: tuple[int, int] | None = None
    weights: str | None = None
    calibration: str | None = None
    peak_seconds: float = 2.0

    def __post_init__(self) -> None:
        if self.batch < 1:
            raise ValueError(f"--batch must be at least 1, got {self.batch}")
        for v in self.variants:
            if v != BASELINE:
                parse_variant(v)  # fail before any measurement, naming what is accepted
        if self.variants[:1] != (BASELINE,):
            object.__setattr__(self, "variants", (BASELINE, *(v for v in self.variants if v != BASELINE)))
        for c in self.configs:
            if c not in CONFIGS:
                raise ValueError(f"unknown config {c!r}; expected paper or light")

    @classmethod
    def create(cls, *, quick: bool = False, light_frames: int | None = None, paper_frames: int | None = None,
               rounds: int | None = None, **options: Any) -> BenchPlan:
        """A plan with the frame and round counts of a full run, or of a quick one (``quick``), unless given."""
        return cls(quick=quick, light_frames=light_frames or (4 if quick else 30),
                   paper_frames=paper_frames or (1 if quick else 8), rounds=rounds or (2 if quick else 10),
                   **options)

    def config(self, name: str) -> ModelConfig:
        """The ``paper`` or ``light`` configuration at the plan's input size."""
        cfg, size = (paper_config(), self.paper_input) if name == "paper" else (light_config(), self.light_input)
        return cfg.replace(input_width=size[0], input_height=size[1]) if size else cfg

    @property
    def headline(self) -> str:
        """The variant of the headline figures and of the service part's server: the last one."""
        return self.variants[-1]

    def apply(self) -> torch.device:
        """Set torch's threads and check the device before anything runs; the device."""
        if self.threads:
            torch.set_num_threads(self.threads)
        device = torch.device(self.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"--device {self.device}: torch {torch.__version__} sees no CUDA device")
        return device


@dataclass
class _Peak:
    """The peak the fractions are of: the GPU's fp16, the CPU's bf16 where oneDNN runs bf16, else (an AVX2-only
    CPU) fp32, the fastest float matmul that machine has."""

    dtype: torch.dtype
    name: str
    seconds: float
    device: str
    measured: list[float] = field(default_factory=list)
    by_kernel: list[dict[str, float]] = field(default_factory=list)  # each measurement per kernel (matmul_peaks)

    @classmethod
    def of(cls, device: torch.device, seconds: float) -> _Peak:
        if device.type == "cuda":
            return cls(torch.float16, "fp16", seconds, str(device))
        if cpu_has_fast_bf16():
            return cls(torch.bfloat16, "bf16", seconds, str(device))
        return cls(torch.float32, "fp32", seconds, str(device))

    def measure(self) -> float:
        self.by_kernel.append(matmul_peaks(self.dtype, seconds=self.seconds, device=self.device))
        self.measured.append(max(self.by_kernel[-1].values()))
        return self.measured[-1]


def _refraction(report: dict[str, Any], peak: float) -> None:
    """Every fraction of the report against ``peak`` (the higher of the two peak measurements)."""
    report["peak_gflops"] = peak
    for entry in report["configs"].values():
        for res in entry["variants"].values():
            res["fraction_of_peak"] = res["achieved_gflops"] / peak
            res["extra"]["network_fraction_of_peak"] = res["extra"]["network_gflops"] / peak
        entry["fraction_of_peak"] = entry["variants"][list(entry["variants"])[-1]]["fraction_of_peak"]


def _bench_config(plan: BenchPlan, name: str, jpegs: Sequence[bytes], peak: float,
                  log: Callable[[str], None]) -> dict[str, Any]:
    """One configuration's entry: every variant this machine can run, interleaved, the others with the reason."""
    cfg = plan.config(name)
    frames, weights = (plan.paper_frames, None) if name == "paper" else (plan.light_frames, plan.weights)
    reasons = {v: r for v in plan.variants
               if (r := unavailable_variant(v, name, weights, plan.device, plan.calibration)) is not None}
    usable = [v for v in plan.variants if v not in reasons]
    log(f"{name} {cfg.input_width}x{cfg.input_height}: {frames} frames x {len(usable)} variants"
        + "".join(f"; {v} skipped: {r}" for v, r in reasons.items()))
    engines = make_engines(cfg, usable, weights=weights, device=plan.device, calibration=plan.calibration)
    entry: dict[str, Any] = {"input": list(cfg.input_size), "weights": weights or "random init",
                             "variants": {}, "skipped_variants": list(reasons), "skipped_reasons": reasons}
    labels = {v: v if not v.startswith("auto") else v.replace("auto", f"auto({e.precision_mode})", 1)
              for v, e in engines.items()}
    # Random init: every variant gets the same load, the 15 best peaks of each frame as detections.
    results = bench_engines(engines, jpegs, frames, peak, labels, batch=plan.batch,
                            options=None if weights else fixed_load_options(),
                            rounds=plan.rounds)
    for v, res in results.items():
        entry["variants"][v] = res.to_dict()
        log(f"  {labels[v]}: {res.model_fps:.2f} frames/s, {res.ms_per_frame:.1f} ms/frame "
            f"(rounds {min(res.round_fps):.2f}-{max(res.round_fps):.2f} frames/s)")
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
        baseline=entry["variants"][BASELINE],
        gflop_no_tracklets=count_flops(engines[fast].model, *cfg.input_size,
                                       sparse_heads_k=StreamOptions().top_k) / 1e9,
    )
    if name == "light":
        state = engines[fast].new_stream()
        for data in jpegs[:5]:
            engines[fast].step(state, decode_jpeg(data))
        entry["state_bytes_per_session"] = len(state.to_bytes())
    return entry


def run_model_bench(plan: BenchPlan, log: Callable[[str], None] = _no_log) -> dict[str, Any]:
    """The model-only figures of ``plan`` as the report's dict (``gsdt bench --json`` without ``service``).

    The peak is measured before and after the models run, and every fraction is of the higher of the two: a
    burst of another process's load lowers one measurement (both are in ``peak_gflops_start_end``)."""
    device = plan.apply()
    jpegs = sample_jpegs()
    peak = _Peak.of(device, plan.peak_seconds)
    log(f"measuring the {peak.name} matmul peak on {device} ({torch.get_num_threads()} threads)")
    peak.measure()
    # the fp32 figure: the peak just measured where that is fp32 (an AVX2-only CPU), else a shorter measurement
    peak_fp32 = peak.measured[0] if peak.dtype == torch.float32 else matmul_peak_gflops(
        torch.float32, seconds=max(0.5, plan.peak_seconds / 2), device=str(device))
    report: dict[str, Any] = {
        "device": str(device),
        "batch": plan.batch,
        "peak_dtype": peak.name,
        "peak_gflops": peak.measured[0],
        "peak_fp32_gflops": peak_fp32,
        "threads": torch.get_num_threads(),
        "cpu_fast_bf16": cpu_has_fast_bf16(),
        "torch": torch.__version__,
        "configs": {},
    }
    log("comparing JPEG decoders")
    report["image_decoders"] = compare_decoders(jpegs, rounds=2 if plan.quick else 5)
    for name in plan.configs:
        report["configs"][name] = _bench_config(plan, name, jpegs, peak.measured[0], log)
    report["model_peak_rss_mb"] = peak_rss_mb()
    peak.measure()
    report["peak_gflops_start_end"] = list(peak.measured)
    report["peak_gflops_by_kernel"] = list(peak.by_kernel)  # torch.mm and oneDNN's packed product, start and end
    if peak.measured[1] > peak.measured[0]:
        _refraction(report, peak.measured[1])
    return report
