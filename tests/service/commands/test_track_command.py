"""``gsdt track`` as a user runs it: stream URLs served on 127.0.0.1, a camera index, Ctrl-C, run folders, video.

The network is the small test model (``detecting_engine``, saved as a checkpoint), so a frame takes milliseconds;
every run is the real command, in process or as a real ``gsdt`` process.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from clips import damage_frame, write_mjpeg_avi
from media_server import MediaServer
from rtsp_server import RtspServer

from gsdt_core.io.mot import read_mot_results
from gsdt_core.io.video import fourcc_text, probe_codec
from service.cli import main

from service_helpers import TUD, foreground_sigint, sequence_files, stop_after_frames

REPO = Path(__file__).resolve().parents[3]
SAMPLE = REPO / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"


@pytest.fixture(scope="module")
def jpegs() -> list[bytes]:
    return [p.read_bytes() for p in sequence_files(TUD)]


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real Motion-JPEG AVI of the test sequence's frames."""
    path = tmp_path_factory.mktemp("media") / "tud.avi"
    images = [cv2.imread(str(p)) for p in sequence_files(TUD)]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, images[0].shape[1::-1])
    for image in images:
        writer.write(image)
    writer.release()
    return path


def _gsdt(*args: str, cwd: Path = REPO, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def _read_video(path: Path) -> tuple[int, str]:
    capture = cv2.VideoCapture(str(path))
    frames = 0
    while capture.read()[0]:
        frames += 1
    fourcc = fourcc_text(capture.get(cv2.CAP_PROP_FOURCC))
    capture.release()
    return frames, fourcc


def test_http_stream_is_tracked_like_the_file(weights: Path, clip: Path, jpegs: list[bytes], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    local = tmp_path / "local.txt"
    assert main(["track", str(clip), "-o", str(local), "--weights", str(weights), "--quiet"]) == 0
    with MediaServer(clip.parent, jpegs) as server:
        remote = tmp_path / "remote.txt"
        code = main(["track", server.url(clip.name), "-o", str(remote), "--weights", str(weights), "--quiet"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert remote.read_text() == local.read_text()
    assert set(read_mot_results(remote).frames.tolist()) <= set(range(1, len(jpegs) + 1))
    assert len(local.read_text().splitlines()) > len(jpegs)  # the test model finds people in every frame
    assert f"results -> {remote}" in err


def test_reconnect_carries_a_live_run_across_a_camera_that_drops(weights: Path, jpegs: list[bytes], tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """``--reconnect 1`` on an MJPEG camera that drops after 8 frames and comes back once: one run, frames 1-16 in
    its rows, the drop and the return said, "reconnected 1 time" in the summary, exit 0 when it stays off; without
    it the run ends at the drop; on a file the flag is refused before the model."""
    out, plain = tmp_path / "cam.txt", tmp_path / "plain.txt"
    with MediaServer(tmp_path, jpegs, fps=50.0) as server:
        url = server.live_url + "?frames=8&connections=2"
        code = main(["track", url, "-o", str(out), "--weights", str(weights), "--quiet", "--reconnect", "1"])
        err = capsys.readouterr().err
        assert code == 0, err
        assert main(["track", server.live_url + "?frames=8", "-o", str(plain), "--weights", str(weights),
                     "--quiet"]) == 0
    assert "no frame after frame 8: reconnecting, for up to 1 s" in err and "frames go on from 9" in err, err
    assert "the source has ended" in err and "16 frames, " in err and "; reconnected 1 time (--reconnect)" in err
    assert set(read_mot_results(out).frames.tolist()) == set(range(1, 17))
    assert set(read_mot_results(plain).frames.tolist()) == set(range(1, 9))
    capsys.readouterr()
    assert main(["track", str(SAMPLE), "--reconnect", "-o", str(tmp_path / "x.txt")]) == 2
    assert "--reconnect is for streams and cameras" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("protocol", "stop", "extra"),
    [
        ("http-mjpeg", signal.SIGINT, []),
        ("rtsp", signal.SIGINT, []),
        ("http-mjpeg", signal.SIGTERM, []),
        ("rtsp", signal.SIGINT, ["--realtime"]),
    ],
    ids=["http-mjpeg-ctrl-c", "rtsp-ctrl-c", "http-mjpeg-sigterm", "rtsp-realtime-ctrl-c"],
)
def test_live_stream_stops_on_ctrl_c_with_whole_files(weights: Path, jpegs: list[bytes], tmp_path: Path,
                                                      protocol: str, stop: signal.Signals, extra: list[str]) -> None:
    """An endless stream in an IP camera's formats (multipart MJPEG over HTTP; RTSP with JPEG over RTP): SIGINT
    ends the run with exit code 0, complete rows and a VP8 WebM video of every frame tracked."""
    runs = tmp_path / "runs"
    if protocol == "rtsp":  # RTP/JPEG carries baseline 4:2:0 scans with standard Huffman tables: as imencode writes
        jpegs = [cv2.imencode(".jpg", cv2.imread(str(p)))[1].tobytes() for p in sequence_files(TUD)]
    server = MediaServer(tmp_path, jpegs, fps=25.0) if protocol == "http-mjpeg" else RtspServer(jpegs, fps=25.0)
    with server:
        url = server.live_url if isinstance(server, MediaServer) else server.url
        process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "track", url, "--weights", str(weights),
             "--project", str(runs), "--save-video", *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
            preexec_fn=foreground_sigint,
        )
        result = runs / "exp" / "live.txt"
        out, err = stop_after_frames(process, result, 12, stop)
    assert process.returncode == 0, err
    stopped = [line for line in err.splitlines() if line.startswith("gsdt track: stopped (Ctrl-C or SIGTERM) after")]
    assert len(stopped) == 1, err
    frames = int(stopped[0].split(" after ")[1].split()[0])
    tracks = read_mot_results(result)  # every row whole and valid
    seen = set(tracks.frames.tolist())
    assert frames >= 12 and len(seen) >= 12 and len(seen) <= frames
    if "--realtime" in extra:  # frame numbers count every frame received: the skipped ones leave gaps
        assert tracks.frames.max() >= frames
    else:
        assert tracks.frames.max() <= frames
    assert f"results -> {result}" in err and f"video -> {runs / 'exp' / 'live.webm'}" in err
    assert _read_video(runs / "exp" / "live.webm") == (frames, "VP80")
    assert "live: Ctrl-C stops" in err and "Traceback" not in err
    assert ("stale frames skipped (--realtime)" in err) == ("--realtime" in extra)


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("rtsp://127.0.0.1:1/x", "could not open rtsp://127.0.0.1:1/x: tried cv2.VideoCapture with OpenCV's FFmpeg"),
        ("7", "could not open camera 7: tried cv2.VideoCapture(7)"),
    ],
    ids=["unreachable-rtsp", "no-camera-7"],
)
def test_a_source_that_does_not_open_fails_fast_before_the_model(source: str, expected: str, tmp_path: Path) -> None:
    """Exit code 2 and one line naming the source; the missing checkpoint is never reached (the model loads
    after the source opened)."""
    if source == "7" and Path("/dev/video7").exists():
        pytest.skip("this machine has a /dev/video7")
    start = time.monotonic()
    done = _gsdt("track", source, "--weights", str(tmp_path / "no-such-checkpoint.pt"), cwd=tmp_path)
    assert time.monotonic() - start < 20
    assert done.returncode == 2
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"gsdt track: error: {expected}"), done.stderr
    assert "checkpoint" not in done.stderr and done.stdout == ""
    assert not (tmp_path / "runs").exists()  # nothing made for a run that did not start


