"""The service part of the benchmark: a real uvicorn server in a subprocess on 127.0.0.1 and N concurrent
streams against it, a thin front-end on ``gsdt_core.bench`` (the engines, the frames, the in-process figure).

- ``server``: the server subprocess (``BenchServer``; ``python -m service.bench.server`` is its process);
- ``load``: the clients, one thread per stream, and one (transport, concurrency) run (``run_load``);
- ``part``: one server per variant, every run held to the in-process rounds around it (``bench_service``), and
  the service part of ``gsdt bench``'s report (``ServicePlan``, ``run_service_bench``);
- ``report``: that part's tables.
"""

from service.bench.load import ONE_STREAM_ROUNDS, LoadResult, frames_per_round, merge_rounds, parse_transport, run_load
from service.bench.part import DEFAULT_TRANSPORTS, ServiceBench, ServicePlan, bench_service, run_service_bench
from service.bench.report import format_service_report
from service.bench.server import READY_LINE, BenchServer

__all__ = [
    "DEFAULT_TRANSPORTS",
    "ONE_STREAM_ROUNDS",
    "READY_LINE",
    "BenchServer",
    "LoadResult",
    "ServiceBench",
    "ServicePlan",
    "bench_service",
    "format_service_report",
    "frames_per_round",
    "merge_rounds",
    "parse_transport",
    "run_load",
    "run_service_bench",
]
