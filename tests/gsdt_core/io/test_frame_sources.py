"""Frame sources over a real MOT17 sequence folder, an image folder and a video written here."""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from clips import damage_frame, write_mjpeg_avi
from media_server import MediaServer
from rtsp_server import RtspServer

from gsdt_core.io.seqinfo import SequenceInfo, read_seqinfo, write_seqinfo
from gsdt_core.io.sources import (
    ImageFilesSource,
    ImageFolderSource,
    LiveSource,
    MotSequenceSource,
    SourceKind,
    SourceOpenError,
    StridedSource,
    VideoFileSource,
    open_source,
    source_kind,
)

DATA = Path(__file__).resolve().parents[2] / "data"
MOT17_05 = DATA / "MOT17-05-FRCNN"


def _copy_sequence(tmp_path: Path) -> Path:
    target = tmp_path / "MOT17-05-FRCNN"
    shutil.copytree(MOT17_05, target)
    for path in target.rglob("*"):
        path.chmod(0o755 if path.is_dir() else 0o644)
    return target


def test_mot_sequence_folder_yields_every_frame_with_its_seqinfo() -> None:
    source = open_source(MOT17_05)
    assert isinstance(source, MotSequenceSource)
    assert source.name == "MOT17-05-FRCNN"
    assert source.fps == 14.0
    assert source.num_frames == 6
    with source:
        frames = list(source)
    assert [index for index, _ in frames] == [1, 2, 3, 4, 5, 6]
    for index, image in frames:
        assert image.shape == (480, 640, 3) and image.dtype == np.uint8
        assert np.array_equal(image, cv2.imread(str(MOT17_05 / "img1" / f"{index:06d}.jpg")))
    assert not np.array_equal(frames[0][1], frames[5][1])


def test_seqinfo_fields() -> None:
    info = read_seqinfo(MOT17_05)
    assert info == SequenceInfo(
        name="MOT17-05-FRCNN", im_dir="img1", frame_rate=14.0, seq_length=6, im_width=640, im_height=480, im_ext=".jpg"
    )


def test_seqinfo_round_trip(tmp_path: Path) -> None:
    info = SequenceInfo(name="clip", im_dir="frames", frame_rate=12.5, seq_length=3, im_width=64, im_height=48)
    write_seqinfo(tmp_path, info)
    assert read_seqinfo(tmp_path / "seqinfo.ini") == info


def test_seqinfo_with_bad_number_is_rejected(tmp_path: Path) -> None:
    (tmp_path / "seqinfo.ini").write_text("[Sequence]\nname=x\nseqLength=six\n")
    with pytest.raises(ValueError, match="seqLength"):
        read_seqinfo(tmp_path)
    (tmp_path / "seqinfo.ini").write_text("[Other]\nname=x\n")
    with pytest.raises(ValueError, match=r"\[Sequence\]"):
        read_seqinfo(tmp_path)


def test_sequence_with_a_missing_frame_names_it(tmp_path: Path) -> None:
    folder = _copy_sequence(tmp_path)
    (folder / "img1" / "000003.jpg").unlink()
    with pytest.raises(FileNotFoundError, match="000003.jpg"):
        open_source(folder)


def test_sequence_without_image_folder_is_rejected(tmp_path: Path) -> None:
    folder = _copy_sequence(tmp_path)
    shutil.rmtree(folder / "img1")
    with pytest.raises(FileNotFoundError, match="img1"):
        MotSequenceSource(folder)


def test_sequence_image_size_must_match_seqinfo(tmp_path: Path) -> None:
    folder = _copy_sequence(tmp_path)
    ini = folder / "seqinfo.ini"
    ini.write_text(ini.read_text().replace("imWidth=640", "imWidth=1920"))
    with open_source(folder) as source, pytest.raises(ValueError, match="1920x480"):
        list(source)


