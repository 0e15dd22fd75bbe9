"""Prometheus metrics of one app instance (its own registry: no process-global collectors).

Besides the service's own series the registry has the process (CPU seconds, resident memory, open and maximum file
descriptors, start time), the Python platform (``python_info``) and the garbage collector. Counters and histograms
carry no ``*_created`` series: a sample per series whose value is a start timestamp, which Prometheus' text format
stores as one more series each and dashboards do not read (``process_start_time_seconds`` says when counting began).
"""

from __future__ import annotations

from collections.abc import Callable
from enum import Enum

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    GCCollector,
    Histogram,
    Info,
    PlatformCollector,
    ProcessCollector,
    disable_created_metrics,
    generate_latest,
)
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from api_schemas import ErrorKind

LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Transport(str, Enum):
    """How a frame reached the service."""

    REST = "rest"
    WS = "ws"


class ServiceMetrics:
    """Frames, per-stage latency, batch sizes, queue depth, live sessions and tracks, errors by kind."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self, max_batch: int) -> None:
        # prometheus_client's switch is module-wide (read when a scrape collects): this process serves one app.
        disable_created_metrics()
        self.registry = CollectorRegistry(auto_describe=True)
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        GCCollector(registry=self.registry)
        self.frames = Counter(
            "gsdt_frames", "Frames tracked, by transport", ["transport"], registry=self.registry
        )
        self.replayed = Counter(
            "gsdt_frames_replayed", "Repeated frame indices answered from the cache", registry=self.registry
        )
        self.dropped = Counter(
            "gsdt_frames_dropped",
            "WebSocket frames dropped (oldest first) because a session queue was full",
            registry=self.registry,
        )
        self.stage_latency = Histogram(
            "gsdt_stage_latency_seconds",
            "Per-frame latency by stage: image_decode, queue (waiting for the worker), engine (the whole "
            "batched step) and its stages (letterbox, backbone, gnn_heads, decode, association, node_cache; "
            "size_probe on an auto-size stream's first frames), "
            "total (frame received to result ready)",
            ["stage"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        batch_buckets = sorted({b for b in (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64, 128) if b <= max_batch} | {max_batch})
        self.batch_size = Histogram(
            "gsdt_batch_size",
            "Frames per forward pass of the inference worker",
            buckets=batch_buckets,
            registry=self.registry,
        )
        self.batches = Counter("gsdt_batches", "Forward passes of the inference worker", registry=self.registry)
        self.errors = Counter("gsdt_errors", "Refused or failed requests, by kind", ["kind"], registry=self.registry)
        self.evictions = Counter(
            "gsdt_sessions_evicted", "Sessions evicted after being idle", registry=self.registry
        )
        self.sessions_created = Counter(
            "gsdt_sessions_created", "Sessions created", registry=self.registry
        )
        self.queue_depth = Gauge(
            "gsdt_queue_depth", "Frames waiting for the inference worker", registry=self.registry
        )
        self.ws_queue_depth = Gauge(
            "gsdt_ws_queue_depth", "Frames buffered in WebSocket session queues", registry=self.registry
        )
        self.live_sessions = Gauge("gsdt_live_sessions", "Live sessions", registry=self.registry)
        self.free_sessions = Gauge(
            "gsdt_sessions_free",
            "Sessions that can still be created here before POST /v1/sessions answers 429 (capacity; /readyz does "
            "not depend on it)",
            registry=self.registry,
        )
        self.store_up = Gauge(
            "gsdt_store_up",
            "1 while the session store (GSDT_REDIS_URL) answers, 0 while it does not (frames are then served from "
            "memory, snapshots skipped); -1 without a store",
            registry=self.registry,
        )
        self.store_errors = Counter(
            "gsdt_store_errors",
            "Session store operations that failed (Redis unreachable or timed out), by operation",
            ["op"],
            registry=self.registry,
        )
        self.store_loads = Counter(
            "gsdt_store_loads",
            "Sessions loaded from the store (held by another replica before, or by this one before a restart)",
            registry=self.registry,
        )
        self.store_snapshot_bytes = Gauge(
            "gsdt_store_snapshot_bytes",
            "Size of the last snapshot written to the store (serialised tracker state + session fields)",
            registry=self.registry,
        )
        self.live_tracks = Gauge(
            "gsdt_live_tracks", "Tracks held by the trackers of all live sessions", registry=self.registry
        )
        self.model = Info(
            "gsdt_model",
            "The model this replica runs: its weights' fingerprint (GET /v1/model), configuration and precision",
            registry=self.registry,
        )
        self.model_changes = Counter(
            "gsdt_sessions_model_changed",
            "Sessions whose tracks were reset because they came (from the store) from a replica of other weights",
            registry=self.registry,
        )
        for kind in ErrorKind:
            self.errors.labels(kind=kind.value)
        for op in ("ping", "write", "load", "version", "delete", "refresh"):
            self.store_errors.labels(op=op)
        for transport in (Transport.REST, Transport.WS):
            self.frames.labels(transport=transport.value)

    def bind(
        self,
        live_sessions: Callable[[], float],
        live_tracks: Callable[[], float],
        queue_depth: Callable[[], float],
        free_sessions: Callable[[], float] | None = None,
        store_up: Callable[[], float] | None = None,
        snapshot_bytes: Callable[[], float] | None = None,
    ) -> None:
        """Gauges read at scrape time from the objects that own the numbers."""
        self.live_sessions.set_function(live_sessions)
        self.live_tracks.set_function(live_tracks)
        self.queue_depth.set_function(queue_depth)
        if free_sessions is not None:
            self.free_sessions.set_function(free_sessions)
        self.store_up.set_function(store_up or (lambda: -1.0))
        if snapshot_bytes is not None:
            self.store_snapshot_bytes.set_function(snapshot_bytes)

    def set_model(self, fingerprint: str | None, config: str, precision: str) -> None:
        """``gsdt_model_info{fingerprint, config, precision} 1``: what to compare across replicas."""
        self.model.info({"fingerprint": fingerprint or "unknown", "config": config, "precision": precision})

    def error(self, kind: ErrorKind) -> None:
        self.errors.labels(kind=kind.value).inc()

    def observe_stage(self, stage: str, milliseconds: float) -> None:
        self.stage_latency.labels(stage=stage).observe(milliseconds / 1000.0)

    def render(self) -> bytes:
        return generate_latest(self.registry)
