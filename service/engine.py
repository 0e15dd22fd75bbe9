"""Loading the tracking engine and opening per-session tracker state from API options."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TYPE_CHECKING

from api_schemas import ErrorKind, SessionOptions
from service.counts import counter_specs
from service.errors import ApiError
from service.sessions import StateFactory, StateUpdater
from service.settings import Settings

if TYPE_CHECKING:
    import numpy as np

    from gsdt_core.letterbox import PreparedFrame
    from gsdt_core.pipeline import Engine, StreamOptions, StreamState



def load_engine(settings: Settings) -> Engine:
    """The engine the settings describe (``GSDT_WEIGHTS`` unset: the bundled default model), loaded as
    ``gsdt track`` and ``gsdt_core.load_engine`` load it."""
    from gsdt_core.python_api import load_engine as load
    from gsdt_core.sizes import AUTO_SIZE

    # no GSDT_INPUT_SIZE: each stream's own ("auto", gsdt_core.input_sizer) unless its session sets one;
    # warm-up: oneDNN builds its kernels for each batch size on first use (hundreds of ms): do it before /readyz
    return load(settings.weights, device=settings.device, precision=settings.precision,
                input_size=settings.input_size or AUTO_SIZE, calibration=settings.int8_calibration,
                warmup_batches=sorted({1, settings.max_batch}) if settings.warmup else (), warmup_frames=2)


def _stream_options(options: SessionOptions) -> StreamOptions:
    """A session's options as its stream takes them (``StreamOptions``; counters refused 422 where they do not
    hold)."""
    from gsdt_core.pipeline import StreamOptions

    # SessionOptions' fields are StreamOptions' (by name); counters become gsdt_core's specs
    fields = {name: getattr(options, name) for name in SessionOptions.model_fields if name != "counters"}
    return StreamOptions(**fields, counters=counter_specs(options.counters))


def _options_refused(options: SessionOptions, exc: ValueError) -> ApiError:
    return ApiError(
        422,
        ErrorKind.INVALID_REQUEST,
        f"the stream's options do not fit together: {exc}",
        expected="det_thresh <= high_thresh <= new_track_thresh, and prior_thresh 0 or null on a model without a "
        "person prior",
        received=", ".join(f"{k}={v}" for k, v in options.model_dump(exclude_defaults=True).items()
                           if k != "counters"),
    )


def state_factory(engine: Engine) -> StateFactory:
    """Opens a tracker stream for a session, refusing a model layer the network does not have; with
    ``previous`` (a stream another model made), one continuing it (``Engine.carry_on``: new tracks, ids going
    on)."""
    layers = int(engine.config.num_gnn_layers)

    def new_state(options: SessionOptions, previous: StreamState | None = None) -> StreamState:
        if options.layer is not None and options.layer > layers:
            raise ApiError(
                422,
                ErrorKind.INVALID_REQUEST,
                f"layer {options.layer} does not exist: the model has {layers} GNN layers",
                expected=f"0..{layers} or null (the last layer)",
                received=options.layer,
            )
        try:
            stream_options = _stream_options(options)
            return engine.new_stream(stream_options) if previous is None else engine.carry_on(previous, stream_options)
        except ValueError as exc:  # thresholds that do not fit together (SessionOptions checks the usual cases)
            raise _options_refused(options, exc) from exc

    return new_state


def state_updater(engine: Engine) -> StateUpdater:
    """Gives a session's stream new options between frames (``Engine.reconfigure``): 422 where they do not fit
    together, the stream then unchanged."""

    def update(options: SessionOptions, state: StreamState) -> None:
        try:
            engine.reconfigure(state, _stream_options(options))
        except ValueError as exc:
            raise _options_refused(options, exc) from exc

    return update


def state_loader(engine: Engine) -> Callable[[bytes], StreamState]:
    """Reads a stream state snapshot (``StreamState.to_bytes``) of the session store; its node features go to the
    engine's device on the next step."""
    from gsdt_core.pipeline import StreamState

    return StreamState.from_bytes


def decode_threads(settings: Settings) -> int:
    """The decode pool's size: ``GSDT_DECODE_THREADS``, else 1 where this process may run on 2 CPUs or fewer, else
    2. On 2 cores the network's two threads already fill them: with 16 streams, 1 decode thread gave 24.8 / 29.5
    / 28.7 / 25.8 frames/s in all against 25.2 / 24.4 / 22.3 / 24.7 with 2 (WebSocket / REST, alternating)."""
    if settings.decode_threads is not None:
        return settings.decode_threads
    return 1 if len(os.sched_getaffinity(0)) <= 2 else 2


def frame_preparer(engine: Engine, settings: Settings
                   ) -> Callable[[np.ndarray, tuple[int, int] | None], PreparedFrame] | None:
    """``engine.prepare`` where frames are to be resized on their decode thread (``GSDT_RESIZE_IN_DECODER``;
    unset: when the engine runs on a GPU), else None."""
    wanted = settings.resize_in_decoder
    if wanted is None:
        wanted = engine.device.type == "cuda"
    return engine.prepare if wanted else None
