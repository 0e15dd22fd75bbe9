"""``gsdt_core.offline``: frames are read and resized ahead of the step on a reader thread, in order, with the
same rows as stepping the raw frames; a reader error surfaces at the frame it stopped at; the reader stops when
the loop ends early."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from gsdt_core.config import light_config
from gsdt_core.io.sources import FrameSource, MotSequenceSource
from gsdt_core.models.factory import build_model
from gsdt_core.offline import PREFETCH_FRAMES, prefetched, track_source
from gsdt_core.pipeline import Engine, StreamOptions

SAMPLE = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"


@pytest.fixture(scope="module")
def engine() -> Engine:
    return Engine.load(precision="fp32")


class _Broken(FrameSource):
    """The first ``good`` frames of the clip, then an OSError, as a damaged file would give."""

    def __init__(self, good: int) -> None:
        self.inner = MotSequenceSource(SAMPLE)
        self.good, self.path, self.name, self.fps, self.num_frames = good, SAMPLE, "broken", 25.0, None

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for index, image in self.inner:
            if index > self.good:
                raise OSError(f"frame {index} is damaged")
            yield index, image


class _Counting(FrameSource):
    """The clip, counting the frames read (to see how far the reader ran ahead)."""

    def __init__(self) -> None:
        self.inner = MotSequenceSource(SAMPLE)
        self.read = 0
        self.path, self.name, self.fps, self.num_frames = SAMPLE, "counting", 25.0, None

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for item in self.inner:
            self.read += 1
            yield item


def test_prefetched_frames_come_in_order_resized_as_the_engine_would(engine: Engine) -> None:
    source = MotSequenceSource(SAMPLE)
    raw = list(source)
    got = list(prefetched(engine, source))
    assert [i for i, _, _ in got] == [i for i, _ in raw] == list(range(1, len(raw) + 1))
    for (_, image, prepared), (_, expected) in zip(got, raw, strict=True):
        np.testing.assert_array_equal(image, expected)
        ref = engine.prepare(expected)
        np.testing.assert_array_equal(prepared.rgb, ref.rgb)
        assert (prepared.left, prepared.top, prepared.letterbox) == (ref.left, ref.top, ref.letterbox)


def test_track_source_rows_equal_stepping_the_raw_frames(engine: Engine, tmp_path: Path) -> None:
    out = tmp_path / "rows.txt"
    track_source(engine, MotSequenceSource(SAMPLE), out, StreamOptions(fps=25.0), progress=False)
    state = engine.new_stream(StreamOptions(fps=25.0))
    rows = []
    for index, image in MotSequenceSource(SAMPLE):
        for t in engine.step(state, image).tracks:
            x1, y1, x2, y2 = t.box
            rows.append((index, t.track_id, x1, y1, x2 - x1, y2 - y1, t.score))
    written = [tuple(float(v) for v in line.split(",")[:7]) for line in out.read_text().splitlines()]
    assert len(rows) > 50 and len(written) == len(rows)
    np.testing.assert_allclose(np.array(written), np.array(rows, dtype=np.float64), atol=0.01)


def test_a_stream_of_its_own_input_size_is_prefetched_at_that_size(engine: Engine, tmp_path: Path) -> None:
    out, ref = tmp_path / "own.txt", tmp_path / "ref.txt"
    track_source(engine, MotSequenceSource(SAMPLE), out, StreamOptions(fps=25.0, input_size=(512, 384)),
                 progress=False)
    at_512 = Engine.load(precision="fp32", input_size=(512, 384))
    track_source(at_512, MotSequenceSource(SAMPLE), ref, StreamOptions(fps=25.0), progress=False)
    assert len(ref.read_text().splitlines()) > 39 and out.read_bytes() == ref.read_bytes()


def test_a_reader_error_surfaces_after_the_good_frames(engine: Engine) -> None:
    seen = []
    with pytest.raises(OSError, match="frame 4 is damaged"):
        for index, _, _ in prefetched(engine, _Broken(good=3)):
            seen.append(index)
    assert seen == [1, 2, 3]


def test_closing_early_stops_the_reader_and_holds_a_bounded_number_ahead(engine: Engine) -> None:
    source = _Counting()
    frames = prefetched(engine, source)
    next(frames)
    frames.close()
    assert not any(t.name == "gsdt-track-reader" for t in threading.enumerate())
    # the one frame consumed, the queue full, and at most one more in the reader's hands when it stopped
    assert source.read <= 1 + PREFETCH_FRAMES + 1


def test_a_live_source_is_not_read_ahead(tmp_path: Path) -> None:
    """A live source (``--realtime`` drops stale frames in its own reader): track_source steps its frames as
    they come, with no reader thread of its own in between."""
    cfg = light_config().replace(input_width=160, input_height=128, name="t-light")
    small = Engine(build_model(cfg), precision="fp32")
    source = _Counting()
    source.live = True
    threads: list[str] = []

    def note(_: object) -> None:
        threads.extend(t.name for t in threading.enumerate())

    track_source(small, source, tmp_path / "live.txt", StreamOptions(fps=25.0), progress=False, on_result=note)
    assert threads and "gsdt-track-reader" not in threads
