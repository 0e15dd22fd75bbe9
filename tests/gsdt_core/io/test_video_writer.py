"""Annotated-video writing: the codec comes from the extension and the file reads back, on real TUD frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from gsdt_core.io.video import (
    BROWSER_PLAYABLE,
    DEFAULT_VIDEO_EXTENSION,
    VIDEO_CODECS,
    AnnotatedVideoWriter,
    check_video_output,
    codec_for,
    fourcc_text,
    probe_codec,
)

FRAMES = sorted((Path(__file__).resolve().parents[2] / "data" / "service" / "TUD-Stadtmitte" / "img1").glob("*.jpg"))


def _read_back(path: Path) -> tuple[list[np.ndarray], str]:
    capture = cv2.VideoCapture(str(path))
    assert capture.isOpened(), path
    frames = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        frames.append(image)
    fourcc = fourcc_text(capture.get(cv2.CAP_PROP_FOURCC))
    capture.release()
    return frames, fourcc


def test_default_is_browser_playable_vp8_webm() -> None:
    assert DEFAULT_VIDEO_EXTENSION == ".webm" and DEFAULT_VIDEO_EXTENSION in BROWSER_PLAYABLE
    assert codec_for("out/run.webm") == "VP80" and codec_for("a.MP4") == "avc1" and codec_for("a.avi") == "MJPG"
    with pytest.raises(ValueError, match=r"expected a video file name ending in one of \.webm \(VP80\).*got 'a\.mov'"):
        codec_for("a.mov")


@pytest.mark.parametrize("extension", [".webm", ".mkv", ".avi"])
def test_written_file_reads_back_with_its_codec_and_frames(tmp_path: Path, extension: str) -> None:
    images = [cv2.imread(str(f)) for f in FRAMES]
    path = tmp_path / "sub" / f"annotated{extension}"
    with AnnotatedVideoWriter(path, fps=25.0) as writer:
        assert writer.fourcc == VIDEO_CODECS[extension]
        for image in images:
            writer.write(image)
    assert writer.frames_written == len(images)
    frames, fourcc = _read_back(path)
    assert fourcc == VIDEO_CODECS[extension]
    assert len(frames) == len(images)
    for got, want in zip(frames, images, strict=True):
        assert got.shape == want.shape
        assert np.abs(got.astype(np.float64) - want).mean() < 12  # lossy, but the same pictures


def test_mp4_is_h264_or_a_clear_error(tmp_path: Path) -> None:
    """H.264 plays in every browser; where this OpenCV's FFmpeg has no H.264 encoder, .mp4 is refused up front
    (never the mp4v fallback, which no browser plays)."""
    works, _ = probe_codec(".mp4")
    if works:
        assert check_video_output(tmp_path / "x.mp4") == "avc1"
        return
    with pytest.raises(ValueError) as err:
        check_video_output(tmp_path / "x.mp4")
    msg = str(err.value)
    assert f"cannot write {tmp_path / 'x.mp4'}" in msg and "cannot encode avc1 into .mp4" in msg
    assert ".webm plays in a browser" in msg


def test_frames_of_another_size_are_refused(tmp_path: Path) -> None:
    image = cv2.imread(str(FRAMES[0]))
    with AnnotatedVideoWriter(tmp_path / "x.webm", fps=25.0) as writer:
        writer.write(image)
        with pytest.raises(ValueError, match="expected frames of 640x480.*got 320x240"):
            writer.write(cv2.resize(image, (320, 240)))
    assert len(_read_back(tmp_path / "x.webm")[0]) == 1
