"""``gsdt_core.offline.track_source`` stopped by Ctrl-C or SIGTERM: the rows, the video and the summary's count
hold the same frames, however the stop falls against a frame's writing (the race that made ``gsdt track``
report one frame fewer than its file held), and the handlers are as they were afterwards."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from gsdt_core.io.mot import read_mot_results
from gsdt_core.io.sources import MotSequenceSource, VideoFileSource
from gsdt_core.offline import track_source
from gsdt_core.pipeline import Engine, FrameResult, StreamOptions

SAMPLE = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"
STOP_AT = 5


@pytest.fixture(scope="module")
def engine() -> Engine:
    return Engine.load(precision="fp32")


@pytest.fixture()
def sigterm_stops() -> Iterator[None]:
    """SIGTERM raising KeyboardInterrupt, as ``gsdt track`` sets it."""

    def stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    yield
    signal.signal(signal.SIGTERM, previous)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
@pytest.mark.usefixtures("sigterm_stops")
def test_a_stop_while_a_frame_is_written_ends_the_run_after_that_frame(engine: Engine, tmp_path: Path,
                                                                      signum: signal.Signals) -> None:
    """The stop arrives in the middle of frame 5's writing (after its rows, before its count): the run ends
    with frame 5 in the rows, in the video and in the count, and the next frame is not started."""
    handlers = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    seen: list[int] = []

    def on_result(result: FrameResult) -> None:
        seen.append(result.frame_index)
        if result.frame_index == STOP_AT:
            os.kill(os.getpid(), signum)

    out, video = tmp_path / "rows.txt", tmp_path / "video.webm"
    summary = track_source(engine, MotSequenceSource(SAMPLE), out, StreamOptions(fps=25.0), save_video=video,
                           progress=False, on_result=on_result, stop_on_interrupt=True)
    assert summary.interrupted
    assert seen == list(range(1, STOP_AT + 1))
    assert summary.frames == STOP_AT
    frames = set(read_mot_results(out).frames.tolist())
    assert max(frames) == STOP_AT and len(frames) <= STOP_AT
    assert sum(1 for _ in VideoFileSource(video)) == STOP_AT  # decoded as gsdt track would read it back
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers


def test_without_stop_on_interrupt_ctrl_c_propagates(engine: Engine, tmp_path: Path) -> None:
    def on_result(result: FrameResult) -> None:
        if result.frame_index == 2:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        track_source(engine, MotSequenceSource(SAMPLE), tmp_path / "rows.txt", StreamOptions(fps=25.0),
                     progress=False, on_result=on_result)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