def test_sequence_without_seq_length_lists_its_images(tmp_path: Path) -> None:
    folder = _copy_sequence(tmp_path)
    ini = folder / "seqinfo.ini"
    ini.write_text(ini.read_text().replace("seqLength=6\n", "").replace("frameRate=14\n", ""))
    source = open_source(folder)
    assert source.num_frames == 6 and source.fps is None
    assert [index for index, _ in source] == [1, 2, 3, 4, 5, 6]


def test_image_folder_in_natural_order(tmp_path: Path) -> None:
    images = {}
    for name, value in (("frame10.png", 200), ("frame2.bmp", 100), ("frame1.jpg", 50)):
        image = np.full((48, 64, 3), value, dtype=np.uint8)
        image[:, :8] = (255, 0, 0)  # a blue band keeps BGR order checkable
        assert cv2.imwrite(str(tmp_path / name), image)
        images[name] = image
    gray = np.tile(np.arange(64, dtype=np.uint8), (48, 1))
    assert cv2.imwrite(str(tmp_path / "frame3.png"), gray)
    (tmp_path / "notes.txt").write_text("not an image")

    source = open_source(tmp_path)
    assert isinstance(source, ImageFolderSource)
    assert source.num_frames == 4 and source.fps is None and source.name == tmp_path.name
    frames = list(source)
    assert [index for index, _ in frames] == [1, 2, 3, 4]
    assert [f.name for f in source.files] == ["frame1.jpg", "frame2.bmp", "frame3.png", "frame10.png"]
    assert np.array_equal(frames[1][1], images["frame2.bmp"])  # lossless formats decode exactly
    assert np.array_equal(frames[3][1], images["frame10.png"])
    jpeg = frames[0][1].astype(int)  # jpeg is lossy: compare the flat area and the band's mean colour
    assert np.abs(jpeg[:, 16:] - 50).max() <= 4
    assert np.abs(jpeg[:, :6].reshape(-1, 3).mean(axis=0) - (255, 0, 0)).max() < 12
    assert frames[2][1].shape == (48, 64, 3) and np.array_equal(frames[2][1][:, :, 1], gray)
    assert all(image.dtype == np.uint8 for _, image in frames)


def test_image_folder_without_images_is_rejected(tmp_path: Path) -> None:
    (tmp_path / "readme.txt").write_text("nothing here")
    with pytest.raises(ValueError, match="jpg"):
        open_source(tmp_path)


def test_unreadable_image_is_named(tmp_path: Path) -> None:
    (tmp_path / "000001.jpg").write_text("this is not a jpeg")
    source = ImageFolderSource(tmp_path)
    with pytest.raises(ValueError, match="000001.jpg"):
        list(source)


@pytest.mark.parametrize("kind", ["sequence", "folder"])
def test_an_image_that_cannot_be_decoded_is_skipped_where_the_caller_says(tmp_path: Path, kind: str) -> None:
    """A frame cut off in its header (what a recorder stopped mid-write leaves; one cut later decodes, the rest of
    it grey) of a sequence or a folder: the caller told of it (its number, its path, why), the frames after it
    with their own numbers; with a stride too. Without the callback it still raises at its frame."""
    sequence = _copy_sequence(tmp_path)
    folder = sequence / "img1"
    broken = folder / "000003.jpg"
    broken.write_bytes(broken.read_bytes()[:300])
    told: list[tuple[int, Path, str]] = []
    source = open_source(sequence if kind == "sequence" else folder,
                         on_unreadable=lambda index, path, why: told.append((index, path, why)))
    assert isinstance(source, MotSequenceSource if kind == "sequence" else ImageFolderSource)
    total = source.num_frames
    assert total is not None and total > 5
    assert [index for index, _ in source] == [i for i in range(1, total + 1) if i != 3]
    assert [(index, path) for index, path, _ in told] == [(3, broken)] and "decode" in told[0][2]
    assert [index for index, _ in StridedSource(source, 2)] == [i for i in range(1, total + 1, 2) if i != 3]
    with pytest.raises(ValueError, match="000003.jpg"):
        list(open_source(sequence if kind == "sequence" else folder))


