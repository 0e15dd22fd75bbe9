"""``gsdt stream`` against a live server writes the rows ``gsdt track`` writes; ``gsdt serve`` serves."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect as ws_connect

from gsdt_core.precision import DEFAULT_PRECISION_MODE
from service.cli import main
from service.engine import load_engine
from service.settings import Settings

from service_helpers import TUD, LiveServer, foreground_sigint, stop_after_frames

REPO = Path(__file__).resolve().parents[3]
SAMPLE = REPO / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179"  # the bundled clip: 39 frames, 640x480


@pytest.fixture(scope="module")
def tracked(weights: Path, tmp_path_factory: pytest.TempPathFactory) -> str:
    """The rows of ``gsdt track`` on the test sequence."""
    out = tmp_path_factory.mktemp("track") / "track.txt"
    assert main(["track", str(TUD), "-o", str(out), "--weights", str(weights), "--quiet"]) == 0
    text = out.read_text()
    assert len(text.splitlines()) > 8
    return text


@pytest.fixture(scope="module")
def loaded_server(weights: Path) -> LiveServer:
    """A server at its default settings, loaded as ``gsdt serve`` loads it (default precision, warm-up)."""
    settings = Settings(weights=str(weights))
    assert settings.precision == DEFAULT_PRECISION_MODE
    with LiveServer(settings, load_engine(settings)) as live:
        yield live


@pytest.fixture(scope="module")
def sample_tracked(weights: Path, tmp_path_factory: pytest.TempPathFactory) -> str:
    """The rows of ``gsdt track`` (default precision) on the bundled sample clip."""
    out = tmp_path_factory.mktemp("track") / "sample.txt"
    assert main(["track", str(SAMPLE), "-o", str(out), "--weights", str(weights), "--quiet"]) == 0
    text = out.read_text()
    assert len(text.splitlines()) > 39  # tracks in most frames: the comparison below is not void
    return text


def test_track_and_serve_share_the_default_precision() -> None:
    import argparse

    from service.commands.track import add_parser

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    args = parser.parse_args(["track", "x"])
    assert args.precision == Settings().precision == DEFAULT_PRECISION_MODE


COUNTERS = ["--line", "west=160,0,160,480", "--line", "east=420,480,420,0",
            "--zone", "lower-left=0,200,300,200,300,480,0,480"]


def _totals(err: str, command: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith(f"gsdt {command}: ") and " entered, " in line]


def test_track_and_stream_count_the_same(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--line`` / ``--zone`` with the bundled model on its clip (people walking across): ``gsdt track`` prints
    each counter's totals and writes them in every JSON line; ``gsdt stream`` to a default server prints the same
    totals (the same rows, so the same crossings)."""
    jsonl = tmp_path / "track.jsonl"
    assert main(["track", str(SAMPLE), "-o", str(tmp_path / "track.txt"), "--quiet", "--save-json", str(jsonl),
                 *COUNTERS]) == 0
    tracked = _totals(capsys.readouterr().err, "track")
    assert [t.split(":")[1] for t in tracked] == [" line west", " line east", " zone lower-left"]
    last = json.loads(jsonl.read_text().splitlines()[-1])
    assert [f"gsdt track: {c['kind']} {c['name']}: {c['entered']} entered, {c['exited']} exited"
            + (f", {c['inside']} inside in the last frame" if c["inside"] is not None else "")
            for c in last["counts"]] == tracked
    events = [e for line in jsonl.read_text().splitlines() for e in json.loads(line)["count_events"]]
    assert len(events) == sum(c["entered"] + c["exited"] for c in last["counts"]) >= 2, last["counts"]
    with LiveServer(Settings(), load_engine(Settings())) as bundled:
        assert main(["stream", str(SAMPLE), "--url", bundled.url, "-o", str(tmp_path / "stream.txt"),
                     "--no-progress", "--save-json", *COUNTERS]) == 0
    streamed = _totals(capsys.readouterr().err, "stream")
    assert [t.replace("gsdt stream:", "gsdt track:") for t in streamed] == tracked
    assert (tmp_path / "stream.txt").read_bytes() == (tmp_path / "track.txt").read_bytes()
    assert (tmp_path / "stream.jsonl").read_bytes() == jsonl.read_bytes()  # the same lines, counts included


