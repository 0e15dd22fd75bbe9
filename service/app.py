"""The FastAPI application factory."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

from fastapi import FastAPI
from starlette.types import ASGIApp

from service.cors import ServiceCorsMiddleware
from service.decoding import ImageLimits
from service.deps import Runtime
from service.engine import decode_threads, frame_preparer, load_engine, state_factory, state_loader, state_updater
from service.errors import install_error_handlers
from service.memory import keep_freed_memory
from service.metrics import ServiceMetrics
from service.openapi import service_openapi
from service.processing import FrameProcessor
from service.request_id import RequestIdMiddleware
from service.routers import docs, frames, health, metrics, sessions, stream, viewer
from service.routers import model as model_routes
from service.sessions import SessionManager
from service.settings import Settings
from service.startup import log_startup, model_info
from service.store import RedisStore
from service.telemetry import telemetry_config
from service.threads import run_in_passing_thread
from service.worker import InferenceWorker

if TYPE_CHECKING:
    from gsdt_core.pipeline import Engine

log = logging.getLogger(__name__)

API_DESCRIPTION = """Online multi-object tracking (GSDT): open a session, send its frames in order over REST
or a WebSocket, get tracked boxes with stable identities back, one result per frame."""


async def _sweep(sessions_: SessionManager, interval_s: float) -> None:
    while True:
        await asyncio.sleep(interval_s)
        evicted = sessions_.evict_idle()
        if evicted:
            log.info("evicted %d idle sessions", len(evicted))


async def _watch_store(sessions_: SessionManager, store: RedisStore, interval_s: float) -> None:
    """Pings the store every ``interval_s``: when it comes back, the snapshots skipped meanwhile are written; while
    it is up, the snapshots of sessions busy here (a WebSocket attached, no frame lately) keep their TTL."""
    while True:
        await asyncio.sleep(interval_s)
        was_up = store.up
        if not await store.ping():
            continue
        if not was_up:
            written = await sessions_.resync()
            log.info("session store back: %d snapshots written again", written)
        await store.refresh_ttl(sessions_.busy_ids())


class ServiceApp(FastAPI):
    """FastAPI with the request id and CORS outside Starlette's error middleware (which FastAPI puts outside
    every ``add_middleware``): so the 500 of an unexpected exception carries ``X-Request-ID`` and the CORS
    headers like every other response, and the server's log line of that exception has its request id."""

    cors_origins: tuple[str, ...] = ()  # GSDT_CORS_ORIGINS; empty: no CORS middleware

    def build_middleware_stack(self) -> ASGIApp:
        app = super().build_middleware_stack()  # ServerErrorMiddleware -> ... -> ExceptionMiddleware -> routes
        if self.cors_origins:
            app = ServiceCorsMiddleware(app, self.cors_origins)
        return RequestIdMiddleware(app)


def create_app(
    settings: Settings | None = None,
    engine: Engine | Callable[[Settings], Engine] | None = None,
) -> FastAPI:
    """Build the service. The lifespan loads the model once (``engine`` overrides ``settings.weights``:
    an already built engine or a loader) and starts the inference worker."""
    settings = settings or Settings()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        keep_freed_memory()  # before the model's first allocations: see service.memory
        if settings.torch_threads is not None:
            import torch

            torch.set_num_threads(settings.torch_threads)
        if engine is None:
            model = await run_in_passing_thread(load_engine, settings)
        elif callable(engine) and not hasattr(engine, "step_batch"):
            model = await run_in_passing_thread(engine, settings)
        else:
            model = engine  # type: ignore[assignment]  # duck-typed: whatever has step_batch serves as the engine
        service_metrics = ServiceMetrics(settings.max_batch)
        store: RedisStore | None = None
        if settings.redis_url is not None:
            store = RedisStore(settings.redis_url, settings.session_ttl_s, settings.redis_timeout_s,
                               settings.redis_prefix)
            store.on_error = lambda op: service_metrics.store_errors.labels(op=op).inc()
            if not await store.ping():  # not fatal: serving from memory, the watcher retries
                log.warning("session store %s unreachable at start-up (%s): serving from memory until it answers",
                            store.safe_url, store.last_error)
        session_manager = SessionManager(
            settings.max_sessions,
            settings.session_ttl_s,
            state_factory(model),
            on_evict=lambda _s: service_metrics.evictions.inc(),
            max_per_tenant=settings.session_quota,
            store=store,
            load_state=state_loader(model),
            on_load=lambda _s: service_metrics.store_loads.inc(),
            update_state=state_updater(model),
        )

        def on_batch(size: int, batch_ms: float) -> None:
            service_metrics.batches.inc()
            service_metrics.batch_size.observe(size)

        worker = InferenceWorker(
            model,
            settings.max_batch,
            settings.max_batch_wait_ms / 1000.0,
            live_streams=session_manager.active_count,
            on_batch=on_batch,
        )
        decode_pool = ThreadPoolExecutor(decode_threads(settings), thread_name_prefix="gsdt-decode")
        loaded = model_info(model)  # what this replica runs, for its whole life: /v1/model, metrics, the processor
        processor = FrameProcessor(
            session_manager,
            worker,
            service_metrics,
            decode_pool,
            ImageLimits(
                max_bytes=settings.max_image_bytes,
                max_pixels=settings.max_image_pixels,
                min_side=settings.min_image_side,
            ),
            prepare=frame_preparer(model, settings),
            model=loaded.fingerprint,  # None where a stand-in engine does not say
        )
        service_metrics.bind(
            live_sessions=session_manager.live_count,
            live_tracks=session_manager.live_tracks,
            queue_depth=worker.queue_depth,
            free_sessions=session_manager.free_count,
            store_up=None if store is None else (lambda: 1.0 if store.up else 0.0),
            snapshot_bytes=lambda: float(session_manager.last_snapshot_bytes),
        )
        service_metrics.set_model(loaded.fingerprint, loaded.config or "unknown", loaded.precision)
        worker.start()
        sweeper = asyncio.create_task(_sweep(session_manager, settings.sweep_interval_s), name="gsdt-sweeper")
        watcher = None
        if store is not None:
            watcher = asyncio.create_task(_watch_store(session_manager, store, settings.redis_retry_s),
                                          name="gsdt-store-watcher")
        app.state.metrics = service_metrics
        app.state.runtime = Runtime(
            settings=settings,
            engine=model,
            sessions=session_manager,
            processor=processor,
            metrics=service_metrics,
            model=loaded,
        )
        import torch

        log_startup(log, settings, model, torch.get_num_threads())
        try:
            yield
        finally:
            app.state.runtime = None
            for task in (sweeper, watcher):
                if task is not None:
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await task
            await asyncio.to_thread(worker.stop)
            decode_pool.shutdown(wait=False, cancel_futures=True)
            session_manager.clear()
            if store is not None:
                await store.close()

    app = ServiceApp(
        title="GSDT tracking service",
        version="1",
        description=API_DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        telemetry=telemetry_config(),  # FastAPI's OpenTelemetry only where a provider is set up: service.telemetry
    )
    app.openapi = lambda: service_openapi(app)  # type: ignore[method-assign]
    app.state.settings = settings
    app.state.runtime = None
    app.state.metrics = None
    install_error_handlers(app)
    app.cors_origins = settings.cors_origins
    for module in (health, model_routes, sessions, frames, stream, metrics, docs, viewer):
        app.include_router(module.router)
    return app