def test_image_files_by_pattern_or_list_are_one_sequence(tmp_path: Path) -> None:
    """A glob pattern where no such path is: the images it matches, in natural order (frame2 before frame10), named
    after their folder; a list: its files in the order given. The same pixels as the folder's."""
    folder = tmp_path / "cam"
    folder.mkdir()
    for k in (1, 2, 10):
        cv2.imwrite(str(folder / f"frame{k}.png"), np.full((8, 8, 3), k, np.uint8))
    (folder / "notes.txt").write_text("not an image")
    pattern = str(folder / "frame*")
    assert source_kind(pattern) is SourceKind.IMAGE_FILES
    source = open_source(pattern)
    assert isinstance(source, ImageFilesSource) and source.name == "cam" and source.num_frames == 3
    assert [int(image[0, 0, 0]) for _, image in source] == [1, 2, 10]
    listed = open_source([folder / "frame10.png", str(folder / "frame1.png")])
    assert source_kind([folder / "frame10.png"]) is SourceKind.IMAGE_FILES
    assert [(i, int(image[0, 0, 0])) for i, image in listed] == [(1, 10), (2, 1)]
    whole = [image for _, image in open_source(folder)]
    assert all(np.array_equal(a, b) for (_, a), b in zip(open_source(pattern), whole, strict=True))
    with pytest.raises(FileNotFoundError, match=r"matching the pattern .*nothing\*\.jpg, found none"):
        open_source(str(folder / "nothing*.jpg"))
    with pytest.raises(ValueError, match="notes.txt"):
        open_source([folder / "frame1.png", folder / "notes.txt"])
    with pytest.raises(FileNotFoundError, match="gone.png"):
        open_source([folder / "gone.png"])


def _damaged_avi(tmp_path: Path, damaged: int) -> tuple[Path, Path]:
    """A Motion-JPEG AVI of 30 real frames, and a copy whose frame ``damaged`` cannot be decoded."""
    whole = write_mjpeg_avi(tmp_path / "clip.avi", frames=30, fps=14.0)
    return whole, damage_frame(whole, damaged, tmp_path / "damaged.avi")


def test_a_video_goes_on_past_damaged_data_its_frames_keep_their_numbers(tmp_path: Path) -> None:
    """Frame 12's data zeroed: reading does not stop there (it once ended the video, silently, at frame 11); frame
    12 is told as lost, every other frame comes with its own number and the undamaged file's pixels; with a stride
    the loss is told only if it is a frame the stride reads. Without the callback, ValueError at frame 12."""
    whole, damaged = _damaged_avi(tmp_path, 12)
    expected = dict(VideoFileSource(whole))
    assert sorted(expected) == list(range(1, 31))
    told: list[int] = []
    source = VideoFileSource(damaged, on_unreadable=lambda index, path, why: told.append(index))
    got = dict(source)
    assert told == [12] and sorted(got) == [i for i in range(1, 31) if i != 12]
    assert all(np.array_equal(got[i], expected[i]) for i in got)
    assert source.last_frame == source.num_frames == 30
    told.clear()
    assert [i for i, _ in source.frames(3)] == list(range(1, 31, 3)) and told == []  # 12 is not one of them
    assert [i for i, _ in source.frames(11)] == [1, 23] and told == [12]
    with pytest.raises(ValueError, match=r"damaged.avi: frame 12 could not be decoded"):
        list(VideoFileSource(damaged))


def test_a_cut_off_video_ends_where_its_data_does_and_says_how_far(tmp_path: Path) -> None:
    whole, _ = _damaged_avi(tmp_path, 1)
    data = whole.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    source = VideoFileSource(cut)
    frames = [i for i, _ in source]
    assert source.num_frames == 30 and frames == list(range(1, len(frames) + 1)) and 5 < len(frames) < 25
    assert source.last_frame == len(frames)


def _write_video(path: Path, num_frames: int, fps: float) -> list[np.ndarray]:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (64, 48))
    assert writer.isOpened()
    frames = []
    for k in range(num_frames):
        image = np.zeros((48, 64, 3), dtype=np.uint8)
        image[:, :, 0] = 20 + 25 * k  # blue ramps up over time
        image[:, :, 2] = 220 - 25 * k  # red ramps down
        writer.write(image)
        frames.append(image)
    writer.release()
    return frames


