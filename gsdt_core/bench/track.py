"""One stream in this process as ``gsdt track`` runs it: the in-process figure the service is held to."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

from gsdt_core.bench.frames import decode_jpeg
from gsdt_core.pipeline import Engine, StreamOptions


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


