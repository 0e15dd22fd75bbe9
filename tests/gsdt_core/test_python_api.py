"""``gsdt_core.track``: tracking in this process gives the rows ``gsdt track`` writes, from a path or from images
the caller holds; bad input fails before the first frame, or at the frame that is wrong, saying what came."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from clips import write_mjpeg_avi
from media_server import MediaServer

import gsdt_core
import gsdt_core.offline
from gsdt_core.counting import CounterKind, CounterSpec
from gsdt_core.drawing import draw_tracks
from gsdt_core.io.mot import read_mot_rows
from gsdt_core.io.sources import MotSequenceSource
from gsdt_core.offline import TrackedFrame
from gsdt_core.pipeline import Engine

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"


@pytest.fixture(scope="module")
def engine() -> Engine:
    """The bundled model as ``gsdt track`` and the service load it by default (precision auto, size auto)."""
    return gsdt_core.load_engine()


def _rows(frames: Iterator[TrackedFrame]) -> np.ndarray:
    """MOT rows ``frame, id, left, top, width, height, score`` rounded as ``gsdt track`` writes them."""
    rows = [(f.frame_index, t.track_id, t.box[0], t.box[1], t.box[2] - t.box[0], t.box[3] - t.box[1], t.score)
            for f in frames for t in f.tracks]
    table = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return np.concatenate([table[:, :6].round(2), table[:, 6:].round(4)], axis=1)


@pytest.fixture(scope="module")
def command_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``gsdt track SAMPLE --save-json`` at its defaults, run as a user runs it: the result file's path."""
    out = tmp_path_factory.mktemp("track") / "rows.txt"
    done = subprocess.run([sys.executable, "-m", "service.cli", "track", str(SAMPLE), "-o", str(out), "--quiet",
                           "--save-json"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(scope="module")
def command_rows(command_run: Path) -> np.ndarray:
    return read_mot_rows(command_run)[:, :7]


def test_tracking_a_path_in_process_gives_the_rows_of_gsdt_track(engine: Engine, command_rows: np.ndarray,
                                                                  command_run: Path) -> None:
    frames = list(gsdt_core.track(SAMPLE, engine=engine))
    rows = _rows(iter(frames))
    assert len(rows) > 100 and len(np.unique(rows[:, 1])) >= 3  # people are tracked over the clip
    np.testing.assert_allclose(rows, command_rows, atol=0.011)
    lines = [json.loads(line) for line in command_run.with_suffix(".jsonl").read_text().splitlines()]
    records = [frame.to_dict() for frame in frames]  # --save-json's lines
    assert [(r["frame_index"], [(t["track_id"], t["state"]) for t in r["tracks"]]) for r in records] == \
        [(r["frame_index"], [(t["track_id"], t["state"]) for t in r["tracks"]]) for r in lines]
    numbers = [[*t["box"], t["score"]] for r in records for t in r["tracks"]]
    np.testing.assert_allclose(numbers, [[*t["box"], t["score"]] for r in lines for t in r["tracks"]], atol=0.011)


def test_images_the_caller_holds_are_tracked_as_the_files_are(engine: Engine, command_rows: np.ndarray) -> None:
    paths = sorted((SAMPLE / "img1").glob("*.jpg"))
    images = [cv2.imread(str(p)) for p in paths]
    rows = _rows(gsdt_core.track(images, engine=engine, fps=MotSequenceSource(SAMPLE).fps))
    np.testing.assert_allclose(rows, command_rows, atol=0.011)
    stacked = _rows(gsdt_core.track(np.stack(images), engine=engine, fps=MotSequenceSource(SAMPLE).fps))
    np.testing.assert_array_equal(stacked, rows)


def test_a_frame_that_is_not_an_image_fails_at_that_frame(engine: Engine) -> None:
    image = cv2.imread(str(next((SAMPLE / "img1").glob("*.jpg"))))

    def frames() -> Iterator[np.ndarray]:
        yield image
        yield image
        yield image.astype(np.float32)

    stream = gsdt_core.track(frames(), engine=engine)
    assert [f.frame_index for f in (next(stream), next(stream))] == [1, 2]
    with pytest.raises(ValueError, match=r"frame 3: expected a BGR uint8 image .* got a float32 array of shape "
                                         r"\(480, 640, 3\)"):
        next(stream)
    with pytest.raises(StopIteration):  # closed: nothing more comes
        next(stream)


def test_reconnect_s_carries_a_stream_across_a_drop_with_warnings(engine: Engine, tmp_path: Path) -> None:
    jpegs = [p.read_bytes() for p in sorted((SAMPLE / "img1").glob("*.jpg"))]
    with MediaServer(tmp_path, jpegs, fps=50.0) as server:
        url = server.live_url + "?frames=6&connections=2"
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            frames = [f.frame_index for f in gsdt_core.track(url, engine=engine, reconnect_s=1.0)]
    assert frames == list(range(1, 13))
    said = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(said) == 4 and all("live.mjpg" in line for line in said), said
    assert "no frame after frame 6: reconnecting" in said[0] and "frames go on from 7" in said[1], said
    assert "no frame after frame 12" in said[2] and "the source has ended" in said[3], said
    with pytest.raises(ValueError, match="reconnect_s is for stream URLs and cameras"):
        gsdt_core.track(SAMPLE, engine=engine, reconnect_s=5)


def test_frames_that_change_size_start_the_tracks_again_as_the_service_does(engine: Engine) -> None:
    """Eight frames at 640x480, then the next eight at 480x360 (a camera back at another resolution): from frame
    9 on no track of before carries on (their boxes are the old frames' pixels), ids going on; the same pushed one
    at a time through ``stream_tracker``."""
    paths = sorted((SAMPLE / "img1").glob("*.jpg"))[:16]
    images = [cv2.imread(str(p)) for p in paths[:8]] + [cv2.resize(cv2.imread(str(p)), (480, 360))
                                                        for p in paths[8:]]
    tracker = gsdt_core.stream_tracker(engine=engine, fps=25)
    for frames in (list(gsdt_core.track(images, engine=engine, fps=25)), [tracker.update(i) for i in images]):
        assert [f.size_changed for f in frames] == [False] * 8 + [True] + [False] * 7
        before = {t.track_id for f in frames[:8] for t in f.tracks}
        after = {t.track_id for f in frames[8:] for t in f.tracks}
        assert before and after and min(after) > max(before), (before, after)
        assert all(t.box[2] <= 480 and t.box[3] <= 360 for f in frames[8:] for t in f.tracks)


def test_a_cut_off_video_ends_with_a_warning_that_says_where(engine: Engine, tmp_path: Path) -> None:
    clip = write_mjpeg_avi(tmp_path / "clip.avi", frames=12)
    cut = tmp_path / "cut.avi"
    cut.write_bytes(clip.read_bytes()[: clip.stat().st_size // 2])
    with pytest.warns(UserWarning, match=r"cut.avi: the video's frames ended at frame (\d+) of the 12") as said:
        frames = [f.frame_index for f in gsdt_core.track(cut, engine=engine)]
    assert frames == list(range(1, len(frames) + 1)) and f"frame {len(frames)} of" in str(said[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the whole clip: no warning
        assert len(list(gsdt_core.track(clip, engine=engine))) == 12


def test_image_file_paths_and_a_pattern_are_tracked_as_their_folder(engine: Engine) -> None:
    folder = _rows(gsdt_core.track(SAMPLE / "img1", engine=engine))
    paths = sorted((SAMPLE / "img1").glob("*.jpg"))
    np.testing.assert_array_equal(_rows(gsdt_core.track(paths, engine=engine)), folder)
    np.testing.assert_array_equal(_rows(gsdt_core.track(str(SAMPLE / "img1" / "*.jpg"), engine=engine)), folder)


def test_an_image_file_that_cannot_be_decoded_is_skipped_with_a_warning(engine: Engine, tmp_path: Path) -> None:
    """Frame 3 of a folder is an empty file: a UserWarning names it, no frame 3 comes, the frames before it are
    the whole folder's run's, those after it keep their own numbers."""
    folder = tmp_path / "frames"
    shutil.copytree(SAMPLE / "img1", folder)
    (folder / "000003.jpg").write_bytes(b"")
    with pytest.warns(UserWarning, match=r"frame 3 \(.*000003\.jpg\) skipped: OpenCV could not decode it"):
        frames = list(gsdt_core.track(folder, engine=engine, fps=25))
    assert [f.frame_index for f in frames] == [i for i in range(1, 40) if i != 3]
    whole = list(gsdt_core.track(SAMPLE / "img1", engine=engine, fps=25))
    np.testing.assert_array_equal(_rows(iter(frames[:2])), _rows(iter(whole[:2])))


def test_plot_draws_the_tracks_on_a_copy(engine: Engine) -> None:
    with gsdt_core.track(SAMPLE, engine=engine) as stream:
        frame = next(f for f in stream if f.tracks)
    before = cv2.imread(str(SAMPLE / "img1" / f"{frame.frame_index:06d}.jpg"))
    drawn = frame.plot()
    np.testing.assert_array_equal(frame.image, before)  # the image as read, untouched
    x1, y1, x2, y2 = (int(round(v)) for v in frame.tracks[0].box)
    assert drawn.shape == before.shape and (drawn != before).any()
    assert (drawn[max(y1, 0):y2, max(x1, 0):x2] != before[max(y1, 0):y2, max(x1, 0):x2]).any()


def test_counters_count_and_plot_draws_them(engine: Engine) -> None:
    line = CounterSpec("west", CounterKind.LINE, ((160.0, 0.0), (160.0, 479.0)))
    with gsdt_core.track(SAMPLE, engine=engine, counters=[line]) as stream:
        frames = list(stream)
    assert [len(f.result.counts) for f in frames] == [1] * len(frames)
    assert sum(len(f.result.crossings) for f in frames) == frames[-1].result.counts[0].exited + \
        frames[-1].result.counts[0].entered
    record = frames[-1].to_dict()
    assert record["counts"] == [{"name": "west", "kind": "line", "entered": frames[-1].result.counts[0].entered,
                                 "exited": frames[-1].result.counts[0].exited, "inside": None,
                                 "points": None}]
    drawn, plain = frames[0].plot(), draw_tracks(frames[0].image, frames[0].result)
    column = drawn[:, 159:162]
    assert (column != plain[:, 159:162]).any(axis=2).mean() > 0.8  # the line, drawn down the frame


def test_plot_draws_each_tracks_recent_path_and_stream_tracker_frames_too(engine: Engine) -> None:
    line = CounterSpec("west", CounterKind.LINE, ((160.0, 0.0), (160.0, 479.0)))
    with gsdt_core.track(SAMPLE, engine=engine) as stream:
        frames = list(stream)
    late = frames[20]
    assert late.trails and set(late.trails) == {t.track_id for t in late.tracks}
    long = max(late.trails.values(), key=len)
    assert 2 <= len(long) <= 30
    track = next(t for t in late.tracks if late.trails[t.track_id] == long)
    assert long[-1] == ((track.box[0] + track.box[2]) / 2, track.box[3])  # the feet, newest last
    with_paths, without = late.plot(), late.plot(trails=False)
    np.testing.assert_array_equal(without, draw_tracks(late.image, late.result))
    assert (with_paths != without).any()
    tracker = gsdt_core.stream_tracker(engine=engine, fps=25, counters=[line])
    pushed = [tracker.update(f.image) for f in frames[:21]]
    assert pushed[-1].trails == late.trails  # the same stream, the same paths
    assert pushed[-1].counters == (line,)  # and its counting line, which plot draws
    assert (pushed[-1].plot()[:, 159:162] != with_paths[:, 159:162]).any()


@pytest.mark.parametrize(("kwargs", "error", "match"), [
    ({"source": "/nonexistent/clip.mp4"}, FileNotFoundError, "/nonexistent/clip.mp4"),
    ({"source": SAMPLE, "det_tresh": 0.5}, TypeError, "unknown stream option.*det_tresh.*det_thresh"),
    ({"source": SAMPLE, "input_size": "700x500"}, ValueError, "multiples of 32, got 700x500"),
    ({"source": SAMPLE, "precision": "fp8"}, ValueError, "unknown precision 'fp8'"),
    ({"source": 3.5}, TypeError, "got a float"),
])
def test_bad_arguments_fail_before_the_model_loads(kwargs: dict[str, object], error: type[Exception],
                                                    match: str) -> None:
    with pytest.raises(error, match=match):
        gsdt_core.track(**kwargs)  # type: ignore[arg-type]


def test_import_gsdt_core_stays_light() -> None:
    code = "import sys, gsdt_core; assert 'torch' not in sys.modules; gsdt_core.track; assert 'torch' in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=120)


def test_readme_python_api_example_runs_as_written() -> None:
    text = (REPO / "README.md").read_text()
    section = text[text.index("### Python API (in process)\n"):]
    code = re.search(r"```python\n(.*?)```", section, re.S)
    assert code, "no python block after '### Python API (in process)'"
    done = subprocess.run([sys.executable, "-c", code.group(1)], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    *rows, last = done.stdout.splitlines()
    frames = {int(line.split()[0]) for line in rows}
    assert len(rows) > 100 and frames <= set(range(1, 40)) and len(frames) > 30
    match = re.fullmatch(r"(\d+) boxes at det_thresh 0.5, plots in (\S+)", last)
    assert match and 0 < int(match.group(1)) <= len(rows), last
    assert len(list(Path(match.group(2)).glob("*.jpg"))) == 39


def test_frames_pushed_one_at_a_time_track_as_the_clip_and_a_bad_one_costs_nothing(
        engine: Engine, command_rows: np.ndarray) -> None:
    images = [cv2.imread(str(p)) for p in sorted((SAMPLE / "img1").glob("*.jpg"))]
    tracker = gsdt_core.stream_tracker(engine=engine, fps=MotSequenceSource(SAMPLE).fps)
    frames = []
    for k, image in enumerate(images):
        if k == 10:
            with pytest.raises(ValueError, match=r"frame 11: expected a BGR uint8 image .* got a list"):
                tracker.update(image.tolist())  # type: ignore[arg-type]
        frames.append(tracker.update(image))
    assert [f.frame_index for f in frames] == list(range(1, len(images) + 1))
    np.testing.assert_allclose(_rows(iter(frames)), command_rows, atol=0.011)
    with pytest.raises(TypeError, match="unknown stream option"):
        gsdt_core.stream_tracker(engine=engine, treshold=0.5)


def test_a_fixed_input_size_is_the_streams_own_with_a_loaded_engine(engine: Engine) -> None:
    with gsdt_core.track(SAMPLE, engine=engine, input_size="512x384") as stream:
        next(stream)
        assert stream.state.input_size == (512, 384)
    assert gsdt_core.stream_tracker(engine=engine, input_size=(384, 288)).state.input_size == (384, 288)
    with gsdt_core.track(SAMPLE, engine=engine) as stream:  # auto: the engine's policy, the model's size at first
        next(stream)
        assert stream.state.input_size == (engine.config.input_width, engine.config.input_height)


def test_realtime_takes_the_newest_frame_of_a_live_stream(engine: Engine) -> None:
    jpegs = [p.read_bytes() for p in sorted((SAMPLE / "img1").glob("*.jpg"))]
    with MediaServer(SAMPLE, jpegs, fps=500.0) as server:  # far faster than the tracker
        with gsdt_core.track(server.live_url, engine=engine, realtime=True, fps=25) as stream:
            frames = [frame for _, frame in zip(range(8), stream, strict=False)]
            skipped = stream.source.skipped  # type: ignore[attr-defined]
    indices = [f.frame_index for f in frames]
    assert indices == sorted(set(indices)) and indices[-1] > len(indices)  # received numbers, with gaps
    assert skipped >= indices[-1] - len(indices)
    with pytest.raises(ValueError, match="realtime is for stream URLs and cameras.*is a MOT sequence"):
        gsdt_core.track(SAMPLE, engine=engine, realtime=True)


def test_vid_stride_tracks_every_nth_frame_at_the_rate_they_come(engine: Engine) -> None:
    with gsdt_core.track(SAMPLE, engine=engine, vid_stride=2) as stream:
        frames = list(stream)
        assert stream.state.options.fps == pytest.approx(MotSequenceSource(SAMPLE).fps / 2)  # type: ignore
    assert [f.frame_index for f in frames] == list(range(1, 40, 2))
    images = [cv2.imread(str(p)) for p in sorted((SAMPLE / "img1").glob("*.jpg"))]
    same = list(gsdt_core.track(images, engine=engine, fps=25, vid_stride=2))
    np.testing.assert_array_equal(_rows(iter(same)), _rows(iter(frames)))


def test_a_stride_of_a_live_source_is_refused_before_it_is_opened(engine: Engine) -> None:
    # nothing listens there: opening it first would fail with "could not open", not with this
    with pytest.raises(ValueError, match="stride is for files, folders and sequences.*realtime"):
        gsdt_core.track("rtsp://127.0.0.1:9/none", engine=engine, vid_stride=2)


def test_a_stream_snapshot_resumes_with_the_same_tracks_and_ids(engine: Engine, command_rows: np.ndarray) -> None:
    images = [cv2.imread(str(p)) for p in sorted((SAMPLE / "img1").glob("*.jpg"))]
    fps = MotSequenceSource(SAMPLE).fps
    first = gsdt_core.stream_tracker(engine=engine, fps=fps)
    before = [first.update(image) for image in images[:15]]
    snapshot = first.snapshot()  # bytes: what another process would be handed
    resumed = gsdt_core.stream_tracker(engine=engine, resume=snapshot)
    assert resumed.frame_index == 15 and resumed.state.options == first.state.options
    after = [resumed.update(image) for image in images[15:]]
    assert after[0].frame_index == 16
    np.testing.assert_allclose(_rows(iter(before + after)), command_rows, atol=0.011)  # as if never stopped
    with pytest.raises(ValueError, match="resume: the stream goes on with the snapshot's options; got fps, "
                                         "det_thresh too"):
        gsdt_core.stream_tracker(engine=engine, resume=snapshot, fps=10, det_thresh=0.5)
    with pytest.raises(TypeError, match="resume: expected the bytes of StreamTracker.snapshot"):
        gsdt_core.stream_tracker(engine=engine, resume="snapshot")  # type: ignore[arg-type]


def test_a_snapshot_of_other_weights_starts_its_tracks_again_with_ids_going_on(engine: Engine) -> None:
    images = [cv2.imread(str(p)) for p in sorted((SAMPLE / "img1").glob("*.jpg"))]
    first = gsdt_core.stream_tracker(engine=engine, fps=25)
    ids = {t.track_id for image in images[:10] for t in first.update(image).tracks}
    assert ids
    other = gsdt_core.load_engine(precision="fp32")  # then retrained: its identity heads differ
    with torch.no_grad():
        for heads in other.model.heads:
            heads.id[-1].weight.mul_(-1.0)
    other.refresh()
    with pytest.warns(UserWarning, match="made by other weights .* its tracks start again"):
        moved = gsdt_core.stream_tracker(engine=other, resume=first.snapshot())
    assert moved.frame_index == 10 and moved.state.num_live_tracks == 0
    later = [moved.update(image) for image in images[10:14]]
    assert later[0].frame_index == 11
    new_ids = {t.track_id for f in later for t in f.tracks}
    assert new_ids and min(new_ids) > max(ids)