def test_video_file_yields_its_frames(tmp_path: Path) -> None:
    path = tmp_path / "clip.mp4"
    written = _write_video(path, num_frames=8, fps=10.0)
    source = open_source(path)
    assert isinstance(source, VideoFileSource)
    assert source.name == "clip" and source.fps == pytest.approx(10.0) and source.num_frames == 8
    frames = list(source)
    assert [index for index, _ in frames] == list(range(1, 9))
    for (_, image), original in zip(frames, written, strict=True):
        assert image.shape == (48, 64, 3) and image.dtype == np.uint8
        # mp4v is lossy: compare the mean of each channel
        assert np.abs(image.reshape(-1, 3).mean(axis=0) - original.reshape(-1, 3).mean(axis=0)).max() < 8
    again = [index for index, _ in source]  # a second pass starts from the first frame again
    assert again == list(range(1, 9))
    source.close()
    source.close()
    with pytest.raises(ValueError, match="closed"):
        list(source)


def test_file_that_is_not_a_video_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "clip.mp4"
    path.write_bytes(b"\x00 definitely not a video " * 40)
    with pytest.raises(ValueError, match="clip.mp4"):
        open_source(path)


def test_missing_path_is_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nowhere"):
        open_source(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="nowhere.mp4"):
        VideoFileSource(tmp_path / "nowhere.mp4")


# ---------------------------------------------------------------------------------------------------------------
# Live sources: stream URLs served for real on 127.0.0.1, and cameras.

SERVICE_TUD = DATA / "service" / "TUD-Stadtmitte" / "img1"


def _tud_frames() -> list[Path]:
    return sorted(SERVICE_TUD.glob("*.jpg"))


def _write_mjpg_avi(path: Path, frames: list[Path]) -> list[np.ndarray]:
    """A real Motion-JPEG AVI of the TUD frames (MJPG: every OpenCV build writes and reads it)."""
    images = [cv2.imread(str(f)) for f in frames]
    h, w = images[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, (w, h))
    assert writer.isOpened()
    for image in images:
        writer.write(image)
    writer.release()
    return images


@pytest.mark.parametrize(
    ("text", "kind"),
    [
        ("rtsp://127.0.0.1:8554/cam", SourceKind.STREAM),
        ("RTSP://user:pw@10.0.0.2/live", SourceKind.STREAM),
        ("rtsps://host/x", SourceKind.STREAM),
        ("rtmp://host/app/key", SourceKind.STREAM),
        ("http://127.0.0.1:8000/video.mjpg", SourceKind.STREAM),
        ("https://example.org/clip.webm", SourceKind.STREAM),
        ("0", SourceKind.CAMERA),
        ("7", SourceKind.CAMERA),
        (str(MOT17_05), SourceKind.MOT_SEQUENCE),
        (str(SERVICE_TUD), SourceKind.IMAGE_FOLDER),
    ],
)
def test_source_kind_tells_urls_cameras_and_paths_apart(text: str, kind: SourceKind) -> None:
    assert source_kind(text) is kind
    assert kind.live == (kind in (SourceKind.STREAM, SourceKind.CAMERA))


def test_source_kind_of_a_video_file_and_of_other_schemes(tmp_path: Path) -> None:
    _write_mjpg_avi(tmp_path / "clip.avi", _tud_frames()[:2])
    assert source_kind(str(tmp_path / "clip.avi")) is SourceKind.VIDEO_FILE
    with pytest.raises(ValueError, match=r"rtsp://.*got 'ftp://host/x.mp4'"):
        source_kind("ftp://host/x.mp4")
    with pytest.raises(FileNotFoundError, match="camera index"):
        source_kind(str(tmp_path / "nothing.mp4"))


