"""``StreamOptions.camera_motion`` through the bundled model's steps: a moving-camera view of the bundled clip
(``make_camera_view``: a 512x384 window panning over its frames) scored against its moved ground truth with and
without it; a group walking one way past a fixed camera; the snapshot, a refused frame and a change of options
mid-stream."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from clips import people_of, walking_past

import gsdt_core
from gsdt_core.evaluation import evaluate
from gsdt_core.io.mot import format_mot_row
from gsdt_core.pipeline import Engine, FrameResult, StreamOptions, StreamState
from gsdt_core.training.subsequence import make_camera_view

SAMPLE = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"


@pytest.fixture(scope="module")
def engine() -> Engine:
    return gsdt_core.load_engine()  # as gsdt track and the service load it


@pytest.fixture(scope="module")
def views(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("views")
    return {p: make_camera_view(SAMPLE, 1, 39, root, p) for p in ("still", "pan")}


def _frames(seq: Path) -> list[np.ndarray]:
    return [cv2.imread(str(f)) for f in sorted((seq / "img1").glob("*.jpg"))]


def _score(engine: Engine, seq: Path, out: Path, camera_motion: bool) -> dict[str, float | int]:
    rows = [format_mot_row(f.frame_index, t.track_id, (t.box[0], t.box[1], t.box[2] - t.box[0], t.box[3] - t.box[1]),
                           t.score)
            for f in gsdt_core.track(seq, engine=engine, camera_motion=camera_motion) for t in f.tracks]
    out.write_text("\n".join(rows) + "\n")
    return evaluate(seq, out).combined


def _rows(engine: Engine, source: Path | list[np.ndarray], camera_motion: bool) -> list[tuple]:
    """Every track of every frame of ``source`` at 25 frames/s, as (frame, id, box, score)."""
    return [(f.frame_index, t.track_id, t.box, t.score)
            for f in gsdt_core.track(source, engine=engine, fps=25, camera_motion=camera_motion) for t in f.tracks]


def test_a_panning_camera_keeps_its_tracks_with_camera_motion(engine: Engine, views: dict[str, Path],
                                                              tmp_path: Path) -> None:
    """The pan moves every person up to ~20 px a frame: out of their graph windows and predicted boxes. Measured
    when this was written: HOTA 20.0 -> 44.9, IDSW 19 -> 9 (the still windows: 42.5 either way)."""
    pan_off = _score(engine, views["pan"], tmp_path / "off.txt", camera_motion=False)
    pan_on = _score(engine, views["pan"], tmp_path / "on.txt", camera_motion=True)
    still = _score(engine, views["still"], tmp_path / "still.txt", camera_motion=False)
    assert pan_on["HOTA"] > pan_off["HOTA"] + 10, (pan_off, pan_on)
    assert pan_on["IDSW"] < pan_off["IDSW"] and pan_on["AssA"] > pan_off["AssA"] + 15
    assert pan_on["HOTA"] > still["HOTA"] - 5, (pan_on, still)  # most of what the motion cost comes back


def test_a_fixed_camera_gets_the_rows_it_gets_without_camera_motion(engine: Engine,
                                                                    views: dict[str, Path]) -> None:
    plain = _rows(engine, views["still"], camera_motion=False)
    assert len(plain) > 39 and _rows(engine, views["still"], camera_motion=True) == plain


def test_people_walking_one_way_past_a_fixed_camera_leave_its_rows_as_they_are(engine: Engine) -> None:
    """Six of the bundled frame's people pasted walking right, 6 px a frame, across a fixed view: their corners,
    if taken, read as a pan (measured when this was written: one more row, tracks moved); the stream leaves the
    boxes of the people it tracked out of the fit, and its rows are those without camera motion."""
    background = cv2.imread(str(SAMPLE / "img1" / "000039.jpg"))
    people = people_of(cv2.imread(str(SAMPLE / "img1" / "000001.jpg")))
    frames = [walking_past(background, people, 6 * k)[0] for k in range(12)]
    plain = _rows(engine, frames, camera_motion=False)
    assert len(plain) > 6 * 12 and _rows(engine, frames, camera_motion=True) == plain


def _results(engine: Engine, state: StreamState, frames: list[np.ndarray]) -> list[list[tuple]]:
    return [[(t.track_id, t.box, t.score) for t in engine.step(state, f).tracks] for f in frames]


def test_the_snapshot_carries_the_camera_and_a_refused_frame_changes_nothing(engine: Engine,
                                                                            views: dict[str, Path]) -> None:
    frames = _frames(views["pan"])[:12]
    options = StreamOptions(fps=25.0, camera_motion=True)
    straight = engine.new_stream(options)
    expected = _results(engine, straight, frames)

    state = engine.new_stream(options)
    got = _results(engine, state, frames[:6])
    with pytest.raises(ValueError, match="expected a BGR uint8 image"):
        engine.step(state, frames[6].astype(np.float32))
    blob = state.to_bytes()
    restored = StreamState.from_bytes(blob)
    assert restored.camera is not None and restored.camera.to_dict() == state.camera.to_dict()  # type: ignore[union-attr]
    got += _results(engine, restored, frames[6:])
    assert got == expected
    assert len(blob) < len(engine.new_stream(StreamOptions(fps=25.0)).to_bytes()) + 40_000  # a 160 px grey copy


def test_camera_motion_is_timed_and_can_be_turned_on_and_off_mid_stream(engine: Engine,
                                                                       views: dict[str, Path]) -> None:
    frames = _frames(views["pan"])[:4]
    state = engine.new_stream(StreamOptions(fps=25.0))
    first: FrameResult = engine.step(state, frames[0])
    assert state.camera is None and "camera_motion" not in first.timings_ms
    engine.reconfigure(state, StreamOptions(fps=25.0, camera_motion=True))
    assert state.camera is not None and state.options.camera_motion
    second = engine.step(state, frames[1])
    assert second.timings_ms["camera_motion"] > 0 and second.frame_index == 2
    engine.reconfigure(state, StreamOptions(fps=25.0))
    assert state.camera is None and "camera_motion" not in engine.step(state, frames[2]).timings_ms
    with pytest.raises(ValueError, match="camera_motion must be true or false"):
        StreamOptions(camera_motion="yes")  # type: ignore[arg-type]


def test_a_refused_frame_in_a_batch_leaves_every_stream_of_it_as_it_was(engine: Engine,
                                                                        views: dict[str, Path]) -> None:
    frames = _frames(views["pan"])[:3]
    options = StreamOptions(fps=25.0, camera_motion=True)
    a, b = engine.new_stream(options), engine.new_stream(options)
    engine.step_batch([a, b], [frames[0], frames[0]])
    before = a.to_bytes()
    with pytest.raises(ValueError, match="expected a BGR uint8 image"):
        engine.step_batch([a, b], [frames[1], frames[1][:, :, 0]])  # b's frame is grey: the batch is refused
    assert a.to_bytes() == before