def test_bad_counters_are_refused_before_the_source_is_opened(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = ["-o", str(tmp_path / "out.txt")]
    for command, extra in (("track", out), ("stream", [*out, "--url", "http://127.0.0.1:9"])):
        assert main([command, "no-such-source", *extra, "--line", "door=1,2,3,4,5"]) == 2
        assert "--line 'door=1,2,3,4,5': expected pairs of coordinates x,y, got 5 numbers" in capsys.readouterr().err
        assert main([command, "no-such-source", *extra, "--zone", "z=0,0,1,1,2,2"]) == 2
        assert "zone 'z': its points enclose no area" in capsys.readouterr().err


@pytest.mark.parametrize("extra", [[], ["--ws"]], ids=["rest-raw", "ws-raw"])
def test_stream_of_the_sample_clip_is_byte_identical_to_track(
    loaded_server: LiveServer, sample_tracked: str, tmp_path: Path, extra: list[str],
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Raw frames of the bundled clip through a default server, over REST and over a WebSocket: the very bytes
    ``gsdt track`` writes at its (the same) default precision."""
    out = tmp_path / "stream.txt"
    code = main(["stream", str(SAMPLE), "--url", loaded_server.url, "-o", str(out), "--no-progress", *extra])
    assert code == 0, capsys.readouterr().err
    assert out.read_bytes() == sample_tracked.encode()


@pytest.mark.parametrize("extra", [[], ["--ws"]], ids=["rest", "ws"])
def test_frames_that_cannot_be_decoded_are_skipped_as_track_skips_them(
    loaded_server: LiveServer, weights: Path, tmp_path: Path, extra: list[str],
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Frames 5 and 9 of the clip broken (empty; cut off in the header): gsdt stream skips them as gsdt track does,
    says so, and writes gsdt track's rows to the byte, the frames after them under their own numbers (the session
    itself takes its frames without gaps)."""
    sequence = tmp_path / "seq"
    shutil.copytree(SAMPLE, sequence)
    (sequence / "img1" / "000005.jpg").write_bytes(b"")
    ninth = sequence / "img1" / "000009.jpg"
    ninth.write_bytes(ninth.read_bytes()[:300])
    tracked, streamed = tmp_path / "track.txt", tmp_path / "stream.txt"
    assert main(["track", str(sequence), "-o", str(tracked), "--weights", str(weights), "--quiet"]) == 0
    capsys.readouterr()
    code = main(["stream", str(sequence), "--url", loaded_server.url, "-o", str(streamed), "--no-progress",
                 "--save-json", *extra])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "gsdt stream: warning: frame 5 (000005.jpg) skipped" in err and "frame 9 (000009.jpg) skipped" in err
    assert "37 frames tracked" in err and "; 2 frames that could not be decoded skipped" in err, err
    assert streamed.read_bytes() == tracked.read_bytes()
    assert {int(r.split(",")[0]) for r in tracked.read_text().splitlines()} & {5, 9} == set()
    lines = [json.loads(line) for line in streamed.with_suffix(".jsonl").read_text().splitlines()]
    assert [line["frame_index"] for line in lines] == [i for i in range(1, 40) if i not in (5, 9)]


def test_stream_of_a_camera_that_drops_reconnects_and_writes_the_rows_of_track(
    loaded_server: LiveServer, weights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    """An MJPEG camera (a real HTTP server) that drops after 8 frames and comes back once, sent to the service with
    ``--reconnect 1``: 16 frames, the drop said, the rows ``gsdt track --reconnect 1`` writes on the same camera
    to the byte; ``--realtime`` / ``--reconnect`` on a file are refused."""
    from media_server import MediaServer

    jpegs = [p.read_bytes() for p in sorted((SAMPLE / "img1").glob("*.jpg"))]
    tracked, streamed = tmp_path / "track.txt", tmp_path / "stream.txt"
    with MediaServer(tmp_path, jpegs, fps=50.0) as camera:
        url = camera.live_url + "?frames=8&connections=2"
        assert main(["track", url, "-o", str(tracked), "--weights", str(weights), "--quiet", "--reconnect", "1"]) == 0
    capsys.readouterr()
    with MediaServer(tmp_path, jpegs, fps=50.0) as camera:
        url = camera.live_url + "?frames=8&connections=2"
        code = main(["stream", url, "--url", loaded_server.url, "-o", str(streamed), "--no-progress", "--ws",
                     "--reconnect", "1"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "gsdt stream: " in err and "no frame after frame 8: reconnecting" in err and "frames go on from 9" in err
    assert "16 frames tracked" in err and "; reconnected 1 time (--reconnect)" in err, err
    assert streamed.read_bytes() == tracked.read_bytes()
    assert {int(r.split(",")[0]) for r in streamed.read_text().splitlines()} <= set(range(1, 17))
    for flag in ("--realtime", "--reconnect"):
        assert main(["stream", str(SAMPLE), "--url", loaded_server.url, "-o", str(tmp_path / "x.txt"), flag]) == 2
        assert f"{flag} is for streams and cameras" in capsys.readouterr().err


def test_stream_of_a_fast_camera_with_realtime_sends_the_newest_frames_under_their_own_numbers(
    loaded_server: LiveServer, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    """A 400 frames/s MJPEG camera that stops after 200 frames, sent with ``--realtime``: the session takes the
    newest frames one after another, and the rows and JSON lines carry the camera's own frame numbers, rising with
    gaps; the summary counts the frames skipped."""
    from media_server import MediaServer

    jpegs = [p.read_bytes() for p in sorted((SAMPLE / "img1").glob("*.jpg"))]
    out = tmp_path / "fast.txt"
    with MediaServer(tmp_path, jpegs, fps=400.0) as camera:
        code = main(["stream", camera.live_url + "?frames=200", "--url", loaded_server.url, "-o", str(out),
                     "--no-progress", "--realtime", "--save-json"])
    err = capsys.readouterr().err
    assert code == 0, err
    numbers = [json.loads(line)["frame_index"] for line in out.with_suffix(".jsonl").read_text().splitlines()]
    skipped = int(err.split(" stale frames skipped")[0].rsplit("; ", 1)[1])
    assert numbers[0] == 1 and all(b > a for a, b in zip(numbers, numbers[1:], strict=False)) and numbers[-1] <= 200
    assert skipped > 0 and len(numbers) + skipped == numbers[-1], (len(numbers), skipped, numbers[-1])
    assert f"{len(numbers)} frames tracked" in err, err
    assert {int(r.split(",")[0]) for r in out.read_text().splitlines()} <= set(numbers)


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_stream_of_a_live_camera_stops_on_ctrl_c_with_whole_rows_and_no_session_left(
    loaded_server: LiveServer, tmp_path: Path, stop: signal.Signals,
) -> None:
    """An endless MJPEG camera sent to the service by a real ``gsdt stream`` process: its rows readable as they
    come; SIGINT or SIGTERM ends it with exit 0, every row whole, and the session deleted."""
    from media_server import MediaServer

    jpegs = [p.read_bytes() for p in sorted((SAMPLE / "img1").glob("*.jpg"))]
    out = tmp_path / "live.txt"
    before = {s["session_id"] for s in httpx.get(f"{loaded_server.url}/v1/sessions").json()["sessions"]}
    with MediaServer(tmp_path, jpegs, fps=25.0) as camera:
        process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "stream", camera.live_url, "--url", loaded_server.url, "-o",
             str(out), "--no-progress"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
            preexec_fn=foreground_sigint,
        )
        _, err = stop_after_frames(process, out, 8, stop)
    assert process.returncode == 0, err
    assert "gsdt stream: stopped (Ctrl-C or SIGTERM) after" in err, err
    rows = [line.split(",") for line in out.read_text().splitlines()]
    assert len(rows) >= 8 and all(len(r) == 10 for r in rows)
    after = {s["session_id"] for s in httpx.get(f"{loaded_server.url}/v1/sessions").json()["sessions"]}
    assert after <= before, after - before


def test_stream_at_its_own_input_size_is_byte_identical_to_track_at_it(
    loaded_server: LiveServer, weights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    """``gsdt stream --input-size 512x384`` to a server at its default size: the session's own network input
    (SessionOptions.input_size) gives the very bytes of ``gsdt track --input-size 512x384``."""
    track_out, stream_out = tmp_path / "track.txt", tmp_path / "stream.txt"
    assert main(["track", str(SAMPLE), "-o", str(track_out), "--weights", str(weights), "--quiet",
                 "--input-size", "512x384"]) == 0
    code = main(["stream", str(SAMPLE), "--url", loaded_server.url, "-o", str(stream_out), "--no-progress",
                 "--input-size", "512x384"])
    assert code == 0, capsys.readouterr().err
    assert len(track_out.read_text().splitlines()) > 39
    assert stream_out.read_bytes() == track_out.read_bytes()


def test_stream_with_camera_motion_is_byte_identical_to_track_with_it(
    loaded_server: LiveServer, weights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    """``--camera-motion`` on a panning view of the clip (``make_camera_view``): ``gsdt stream`` (the session's
    ``camera_motion``) writes the very bytes of ``gsdt track --camera-motion``, and they are not the rows without
    it (the flag reached the tracker)."""
    from gsdt_core.training.subsequence import make_camera_view

    pan = make_camera_view(SAMPLE, 1, 20, tmp_path, "pan")
    outs = {name: tmp_path / f"{name}.txt" for name in ("track", "stream", "plain")}
    assert main(["track", str(pan), "-o", str(outs["track"]), "--weights", str(weights), "--quiet",
                 "--camera-motion"]) == 0
    assert main(["track", str(pan), "-o", str(outs["plain"]), "--weights", str(weights), "--quiet"]) == 0
    code = main(["stream", str(pan), "--url", loaded_server.url, "-o", str(outs["stream"]), "--no-progress",
                 "--camera-motion"])
    assert code == 0, capsys.readouterr().err
    assert len(outs["track"].read_text().splitlines()) > 20
    assert outs["stream"].read_bytes() == outs["track"].read_bytes()
    assert outs["plain"].read_bytes() != outs["track"].read_bytes()


def test_concurrent_streams_batched_together_write_the_rows_of_track(
    weights: Path, sample_tracked: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Three streams of the clip at once, on a server that batches up to 3 frames of distinct sessions into one
    forward pass (GSDT_MAX_BATCH, a GPU's default): each stream's rows are still exactly those of ``gsdt track``,
    so a frame's result does not depend on which other frames shared its batch."""
    import threading

    from service_helpers import metrics

    settings = Settings(weights=str(weights), max_batch=3, max_batch_wait_ms=50.0)
    outs = [tmp_path / f"stream{i}.txt" for i in range(3)]
    codes: list[int] = []
    with LiveServer(settings, load_engine(settings)) as live:
        def one(out: Path, ws: bool) -> None:
            codes.append(main(["stream", str(SAMPLE), "--url", live.url, "-o", str(out), "--no-progress",
                               *(["--ws"] if ws else [])]))

        threads = [threading.Thread(target=one, args=(out, i % 2 == 1)) for i, out in enumerate(outs)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(600)
        batches = metrics(live.url)
    assert codes == [0, 0, 0], capsys.readouterr().err
    for out in outs:
        assert out.read_bytes() == sample_tracked.encode()
    # frames of different streams did share forward passes (else the comparison says nothing about batching)
    assert batches["gsdt_batch_size_sum"] > batches["gsdt_batch_size_count"], batches


@pytest.mark.parametrize(
    "extra",
    [[], ["--ws"], ["--ws", "--encoding", "png", "--window", "3"], ["--encoding", "png"]],
    ids=["rest-raw", "ws-raw", "ws-png", "rest-png"],
)
def test_stream_writes_the_same_rows_as_track(
    loaded_server: LiveServer, tracked: str, tmp_path: Path, extra: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "stream.txt"
    code = main(["stream", str(TUD), "--url", loaded_server.url, "-o", str(out), "--no-progress", *extra])
    assert code == 0, capsys.readouterr().err
    assert out.read_text() == tracked
    assert "8 frames tracked" in capsys.readouterr().err
    assert httpx.get(f"{loaded_server.url}/v1/sessions").json()["sessions"] == []  # deleted at the end


def test_stream_over_a_websocket_is_lossless_with_a_window_beyond_the_servers_queue(
    weights: Path, tracked: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A file goes over the WebSocket with on_full=wait: with 4 frames in flight and a server queue of 1, the
    drop-oldest default would drop frames; every frame is tracked and the rows are those of ``gsdt track``."""
    out = tmp_path / "stream.txt"
    settings = Settings(weights=str(weights), ws_queue_size=1)  # loaded as gsdt serve loads it (its precision)
    with LiveServer(settings, load_engine(settings)) as live:
        args = ["stream", str(TUD), "--url", live.url, "-o", str(out), "--no-progress", "--ws", "--window", "4"]
        assert main(args) == 0, capsys.readouterr().err
    err = capsys.readouterr().err
    assert "dropped" not in err
    assert out.read_text() == tracked


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_ready(proc: subprocess.Popen[str], port: int, deadline_s: float = 180.0) -> str:
    """The URL of the ``gsdt serve`` process ``proc`` once ``/readyz`` says ready; fails with its output if it
    exits first, or at the deadline."""
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + deadline_s
    while True:
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        try:
            if httpx.get(f"{url}/readyz", timeout=5).status_code == 200:
                return url
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, "gsdt serve did not become ready"
        time.sleep(0.2)


def test_stream_says_clearly_when_there_is_no_server(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port = _free_port()
    code = main(["stream", str(TUD), "--url", f"http://127.0.0.1:{port}", "-o", str(tmp_path / "x.txt"),
                 "--no-progress"])
    err = capsys.readouterr().err
    assert code == 3 and "cannot reach the tracking service" in err and "gsdt serve" in err


def test_stream_says_clearly_when_refused(
    make_server: object, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    live: LiveServer = make_server(api_keys="secret")  # type: ignore[operator]
    args = ["stream", str(TUD), "--url", live.url, "-o", str(tmp_path / "x.txt"), "--no-progress"]
    assert main(args) == 4
    assert "401 unauthorized" in capsys.readouterr().err
    assert main([*args, "--api-key", "secret", "--ws"]) == 0


def test_stream_says_clearly_when_the_server_goes_away(
    make_server: object, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    live: LiveServer = make_server()  # type: ignore[operator]
    out = tmp_path / "x.txt"
    # 200 frames (the clip's 8 over and over): the small test model tracks 8 in about the time the server takes to
    # stop, so that with the clip alone the stream could end normally before the server went away
    frames = tmp_path / "frames"
    frames.mkdir()
    clip = sorted((TUD / "img1").glob("*.jpg"))
    for i in range(200):
        (frames / f"{i + 1:06d}.jpg").symlink_to(clip[i % len(clip)])
    args = ["stream", str(frames), "--url", live.url, "-o", str(out), "--no-progress", "--ws", "--timeout", "30"]
    import threading

    from service_helpers import metrics, wait_for

    def stop_after_first_frame() -> None:
        wait_for(lambda: metrics(live.url)['gsdt_frames_total{transport="ws"}'] >= 1, "a first frame")
        live.server.should_exit = True

    stopper = threading.Thread(target=stop_after_first_frame)
    stopper.start()
    code = main(args)
    stopper.join()
    err = capsys.readouterr().err
    assert code == 3 and "the server went away after" in err and "rows so far are in" in err, err


def _serve(weights: Path, *flags: str, **env: str) -> tuple[subprocess.Popen[str], int]:
    """A real ``gsdt serve`` process on a free loopback port (the test model, one torch thread, ``env`` on top of
    the environment), its output piped; and the port."""
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port), *flags],
        cwd=REPO, env={**os.environ, "GSDT_WEIGHTS": str(weights), "GSDT_TORCH_THREADS": "1", **env},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    return proc, port


def test_serve_command_runs_the_service(weights: Path, tud_jpegs: list[bytes]) -> None:
    proc, port = _serve(weights, GSDT_MAX_SESSIONS="3", GSDT_LOG_LEVEL="warning")
    try:
        url = _wait_ready(proc, port)
        sessions = httpx.get(f"{url}/v1/sessions").json()
        assert sessions["max_sessions"] == 3
        sid = httpx.post(f"{url}/v1/sessions").json()["session_id"]
        frame = httpx.post(f"{url}/v1/sessions/{sid}/frames", content=tud_jpegs[0],
                           headers={"Content-Type": "image/jpeg"})
        assert frame.status_code == 200 and frame.json()["frame_index"] == 1
    finally:
        proc.send_signal(signal.SIGTERM)  # what a container runtime sends
        try:
            code = proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert code == 0


def test_sigterm_drains_a_websocket_stream_before_gsdt_serve_exits(weights: Path, tud_jpegs: list[bytes]) -> None:
    proc, port = _serve(weights, GSDT_WARMUP="false", GSDT_LOG_LEVEL="warning")
    try:
        url = _wait_ready(proc, port)
        sid = httpx.post(f"{url}/v1/sessions").json()["session_id"]
        with ws_connect(f"ws://127.0.0.1:{port}/v1/sessions/{sid}/stream?on_full=wait") as ws:
            for jpeg in tud_jpegs[:6]:
                ws.send(jpeg)
            first = json.loads(ws.recv(timeout=60))
            assert first["frame_index"] == 1
            proc.send_signal(signal.SIGTERM)  # with frames in flight: what a container runtime sends
            answered = [first]
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    answered.append(json.loads(ws.recv(timeout=60)))
        code = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1012, closed.value
    reason = json.loads(closed.value.rcvd.reason)
    assert reason["error"] == "shutting_down" and reason["last_frame_index"] == answered[-1]["frame_index"]
    # every frame that reached the server before the signal was answered, in order, none dropped
    assert [m["frame_index"] for m in answered] == list(range(1, len(answered) + 1))
    assert len(answered) == 6, answered
    assert code == 0


def test_sigusr1_writes_every_threads_stack_and_gsdt_serve_carries_on(weights: Path, tud_jpegs: list[bytes]) -> None:
    """``kill -USR1`` on a replica that seems stuck: every thread's Python stack on stderr, nothing else changes."""
    proc, port = _serve(weights, GSDT_WARMUP="false", GSDT_LOG_LEVEL="warning")
    try:
        url = _wait_ready(proc, port)
        sid = httpx.post(f"{url}/v1/sessions").json()["session_id"]
        frames = f"{url}/v1/sessions/{sid}/frames"
        first = httpx.post(frames, content=tud_jpegs[0], headers={"Content-Type": "image/jpeg"}, timeout=60)
        assert first.status_code == 200  # the first frame also builds the network's fast copy (no warm-up)
        proc.send_signal(signal.SIGUSR1)
        second = httpx.post(frames, content=tud_jpegs[1], headers={"Content-Type": "image/jpeg"}, timeout=60)
        assert second.status_code == 200 and second.json()["frame_index"] == 2  # the same session, carried on
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    out = proc.stdout.read() if proc.stdout else ""
    assert code == 0, out
    # faulthandler's dump: the main thread (uvicorn's loop) and the others (the inference worker among them)
    stacks = re.findall(r"^(?:Current thread|Thread) 0x[0-9a-f]+ \(most recent call first\):$", out, re.MULTILINE)
    assert len(stacks) >= 2, out
    assert re.search(r'File ".*uvicorn.*", line \d+ in ', out), out


def test_serve_refuses_more_than_one_worker(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--workers", "2"]) == 2
    assert "--workers must be 1" in capsys.readouterr().err


def test_serve_json_logs_are_one_object_a_line_with_the_request_id(weights: Path, tud_jpegs: list[bytes]) -> None:
    proc, port = _serve(weights, "--log-format", "json", GSDT_WARMUP="false")
    try:
        url = _wait_ready(proc, port)
        trace = {"X-Request-ID": "trace-42"}
        sid = httpx.post(f"{url}/v1/sessions", headers=trace).json()["session_id"]
        assert httpx.post(f"{url}/v1/sessions/{sid}/frames", content=tud_jpegs[0], headers={
            **trace, "Content-Type": "image/png"}).status_code == 415
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    lines = [json.loads(line) for line in out.splitlines() if line.strip()]  # every line: one JSON object
    assert all({"time", "level", "logger", "message"} <= set(line) for line in lines), lines
    assert any(line["logger"].startswith("service") and "ready" in line["message"] for line in lines), lines
    access = [line for line in lines if line["logger"] == "uvicorn.access" and line.get("request_id") == "trace-42"]
    assert [(a["method"], a["status"]) for a in access] == [("POST", 201), ("POST", 415)], lines
    assert access[1]["path"] == f"/v1/sessions/{sid}/frames"
