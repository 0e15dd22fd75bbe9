"""Counting lines through the bundled model's steps on a moving camera (``camera_motion`` with ``counters``): on a
view panning over the bundled clip (``make_camera_view``) the lines keep their place in the street, counted as
the model's own tracks cross them there, and each result says where they now stand in the image; a fixed camera
counts as without camera motion; a snapshot mid-stream carries the lines' place."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

import gsdt_core
from gsdt_core.counting import CounterKind, CounterSpec, StreamCounters
from gsdt_core.pipeline import Engine, FrameResult, StreamOptions, StreamState
from gsdt_core.training.subsequence import CameraPath, camera_offsets, make_camera_view

SAMPLE = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"
FRAMES = 39
# the pan's windows (512x384) over the 640x480 frames: their top-left corners, frame by frame
OFFSETS = camera_offsets(CameraPath.PAN, FRAMES, (640 - 512, 480 - 384))
STREET_XS = [float(x) for x in range(120, 560, 40)]  # vertical lines on the street, in the 640x480 frames' pixels


def drawn(xs: list[float]) -> list[CounterSpec]:
    """The street's vertical lines as drawn on the view's first frame (its pixels)."""
    x0, y0 = OFFSETS[0]
    return [CounterSpec(f"x{int(x)}", CounterKind.LINE, ((x - x0, -y0), (x - x0, 480.0 - y0))) for x in xs]


@pytest.fixture(scope="module")
def engine() -> Engine:
    return gsdt_core.load_engine()


@pytest.fixture(scope="module")
def views(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("views")
    return {p: make_camera_view(SAMPLE, 1, FRAMES, root, p) for p in ("still", "pan")}


def _frames(seq: Path) -> list[np.ndarray]:
    return [cv2.imread(str(f)) for f in sorted((seq / "img1").glob("*.jpg"))]


def _tracked(result: FrameResult, dx: float = 0.0, dy: float = 0.0) -> list[tuple[int, tuple[float, ...]]]:
    return [(t.track_id, (t.box[0] + dx, t.box[1] + dy, t.box[2] + dx, t.box[3] + dy))
            for t in result.tracks if t.state == "tracked"]


def _totals(counters: StreamCounters) -> dict[str, tuple[int, int]]:
    return {t.name: (t.entered, t.exited) for t in counters.totals()}


def _miscount(a: dict[str, tuple[int, int]], b: dict[str, tuple[int, int]]) -> int:
    return sum(abs(a[k][0] - b[k][0]) + abs(a[k][1] - b[k][1]) for k in a)


def test_lines_keep_their_place_in_the_street_on_a_panning_camera(engine: Engine, views: dict[str, Path]) -> None:
    """The same reported boxes, counted three ways: by the stream (lines following the street), on the street
    itself (the boxes moved back by the pan's known offsets) and in the image's pixels (lines fixed in the
    image, which the pan sweeps over people standing and walking). Measured when this was written: the stream
    3 counts off the street's over the 11 lines, the image's pixels 55 off; the reported lines at most 2.5 px from
    where the pan put them."""
    lines = drawn(STREET_XS)
    frames = list(gsdt_core.track(views["pan"], engine=engine, fps=25, camera_motion=True, counters=lines))
    assert len(frames) == FRAMES
    street, image = StreamCounters(lines), StreamCounters(lines)
    x0, y0 = OFFSETS[0]
    worst = 0.0
    for f, (x, y) in zip(frames, OFFSETS, strict=True):
        live = [t.track_id for t in f.tracks]
        street.update(_tracked(f.result, x - x0, y - y0), live)
        image.update(_tracked(f.result), live)
        for spec, totals in zip(lines, f.result.counts, strict=True):
            if totals.points is not None:  # where the pan put the line: its street place minus the window's
                truth = np.asarray(spec.points) - [x - x0, y - y0]
                worst = max(worst, float(np.abs(np.asarray(totals.points) - truth).max()))
    got = {t.name: (t.entered, t.exited) for t in frames[-1].result.counts}
    off_street, off_image = _miscount(got, _totals(street)), _miscount(_totals(image), _totals(street))
    assert off_image >= 15 and off_street * 4 <= off_image, (got, _totals(street), _totals(image))
    assert sum(t.points is not None for t in frames[-1].result.counts) == len(lines) and worst < 4.0, worst


def test_a_fixed_camera_counts_as_without_camera_motion(engine: Engine, views: dict[str, Path]) -> None:
    lines = drawn(STREET_XS)

    def counts(camera_motion: bool) -> list[list[dict]]:
        return [[c.to_dict() for c in f.result.counts] + [c.to_dict() for c in f.result.crossings]
                for f in gsdt_core.track(views["still"], engine=engine, fps=25, camera_motion=camera_motion,
                                         counters=lines)]

    plain = counts(False)
    assert counts(True) == plain and all(c.get("points", None) is None for f in plain for c in f)
    assert sum(len(f) for f in plain) > len(lines) * FRAMES  # some crossings among the totals


def test_the_lines_place_survives_a_snapshot(engine: Engine, views: dict[str, Path]) -> None:
    frames = _frames(views["pan"])[:16]
    options = StreamOptions(fps=25.0, camera_motion=True, counters=tuple(drawn([280.0, 320.0, 360.0])))

    def run(state: StreamState, images: list[np.ndarray]) -> list[list[dict]]:
        out = []
        for image in images:
            result = engine.step(state, image)
            out.append([c.to_dict() for c in result.counts] + [c.to_dict() for c in result.crossings])
        return out

    expected = run(engine.new_stream(options), frames)
    state = engine.new_stream(options)
    got = run(state, frames[:8])
    assert state.scene is not None
    restored = StreamState.from_bytes(state.to_bytes())
    assert restored.scene is not None and restored.scene.to_dict() == state.scene.to_dict()
    got += run(restored, frames[8:])
    assert got == expected and any(c["points"] is not None for c in expected[-1][:3])