def test_http_video_reads_the_frames_of_the_file(tmp_path: Path) -> None:
    files = _tud_frames()
    _write_mjpg_avi(tmp_path / "clip.avi", files)
    with VideoFileSource(tmp_path / "clip.avi") as local:
        expected = list(local)
    with MediaServer(tmp_path, [f.read_bytes() for f in files]) as server:
        url = server.url("clip.avi")
        source = open_source(url)
        assert isinstance(source, LiveSource) and source.live and source.kind is SourceKind.STREAM
        assert source.name == "clip" and source.num_frames is None and source.fps == pytest.approx(25.0)
        with source:
            got = list(source)
            with pytest.raises(ValueError, match="read once"):
                list(source)
    assert [i for i, _ in got] == list(range(1, len(files) + 1))
    for (_, image), (_, want) in zip(got, expected, strict=True):
        assert np.array_equal(image, want)


def test_live_mjpeg_stream_gives_frames_until_closed(tmp_path: Path) -> None:
    jpegs = [f.read_bytes() for f in _tud_frames()]
    with MediaServer(tmp_path, jpegs) as server, open_source(server.live_url) as source:
        assert source.live and source.name == "live"
        frames = []
        for index, image in source:
            frames.append(index)
            assert image.shape == (480, 640, 3)
            if index == 2 * len(jpegs):  # past the end of the frame list: the stream goes on
                break
    assert frames == list(range(1, 2 * len(jpegs) + 1))


@pytest.mark.parametrize("latest_only", [False, True], ids=["every-frame", "latest-only"])
def test_a_stream_that_drops_is_opened_again_and_its_frame_numbers_go_on(tmp_path: Path, latest_only: bool) -> None:
    """An MJPEG camera that drops its connection every 8 frames, with reconnect_s: the frames go on across the
    drops, numbered on (every frame: 1..30 in order; latest-only: rising), each drop and return told; when the camera
    stays off (503 from the 4th connection on), the source ends after reconnect_s. Without reconnect_s the first
    drop ends it, as before."""
    jpegs = [f.read_bytes() for f in _tud_frames()]
    told: list[str] = []
    with MediaServer(tmp_path, jpegs, fps=50.0) as server:
        url = server.live_url + "?frames=8&connections=3"
        with open_source(url, reconnect_s=1.5, latest_only=latest_only, on_reconnect=told.append) as source:
            assert isinstance(source, LiveSource)
            start = time.monotonic()
            got = [index for index, _ in source]
            ended_after = time.monotonic() - start
            reconnects = source.reconnects
    assert reconnects == 2, told
    if latest_only:
        assert got[0] == 1 and all(b > a for a, b in zip(got, got[1:], strict=False)) and got[-1] == 24, got
    else:
        assert got == list(range(1, 25)), got
    assert sum("reconnecting, for up to 1.5 s" in line for line in told) == 3, told
    assert [line.split("reconnected after")[1].split("frames go on from ")[1] for line in told
            if "reconnected after" in line] == ["9", "17"], told
    assert "the source has ended" in told[-1] and "live.mjpg" in told[-1] and ended_after < 15, told
    with MediaServer(tmp_path, jpegs, fps=50.0) as server, \
            open_source(server.live_url + "?frames=8", on_reconnect=told.append) as plain:
        assert [index for index, _ in plain] == list(range(1, 9))
    with pytest.raises(ValueError, match="reconnect_s"):
        LiveSource("http://127.0.0.1:1/x", reconnect_s=-1)


def test_unreachable_stream_names_it_and_what_was_tried() -> None:
    start = time.perf_counter()
    with pytest.raises(SourceOpenError) as err:
        open_source("rtsp://viewer:secret@127.0.0.1:1/x", open_timeout_s=3.0)
    msg = str(err.value)
    assert "rtsp://***@127.0.0.1:1/x" in msg and "secret" not in msg
    assert "FFmpeg backend" in msg and "Connection refused" in msg
    assert time.perf_counter() - start < 5.0


def test_http_url_without_a_video_is_refused(tmp_path: Path) -> None:
    with MediaServer(tmp_path, []) as server:
        url = server.url("missing.avi")
        with pytest.raises(SourceOpenError, match=re.escape(url)):
            open_source(url, open_timeout_s=3.0)