def test_without_o_each_run_gets_a_new_folder(weights: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    for expected in ("exp", "exp2", "exp3"):
        assert main(["track", str(TUD), "--weights", str(weights), "--quiet", "--project", str(tmp_path)]) == 0
        result = tmp_path / expected / "TUD-Stadtmitte.txt"
        assert result.is_file() and f"results -> {result}" in capsys.readouterr().err
    first, third = (tmp_path / name / "TUD-Stadtmitte.txt" for name in ("exp", "exp3"))
    assert first.read_text() == third.read_text()  # the same run, kept three times


def test_an_existing_result_is_never_overwritten_silently(weights: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "kept.txt"
    out.write_text("earlier run\n")
    assert main(["track", str(TUD), "-o", str(out), "--weights", str(weights), "--quiet"]) == 2
    assert f"the result file {out} exists already" in capsys.readouterr().err
    assert out.read_text() == "earlier run\n"
    assert main(["track", str(TUD), "-o", str(out), "--weights", str(weights), "--quiet", "--exist-ok"]) == 0
    assert out.read_text() != "earlier run\n"


def test_save_video_writes_browser_playable_webm_next_to_the_results(weights: Path, tmp_path: Path) -> None:
    out = tmp_path / "tud.txt"
    assert main(["track", str(TUD), "-o", str(out), "--weights", str(weights), "--quiet", "--save-video"]) == 0
    assert _read_video(tmp_path / "tud.webm") == (len(sequence_files(TUD)), "VP80")
    named = tmp_path / "named.avi"
    assert main(["track", str(TUD), "-o", str(tmp_path / "b.txt"), "--weights", str(weights), "--quiet",
                 "--save-video", str(named)]) == 0
    assert _read_video(named) == (len(sequence_files(TUD)), "MJPG")


def _video_frames(path: Path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while (read := capture.read())[0]:
        frames.append(read[1])
    capture.release()
    return frames


def test_save_video_draws_each_tracks_path_unless_trail_0(weights: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    videos = {}
    for trail in ("30", "0"):
        videos[trail] = tmp_path / f"trail{trail}.avi"  # Motion JPEG: the same frame encodes to the same bytes
        assert main(["track", str(TUD), "-o", str(tmp_path / f"trail{trail}.txt"), "--weights", str(weights),
                     "--quiet", "--save-video", str(videos[trail]), "--trail", trail]) == 0
    assert (tmp_path / "trail30.txt").read_text() == (tmp_path / "trail0.txt").read_text()  # the same tracks
    with_paths, without = _video_frames(videos["30"]), _video_frames(videos["0"])
    assert len(with_paths) == len(without) == len(sequence_files(TUD))
    np.testing.assert_array_equal(with_paths[0], without[0])  # one point a track: no path yet
    assert (with_paths[-1] != without[-1]).any()
    for bad in ("-1", "1001", "ten"):
        with pytest.raises(SystemExit):
            main(["track", str(TUD), "--trail", bad])
    err = capsys.readouterr().err
    assert "expected 0 (no paths) to 1000 frames, got -1" in err and "got 1001" in err
    assert "expected a whole number of frames, got 'ten'" in err


def test_save_crops_writes_each_tracks_best_view(weights: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sample.txt"
    assert main(["track", str(SAMPLE), "--weights", str(weights), "-o", str(out), "--quiet", "--save-crops"]) == 0
    rows = read_mot_results(out)
    crops = sorted((tmp_path / "sample_crops").iterdir())
    assert {int(p.stem) for p in crops} == set(rows.ids.tolist()) and crops  # one view for every track output
    for path in crops:  # each the size of one of its track's boxes
        image = cv2.imread(str(path))
        boxes = rows.boxes[rows.ids == int(path.stem)]
        assert image is not None and any(abs(image.shape[1] - w) <= 2 and abs(image.shape[0] - h) <= 2
                                         for w, h in boxes[:, 2:4]), path
    err = capsys.readouterr().err
    assert f"{len(crops)} tracks' best views -> {tmp_path / 'sample_crops'}" in err
    assert f"{len(rows)} rows, {len(set(rows.ids.tolist()))} ids," in err  # the distinct ids, counted bounded
    done = _gsdt("track", str(SAMPLE), "-o", str(tmp_path / "b.txt"), "--save-crops", str(tmp_path / "sample_crops"),
                 "--weights", str(tmp_path / "no-such-checkpoint.pt"))
    assert done.returncode == 2 and "holds files already" in done.stderr, done.stderr
    many = _gsdt("track", str(SAMPLE), str(TUD), "--save-crops", str(tmp_path / "c"), "--weights", "none.pt")
    assert many.returncode == 2 and "--save-crops DIR names one folder" in many.stderr, many.stderr


def test_the_summary_says_where_a_frames_time_went(weights: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["track", str(SAMPLE), "--weights", str(weights), "-o", str(tmp_path / "a.txt"), "--quiet"]) == 0
    line = next(ln for ln in capsys.readouterr().err.splitlines() if "ms a frame (mean)" in ln)
    match = re.fullmatch(r"gsdt track: ms a frame \(mean\): ([\d.]+) = step ([\d.]+) \((.*)\) \+ reading the "
                         r"source and writing the files ([\d.]+)", line)
    assert match, line
    frame, step, stages, other = float(match[1]), float(match[2]), match[3], float(match[4])
    assert abs(frame - (step + other)) <= 0.15 and step > 0, line
    parts = dict(part.rsplit(" ", 1) for part in stages.split(", "))
    assert {"letterbox", "backbone", "association"} <= set(parts), line
    assert sum(float(v) for v in parts.values()) <= step + 0.05 * len(parts), line  # the stages lie in the step


def test_frames_that_cannot_be_decoded_are_skipped_named_and_counted(weights: Path, tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """Seven frames of a sequence broken (empty, or cut off in the header): the run goes on and exits 0; the first
    five are named on stderr as they come, the rest counted, the summary says seven; no rows carry their
    numbers, and the rows before the first are those of a run over the whole sequence."""
    sequence = tmp_path / "seq"
    shutil.copytree(SAMPLE, sequence)
    broken = [5, 9, 11, 13, 15, 17, 19]
    for index in broken:
        path = sequence / "img1" / f"{index:06d}.jpg"
        path.write_bytes(path.read_bytes()[:300] if index % 2 else b"")
    whole, cut = tmp_path / "whole.txt", tmp_path / "cut.txt"
    assert main(["track", str(SAMPLE), "--weights", str(weights), "-o", str(whole), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["track", str(sequence), "--weights", str(weights), "-o", str(cut), "--quiet"]) == 0
    err = capsys.readouterr().err
    named = re.findall(r"warning: frame (\d+) \((\d+\.jpg)\) skipped: OpenCV could not decode it", err)
    assert named == [(str(i), f"{i:06d}.jpg") for i in broken[:5]], err
    assert err.count("more frames that cannot be decoded") == 1, err
    assert "32 frames, " in err and "; 7 frames that could not be decoded skipped" in err, err
    rows = read_mot_results(cut)
    assert rows.frames.size and not set(rows.frames.tolist()) & set(broken)
    whole_rows = (REPO / whole).read_text().splitlines()
    assert [r for r in cut.read_text().splitlines() if int(r.split(",")[0]) < 5] == \
        [r for r in whole_rows if int(r.split(",")[0]) < 5]


def test_a_damaged_video_goes_on_and_a_cut_off_one_says_so(weights: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """The bundled clip as a Motion-JPEG AVI with frame 12's JPEG header zeroed: tracked to its end, frame 12
    named and counted, no rows of it; the clip cut in half: its frames tracked, and a warning that it ended short
    of its announced 39."""
    clip = write_mjpeg_avi(tmp_path / "clip.avi")
    damaged, cut = damage_frame(clip, 12, tmp_path / "damaged.avi"), tmp_path / "cut.avi"
    cut.write_bytes(clip.read_bytes()[: clip.stat().st_size // 2])
    assert main(["track", str(damaged), "--weights", str(weights), "-o", str(tmp_path / "d.txt"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning: frame 12 (damaged.avi) skipped: the video's data there could not be decoded" in err, err
    assert "38 frames, " in err and "; 1 frame that could not be decoded skipped" in err and "ended at" not in err
    frames = set(read_mot_results(tmp_path / "d.txt").frames.tolist())
    assert 12 not in frames and max(frames) == 39
    assert main(["track", str(cut), "--weights", str(weights), "-o", str(tmp_path / "c.txt"), "--quiet"]) == 0
    err = capsys.readouterr().err
    match = re.search(r"warning: cut.avi: the video's frames ended at frame (\d+) of the 39 its container", err)
    assert match and 5 < int(match[1]) < 35 and f"{match[1]} frames, " in err, err


def test_frames_that_change_size_start_the_tracks_again_and_the_video_keeps_its_size(
        weights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A folder whose images shrink from 640x480 to 320x240 at frame 9: one run, exit 0, the summary says the
    frames changed size once; the video has every frame at the first frames' size."""
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, path in enumerate(sorted((SAMPLE / "img1").glob("*.jpg"))[:16], start=1):
        image = cv2.imread(str(path))
        cv2.imwrite(str(folder / f"{k:06d}.png"), image if k <= 8 else cv2.resize(image, (320, 240)))
    out = tmp_path / "rows.txt"
    assert main(["track", str(folder), "--weights", str(weights), "-o", str(out), "--save-video", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "16 frames, " in err and "; the frames changed size 1 time (tracks started again)" in err, err
    frames = _video_frames(out.with_suffix(".webm"))
    assert len(frames) == 16 and all(f.shape == (480, 640, 3) for f in frames)


def test_a_folder_of_recordings_tracks_each_video(weights: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """``gsdt track recordings/`` (video files, no images): each video a source of its own, one after another,
    ``<stem>.txt`` each in one run folder, in natural order; the Python API says what the folder holds."""
    folder = tmp_path / "recordings"
    folder.mkdir()
    write_mjpeg_avi(folder / "cam10.avi", frames=6)
    write_mjpeg_avi(folder / "cam2.avi", frames=9)
    (folder / "notes.txt").write_text("not a video")
    assert main(["track", str(folder), "--weights", str(weights), "--project", str(tmp_path / "runs")]) == 0
    err = capsys.readouterr().err
    assert f"{folder} holds 2 video files: each tracked as a source of its own" in err, err
    assert err.index("[1/2]") < err.index("cam2.avi") < err.index("[2/2]") < err.index("cam10.avi"), err
    run = tmp_path / "runs" / "exp"
    assert max(read_mot_results(run / "cam2.txt").frames) == 9 and max(read_mot_results(run / "cam10.txt").frames) == 6
    from gsdt_core.io.sources import open_source

    with pytest.raises(ValueError, match=r"holds 2 video files \(cam2.avi...\): each is a source of its own"):
        open_source(folder)


def test_image_files_are_the_frames_of_one_sequence(weights: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """``gsdt track img1/*.jpg`` as the shell expands it, and the pattern in quotes: one stream, the rows of the
    folder to the byte, into <folder name>.txt; image files given with a video or a folder are refused (exit 2)
    before the model."""
    files = [str(p) for p in sorted((SAMPLE / "img1").glob("*.jpg"))]
    folder, listed, pattern = tmp_path / "folder.txt", tmp_path / "listed.txt", tmp_path / "pattern.txt"
    assert main(["track", str(SAMPLE / "img1"), "--weights", str(weights), "-o", str(folder), "--quiet"]) == 0
    assert main(["track", *files, "--weights", str(weights), "-o", str(listed), "--quiet"]) == 0
    assert main(["track", str(SAMPLE / "img1" / "*.jpg"), "--weights", str(weights), "-o", str(pattern),
                 "--quiet"]) == 0
    assert "39 frames, " in capsys.readouterr().err
    assert listed.read_bytes() == folder.read_bytes() == pattern.read_bytes()
    assert len(folder.read_text().splitlines()) > 39
    assert main(["track", *files[:3], "--weights", str(weights), "--project", str(tmp_path / "runs"),
                 "--quiet"]) == 0
    assert (tmp_path / "runs" / "exp" / "img1.txt").is_file()
    capsys.readouterr()
    assert main(["track", files[0], str(SAMPLE), "--weights", str(weights), "-o", str(tmp_path / "x.txt")]) == 2
    err = capsys.readouterr().err
    assert "image files are the frames of one sequence" in err and "model" not in err, err


def test_several_sequences_are_tracked_in_one_run_each_as_alone_and_scored_together(
        weights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from gsdt_core.training.subsequence import make_subsequence

    second = make_subsequence(SAMPLE, 5, 24, tmp_path / "data", shrink=0.5)  # a real sequence of its own, with gt
    runs = tmp_path / "runs"
    assert main(["track", str(SAMPLE), str(second), "--weights", str(weights), "--project", str(runs), "--eval",
                 "--save-json", "--quiet"]) == 0
    captured = capsys.readouterr()
    run_dir = runs / "exp"
    for sequence in (SAMPLE, second):  # each source's files under its own name: the rows of a run of it alone
        alone = tmp_path / f"{sequence.name}.txt"
        assert main(["track", str(sequence), "--weights", str(weights), "-o", str(alone), "--quiet"]) == 0
        assert (run_dir / f"{sequence.name}.txt").read_text() == alone.read_text() != ""
        assert (run_dir / f"{sequence.name}.jsonl").is_file()
    assert "[1/2]" in captured.err and "[2/2]" in captured.err and "2 sources ->" in captured.err
    assert captured.err.count("ready in") == 1  # the model loaded once
    together = captured.out.split("all 2 sequences together:")[1]
    assert SAMPLE.name in together and second.name in together and "COMBINED" in together


@pytest.mark.parametrize(("extra", "expected"), [
    (["-o", "x.txt"], "-o names one file, and 2 sources were given"),
    (["--save-video", "x.webm"], "--save-video PATH names one file"),
    (["--eval", "gt.txt"], "--eval GT names one ground truth"),
    (["--second", "rtsp://127.0.0.1:9/cam"], "rtsp://127.0.0.1:9/cam is a stream): track it on its own"),
    (["--second", str(SAMPLE)], f"{SAMPLE} and {SAMPLE} would both write {SAMPLE.name}.txt"),
    (["--second", "/nonexistent/clip.mp4"], "/nonexistent/clip.mp4"),
])
def test_several_sources_are_refused_before_the_model_where_they_cannot_all_be_tracked(
        extra: list[str], expected: str, tmp_path: Path) -> None:
    second = str(TUD)
    if extra[0] == "--second":
        second, extra = extra[1], extra[2:]
    done = _gsdt("track", str(SAMPLE), second, *extra, "--project", str(tmp_path / "runs"),
                 "--weights", str(tmp_path / "no-such-checkpoint.pt"), cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert expected in done.stderr and "no-such-checkpoint" not in done.stderr, done.stderr
    assert not (tmp_path / "runs").exists()


def test_a_video_codec_this_build_cannot_write_is_refused_before_the_model(tmp_path: Path) -> None:
    if probe_codec(".mp4")[0]:
        pytest.skip("this OpenCV build writes H.264 into .mp4")
    done = _gsdt("track", str(TUD), "-o", str(tmp_path / "a.txt"), "--save-video", str(tmp_path / "a.mp4"),
                 "--weights", str(tmp_path / "no-such-checkpoint.pt"))
    assert done.returncode == 2
    assert done.stderr.startswith(f"gsdt track: error: cannot write {tmp_path / 'a.mp4'}: this OpenCV build")
    assert "cannot encode avc1 into .mp4" in done.stderr and ".webm plays in a browser" in done.stderr
    assert len(done.stderr.splitlines()) == 1 and not (tmp_path / "a.txt").exists()


def test_eval_without_gt_needs_a_mot_sequence(weights: Path, clip: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["track", str(clip), "--weights", str(weights), "--project", str(tmp_path), "--eval"])
    assert code == 2
    assert "--eval without GT needs a MOT sequence folder" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_vid_stride_tracks_every_nth_frame_and_scores_those(weights: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "strided.txt"
    code = main(["track", str(SAMPLE), "--weights", str(weights), "-o", str(out), "--vid-stride", "3", "--eval",
                 "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    frames = set(read_mot_results(out).frames.tolist())
    assert frames and frames <= set(range(1, 40, 3)), frames  # the source's own numbers: 1, 4, 7, ...
    assert "13 frames (1 in 3" in captured.err
    assert "HOTA" in captured.out and "COMBINED" in captured.out
    # scored on the tracked frames only: every ground-truth box there is found or missed, none of the others
    row = next(line for line in captured.out.splitlines() if line.startswith("COMBINED")).split()
    header = next(line for line in captured.out.splitlines() if "HOTA" in line).split()
    gt_frames = read_mot_results(SAMPLE / "gt" / "gt.txt").frames
    in_tracked = int(np.isin(gt_frames, list(range(1, 40, 3))).sum())
    tp_plus_fn = round(float(row[header.index("Rcll")]) / 100 * in_tracked) + int(row[header.index("FN")])
    assert 0 < in_tracked < len(gt_frames) and tp_plus_fn == in_tracked, captured.out


def test_vid_stride_is_refused_for_a_live_source_before_the_model(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["track", "rtsp://127.0.0.1:9/none", "--vid-stride", "2", "-o", str(tmp_path / "x.txt")])
    assert code == 2 and "--vid-stride is for files, folders and sequences" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: "expected a whole number of at least 1, got 0"
        main(["track", str(SAMPLE), "--vid-stride", "0"])
    assert "expected a whole number of at least 1, got 0" in capsys.readouterr().err


def test_save_json_has_a_line_per_frame_with_the_rows_tracks(weights: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rows.txt"
    code = main(["track", str(SAMPLE), "--weights", str(weights), "-o", str(out), "--save-json", "--quiet",
                 "--vid-stride", "2"])
    err = capsys.readouterr().err
    jsonl = out.with_suffix(".jsonl")
    assert code == 0 and f"JSON lines -> {jsonl}" in err, err
    lines = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert [line["frame_index"] for line in lines] == list(range(1, 40, 2))  # every frame tracked, empty or not
    rows = read_mot_results(out)
    for line in lines:
        here = rows.frames == line["frame_index"]
        assert sorted(t["track_id"] for t in line["tracks"]) == sorted(rows.ids[here].tolist())
        for t in line["tracks"]:
            assert set(t) == {"track_id", "box", "score", "state"} and t["state"] in ("tracked", "lost")
            x1, y1, x2, y2 = t["box"]
            k = int(np.flatnonzero(here & (rows.ids == t["track_id"]))[0])
            np.testing.assert_allclose([x1, y1, x2 - x1, y2 - y1], rows.boxes[k], atol=0.011)
            assert t["score"] == pytest.approx(float(rows.scores[k]), abs=1e-4)
    # an existing file is never overwritten silently
    assert main(["track", str(SAMPLE), "--weights", str(weights), "-o", str(tmp_path / "b.txt"),
                 "--save-json", str(jsonl), "--quiet"]) == 2
    assert "the JSON lines file" in capsys.readouterr().err and not (tmp_path / "b.txt").exists()
