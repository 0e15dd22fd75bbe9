"""The benchmark's core: what ``gsdt bench`` measures in this process, a module per concern.

- ``frames``: the bundled clip's JPEG bytes, their decoding, the decoders compared;
- ``peak``: the machine's matmul peak, the yardstick of the fractions;
- ``engines``: the variants of one network that are compared (and why one cannot run here);
- ``model``: the model-only figures, the variants interleaved in rounds;
- ``track``: one stream as ``gsdt track`` runs it, the in-process figure the service is held to;
- ``run``: what one run measures (``BenchPlan``) and the model-only part of its report (``run_model_bench``);
- ``report``: that part's tables.

The front-ends are thin: the command (``service.commands.bench``) parses its flags into a plan and prints the
report; the service part (``service.bench``) starts a server, plays its clients and adds its figures to the same
report.
A process's memory and CPU time (``current_rss_mb``, ``proc_cpu_s``, ...) are read by ``gsdt_core.procfs``,
re-exported here.
"""

from gsdt_core.bench.engines import (
    detecting_model,
    fixed_load_options,
    make_engines,
    parse_variant,
    unavailable_variant,
)
from gsdt_core.bench.frames import SAMPLE_FRAMES, compare_decoders, decode_jpeg, sample_jpegs
from gsdt_core.bench.model import STAGES, ModelBench, bench_engines, median
from gsdt_core.bench.peak import matmul_peak_gflops, matmul_peaks
from gsdt_core.bench.report import format_model_report
from gsdt_core.bench.run import BenchPlan, run_model_bench
from gsdt_core.bench.track import TrackRun, track_fps
from gsdt_core.procfs import current_rss_mb, peak_rss_mb, proc_cpu_s, proc_status_mib

__all__ = [
    "SAMPLE_FRAMES",
    "STAGES",
    "BenchPlan",
    "ModelBench",
    "TrackRun",
    "bench_engines",
    "compare_decoders",
    "current_rss_mb",
    "decode_jpeg",
    "detecting_model",
    "fixed_load_options",
    "format_model_report",
    "make_engines",
    "matmul_peak_gflops",
    "matmul_peaks",
    "median",
    "parse_variant",
    "peak_rss_mb",
    "proc_cpu_s",
    "proc_status_mib",
    "run_model_bench",
    "sample_jpegs",
    "track_fps",
    "unavailable_variant",
]