def test_missing_camera_names_the_index_and_the_device() -> None:
    if Path("/dev/video7").exists():
        pytest.skip("this machine has a /dev/video7")
    with pytest.raises(SourceOpenError) as err:
        open_source("7")
    msg = str(err.value)
    assert msg.startswith("could not open camera 7: tried cv2.VideoCapture(7)")
    assert "/dev/video7: no such device" in msg


def test_rtsp_stream_gives_the_frames_sent(tmp_path: Path) -> None:
    """A real RTSP session (DESCRIBE, SETUP over TCP after a 461 for UDP, PLAY) with JPEG over RTP (RFC 2435)."""
    images = [cv2.imread(str(f)) for f in _tud_frames()]
    jpegs = [cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes() for image in images]
    sent = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in jpegs]
    with RtspServer(jpegs) as server, open_source(server.url, open_timeout_s=5.0) as source:
        assert isinstance(source, LiveSource) and source.kind is SourceKind.STREAM and source.name == "live"
        got = []
        for index, image in source:
            got.append((index, image))
            if index == len(jpegs) + 2:
                break
    assert [i for i, _ in got] == list(range(1, len(jpegs) + 3))
    for k, (_, image) in enumerate(got):  # FFmpeg's JPEG decoder, not libjpeg: equal to within rounding
        assert image.shape == (480, 640, 3)
        assert np.abs(image.astype(np.float64) - sent[k % len(sent)]).mean() < 2.0


def test_latest_only_skips_the_frames_that_came_while_the_consumer_was_busy(tmp_path: Path) -> None:
    jpegs = [f.read_bytes() for f in _tud_frames()]
    with MediaServer(tmp_path, jpegs, fps=25.0) as server:
        with open_source(server.live_url, latest_only=True) as source:
            assert isinstance(source, LiveSource) and source.latest_only
            got = []
            for index, image in source:
                got.append(index)
                assert image.shape == (480, 640, 3)
                if len(got) == 5:
                    break
                time.sleep(0.3)  # a slow tracker: ~7 frames arrive meanwhile at 25 frames/s
            skipped = source.skipped
        assert got[0] == 1 and all(b > a for a, b in zip(got, got[1:], strict=False))
        assert got[-1] - got[0] >= 12 and skipped >= 8  # gaps: frames were skipped, not queued
        with open_source(server.live_url) as source:  # by default every frame, in order
            every = []
            for index, _ in source:
                every.append(index)
                if len(every) == 3:
                    break
                time.sleep(0.3)
        assert every == [1, 2, 3]


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_a_stride_gives_every_nth_frame_of_each_kind_with_its_own_number(tmp_path: Path, stride: int) -> None:
    video = tmp_path / "clip.mp4"
    _write_video(video, num_frames=8, fps=10.0)
    folder = tmp_path / "images"
    folder.mkdir()
    for k, path in enumerate(_tud_frames()[:7], start=1):
        shutil.copy(path, folder / f"{k}.jpg")
    for source in (MotSequenceSource(MOT17_05), ImageFolderSource(folder, fps=14.0), VideoFileSource(video)):
        everything = list(source)
        strided = StridedSource(source, stride)
        got = list(strided)
        assert [i for i, _ in got] == list(range(1, len(everything) + 1, stride)), source
        for (index, image), (_, same) in zip(got, everything[::stride], strict=True):
            assert np.array_equal(image, same), (source, index)  # the frame itself, not a neighbour
        assert strided.num_frames == len(got) and strided.fps == pytest.approx(source.fps / stride)  # type: ignore
        assert strided.name == source.name
        strided.close()


def test_a_stride_is_refused_below_1_and_for_a_live_source(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least 1, got 0"):
        StridedSource(MotSequenceSource(MOT17_05), 0)
    jpegs = [f.read_bytes() for f in _tud_frames()]
    with MediaServer(tmp_path, jpegs) as server, open_source(server.live_url) as source:
        with pytest.raises(ValueError, match="stride is for files, folders and sequences.*realtime"):
            StridedSource(source, 2)
