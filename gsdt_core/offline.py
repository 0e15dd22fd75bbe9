"""Offline tracking of a whole source (video, image folder, MOT sequence) with the per-stream step."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from gsdt_core.io.mot import MotResultWriter
from gsdt_core.io.sources import FrameSource
from gsdt_core.pipeline import Engine, FrameResult, StreamOptions


def id_colour(track_id: int) -> tuple[int, int, int]:
    """A stable, well-spread BGR colour for a track id (golden-ratio hue steps)."""
    hue = int((track_id * 0.618033988749895 % 1.0) * 179)
    hsv = np.array([[[hue, 220, 255]]], dtype=np.uint8)
    b, g, r = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


def draw_tracks(image: np.ndarray, result: FrameResult) -> np.ndarray:
    """A copy of ``image`` (BGR) with each track's box and id drawn in its colour."""
    out = image.copy()
    for t in result.tracks:
        x1, y1, x2, y2 = (int(round(v)) for v in t.box)
        colour = id_colour(t.track_id)
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2)
        cv2.putText(out, str(t.track_id), (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 2)
    cv2.putText(out, f"frame {result.frame_index}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
    return out


@dataclass(frozen=True)
class TrackingSummary:
    frames: int
    rows: int
    seconds: float
    unique_ids: int

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def track_source(engine: Engine, source: FrameSource, output: Path, options: StreamOptions,
                 save_video: Path | None = None, progress: bool = True,
                 on_result: Callable[[FrameResult], None] | None = None) -> TrackingSummary:
    """Track every frame of ``source`` in order, writing MOT rows ``frame,id,left,top,width,height,score,-1,-1,-1``.

    Frame numbers in the file are the source's own (from 1).
    """
    state = engine.new_stream(options)
    writer_video: cv2.VideoWriter | None = None
    ids: set[int] = set()
    frames = 0
    start = time.perf_counter()
    bar = tqdm(total=source.num_frames, desc=source.name, unit="frame", file=sys.stderr, disable=not progress,
               dynamic_ncols=True)
    try:
        with MotResultWriter(output) as writer:
            for frame_index, image in source:
                result = engine.step(state, image)
                frames += 1
                boxes = np.array([t.box for t in result.tracks], dtype=np.float64).reshape(-1, 4)
                ltwh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)
                writer.write_frame(frame_index, np.array([t.track_id for t in result.tracks], dtype=np.int64),
                                   ltwh, np.array([t.score for t in result.tracks]))
                ids.update(t.track_id for t in result.tracks)
                if save_video is not None:
                    if writer_video is None:
                        h, w = image.shape[:2]
                        save_video.parent.mkdir(parents=True, exist_ok=True)
                        writer_video = cv2.VideoWriter(str(save_video), cv2.VideoWriter.fourcc(*"mp4v"),
                                                       options.fps, (w, h))
                        if not writer_video.isOpened():
                            raise ValueError(f"cannot write video {save_video} (mp4v codec)")
                    writer_video.write(draw_tracks(image, result))
                if on_result is not None:
                    on_result(result)
                bar.update(1)
                elapsed = time.perf_counter() - start
                bar.set_postfix(fps=f"{frames / elapsed:.1f}", tracks=len(result.tracks))
            rows = writer.rows_written
    finally:
        bar.close()
        if writer_video is not None:
            writer_video.release()
    return TrackingSummary(frames=frames, rows=rows, seconds=time.perf_counter() - start, unique_ids=len(ids))
