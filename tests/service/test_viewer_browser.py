"""The live viewer in a real browser: Debian's headless Chromium, driven by selenium through Debian's
chromedriver, against a real server with the bundled model; the webcam is Chromium's fake camera playing real
frames (a Y4M clip written here from the bundled TUD-Stadtmitte sample), the video file a VP8 WebM of the same.

Chromium missing: the tests fail under CI (CI=true), where .ci/browser installs it; elsewhere they skip, saying so.
GSDT_VIEWER_SCREENSHOT=PATH saves the webcam test's screenshot there (how service/static/viewer/screenshot.png
is made); it is always saved under the test's tmp folder.
"""

from __future__ import annotations

import base64
import contextlib
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver

from gsdt_core.pipeline import Engine
from service.engine import load_engine
from service.settings import Settings

from browser_helpers import chromium, require_browser
from cluster_helpers import RedisServer
from service_helpers import LiveServer, metrics, wait_for

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1"
CLIP_FPS = 10  # the fake camera plays the clip at this rate, looping
RESULTS_DEADLINE_S = 120.0  # generous: 2 shared cores; the wait ends as soon as the condition holds


@pytest.fixture(scope="module", autouse=True)
def browser_present() -> None:
    require_browser()


@pytest.fixture(scope="module")
def bundled_engine() -> Engine:
    return load_engine(Settings())


@pytest.fixture(scope="module")
def viewer_server(bundled_engine: Engine) -> Iterator[LiveServer]:
    with LiveServer(Settings(), bundled_engine) as live:
        yield live


def sample_frames() -> list[np.ndarray]:
    frames = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in sorted(SAMPLE.glob("*.jpg"))]
    assert frames and all(f is not None for f in frames), SAMPLE
    return frames  # type: ignore[return-value]


def write_y4m(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """YUV4MPEG2, 4:2:0: a header line, then per frame ``FRAME\\n`` and the Y, U and V planes."""
    height, width = frames[0].shape[:2]
    with path.open("wb") as out:
        out.write(f"YUV4MPEG2 W{width} H{height} F{fps}:1 Ip A1:1 C420jpeg\n".encode())
        for frame in frames:
            out.write(b"FRAME\n")
            out.write(cv2.cvtColor(frame, cv2.COLOR_BGR2YUV_I420).tobytes())


@pytest.fixture(scope="module")
def camera_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("camera") / "clip.y4m"
    write_y4m(path, sample_frames(), CLIP_FPS)
    return path


@pytest.fixture(scope="module")
def webm_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("file") / "tud.webm"
    frames = sample_frames()
    height, width = frames[0].shape[:2]
    # half the camera's rate: the file plays in real time (7.8 s), the page sends what is on screen when it can
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"VP80"), CLIP_FPS // 2, (width, height))
    assert writer.isOpened(), "this OpenCV cannot write VP8 WebM"
    for frame in frames:
        writer.write(frame)
    writer.release()
    assert path.stat().st_size > 10_000, path
    return path


def counter(driver: WebDriver, name: str) -> int:
    return int(driver.find_element(By.TAG_NAME, "body").get_attribute(f"data-{name}") or 0)


def page_state(driver: WebDriver) -> str:
    body = driver.find_element(By.TAG_NAME, "body")
    error = driver.find_element(By.ID, "error").text
    note = driver.find_element(By.ID, "note").text
    inner = driver.execute_script(
        "const v = window.gsdtViewer && window.gsdtViewer.viewer; if (!v) return null;"
        "return {inFlight: v.inFlight.length, encoding: v.encoding, session: v.sessionId,"
        " resuming: v.resuming !== null, ws: v.ws === null ? null : v.ws.readyState};")
    return (f"state={body.get_attribute('data-state')!r} results={body.get_attribute('data-results')} "
            f"error={error!r} note={note!r} viewer={inner}")


def wait_until(driver: WebDriver, condition: Callable[[], bool], what: str,
               deadline_s: float = RESULTS_DEADLINE_S, page_error_ends: bool = True) -> None:
    """Poll ``condition``; a page in its error state ends the wait at once (unless the error is awaited)."""
    end = time.monotonic() + deadline_s
    while not condition():
        if page_error_ends and driver.find_element(By.TAG_NAME, "body").get_attribute("data-state") == "error":
            raise AssertionError(f"the page failed while waiting for {what}: {page_state(driver)}")
        if time.monotonic() > end:
            raise AssertionError(f"gave up waiting for {what}: {page_state(driver)}")
        time.sleep(0.1)


# Per id drawn in the current result: how many overlay pixels have exactly that id's colour (fully opaque).
# One synchronous script: the result and the pixels it read are the same frame's.
OVERLAY_PIXELS = """
const g = window.gsdtViewer, canvas = document.getElementById("overlay");
const result = g.viewer.lastResult;
if (result === null) return null;
const data = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
const byColour = new Map(result.tracks.map((t) => [g.colourFor(t.track_id).join(","), t.track_id]));
const counts = {};
let opaque = 0;
for (let i = 0; i < data.length; i += 4) {
  if (data[i + 3] === 0) continue;
  opaque += 1;
  if (data[i + 3] !== 255) continue;
  const id = byColour.get(`${data[i]},${data[i + 1]},${data[i + 2]}`);
  if (id !== undefined) counts[id] = (counts[id] || 0) + 1;
}
const trails = [...g.viewer.trails.values()].map((t) => t.points.length);
return {ids: result.tracks.map((t) => t.track_id), counts, opaque, pixels: data.length / 4,
        width: canvas.width, height: canvas.height, longestTrail: Math.max(0, ...trails),
        inFlight: g.viewer.inFlight.length, dropped: g.viewer.dropped};
"""


def overlay_pixels(driver: WebDriver) -> dict[str, Any]:
    found = driver.execute_script(OVERLAY_PIXELS)
    assert found is not None, f"no result drawn: {page_state(driver)}"
    return found  # type: ignore[no-any-return]


def assert_boxes_drawn(found: dict[str, Any]) -> None:
    assert found["ids"], f"the last result drew no track: {found}"
    for track_id in found["ids"]:
        # a box of a person here is >= 20x40 px at 2 px lines (~240 px) and its label ~ 600 px more
        assert found["counts"].get(str(track_id), 0) >= 100, f"id {track_id}'s colour is not on the overlay: {found}"
    assert found["opaque"] < 0.5 * found["pixels"], f"the overlay should hold boxes, not cover the video: {found}"


def set_threshold(driver: WebDriver, value: float) -> None:
    driver.execute_script(
        "const s = document.getElementById('threshold'); s.value = arguments[0];"
        "s.dispatchEvent(new Event('input')); s.dispatchEvent(new Event('change'));",
        str(value),
    )


def live_sessions(server: LiveServer, key: str | None = None) -> list[dict[str, Any]]:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    response = httpx.get(f"{server.url}/v1/sessions", headers=headers, timeout=30)
    response.raise_for_status()
    return response.json()["sessions"]  # type: ignore[no-any-return]


def save_screenshot(driver: WebDriver, path: Path, scale: float = 1.0, levels: int = 256) -> None:
    """The page as PNG, trimmed to the viewer's height; ``scale`` and ``levels`` (per channel) make the
    repository's copy small."""
    png = base64.b64decode(driver.get_screenshot_as_base64())
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, "the screenshot is not a PNG"
    bottom = int(driver.execute_script(
        "const r = document.querySelector('main').getBoundingClientRect(); return Math.ceil(r.bottom);"
    ))
    image = image[: max(1, min(image.shape[0], bottom + 8))]
    if scale != 1.0:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    if levels < 256:
        step = 256 // levels
        image = (image // step) * step + step // 2
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 9]), path


def test_webcam_mode_tracks_and_draws_live(viewer_server: LiveServer, camera_clip: Path, tmp_path: Path) -> None:
    with chromium(camera_clip) as driver:
        driver.get(f"{viewer_server.url}/viewer")
        assert driver.title == "gsdt live viewer"
        driver.find_element(By.ID, "camera").click()
        wait_until(driver, lambda: counter(driver, "results") >= 12 and counter(driver, "tracks-drawn") > 0,
                   "12 results, the last with tracks")
        found = overlay_pixels(driver)
        assert_boxes_drawn(found)
        assert (found["width"], found["height"]) == (640, 480), found  # the overlay has the camera's pixels
        assert found["longestTrail"] >= 3, f"no id lasted three results: no trail, or ids are not stable: {found}"
        assert found["inFlight"] <= 1 and found["dropped"] == 0, found
        assert driver.find_element(By.ID, "error").get_attribute("hidden") is not None, page_state(driver)
        assert driver.find_element(By.TAG_NAME, "body").get_attribute("data-state") == "streaming"
        assert driver.find_element(By.ID, "rtt").text.endswith(" ms")
        assert float(driver.find_element(By.ID, "fps").text) > 0
        save_screenshot(driver, tmp_path / "viewer.png")
        wanted = os.environ.get("GSDT_VIEWER_SCREENSHOT")
        if wanted:  # a little later: longer trails
            wait_until(driver, lambda: counter(driver, "results") >= 30 and counter(driver, "tracks-drawn") >= 3,
                       "30 results, the last with 3 tracks")
            save_screenshot(driver, Path(wanted), scale=0.75, levels=32)
        # the server saw one stream of the page's frames, none dropped (one frame in flight at a time)
        (session,) = live_sessions(viewer_server)
        assert session["streaming"] and session["frames_processed"] >= 12
        assert metrics(viewer_server.url).get("gsdt_frames_dropped_total", 0.0) == 0.0

        # the session deleted under the page: the server closes the stream (4404), the page says so
        httpx.delete(f"{viewer_server.url}/v1/sessions/{session['session_id']}", timeout=30).raise_for_status()
        wait_until(driver, lambda: "4404" in driver.find_element(By.ID, "error").text, "the close shown", 60,
                   page_error_ends=False)
        error = driver.find_element(By.ID, "error").text
        assert "session_not_found" in error and "the session is gone" in error, error
        assert driver.find_element(By.TAG_NAME, "body").get_attribute("data-state") == "error"


def test_threshold_changes_the_live_session_and_pause_stops_frames(
    viewer_server: LiveServer, camera_clip: Path
) -> None:
    with chromium(camera_clip) as driver:
        driver.get(f"{viewer_server.url}/viewer")
        driver.find_element(By.ID, "camera").click()
        wait_until(driver, lambda: counter(driver, "results") >= 3, "3 results")
        (first,) = live_sessions(viewer_server)
        assert first["options"]["det_thresh"] is None  # the model's own until the slider moves

        set_threshold(driver, 0.85)
        assert driver.find_element(By.ID, "threshold-value").text == "0.85"

        def changed() -> bool:  # the same session (PATCH), with the threshold, still taking frames
            sessions = live_sessions(viewer_server)
            return (len(sessions) == 1 and sessions[0]["session_id"] == first["session_id"]
                    and sessions[0]["options"]["det_thresh"] == pytest.approx(0.85))

        wait_until(driver, changed, "the live session to take the threshold")
        patched_at = live_sessions(viewer_server)[0]["frames_processed"]
        wait_until(driver, lambda: live_sessions(viewer_server)[0]["frames_processed"] >= patched_at + 3,
                   "frames after the change")
        (second,) = live_sessions(viewer_server)
        assert second["streaming"] and "ids go on" in driver.find_element(By.ID, "note").text
        # the tracker applies it: no drawn track scores at or below the threshold
        scores = driver.execute_script(
            "const r = window.gsdtViewer.viewer.lastResult; return r ? r.tracks.map((t) => t.score) : [];")
        assert all(s > 0.85 for s in scores), scores

        driver.find_element(By.ID, "pause").click()
        assert driver.find_element(By.TAG_NAME, "body").get_attribute("data-state") == "paused"
        assert driver.find_element(By.ID, "pause").text == "Resume"
        wait_until(driver, lambda: driver.execute_script(
            "const v = window.gsdtViewer.viewer; return v.inFlight.length === 0 && !v.encoding;"),
            "the frame in flight answered")
        paused_at = live_sessions(viewer_server)[0]["frames_processed"]
        time.sleep(2.0)
        assert live_sessions(viewer_server)[0]["frames_processed"] == paused_at, "frames were sent while paused"
        driver.find_element(By.ID, "pause").click()
        wait_until(driver, lambda: live_sessions(viewer_server)[0]["frames_processed"] >= paused_at + 3,
                   "frames again after resume")

        driver.find_element(By.ID, "threshold-reset").click()  # back to the model's own threshold
        assert driver.find_element(By.ID, "threshold-value").text == "model default"
        wait_until(driver, lambda: [(s["session_id"], s["options"]["det_thresh"])
                                    for s in live_sessions(viewer_server)] == [(first["session_id"], None)],
                   "the session back at the model's threshold")

        assert first["options"]["camera_motion"] is False
        driver.find_element(By.ID, "camera-motion").click()  # a phone in the hand: the session follows the camera
        wait_until(driver, lambda: [(s["session_id"], s["options"]["camera_motion"])
                                    for s in live_sessions(viewer_server)] == [(first["session_id"], True)],
                   "the live session to follow the camera")
        moved_at = live_sessions(viewer_server)[0]["frames_processed"]
        wait_until(driver, lambda: live_sessions(viewer_server)[0]["frames_processed"] >= moved_at + 3,
                   "frames with camera motion on")
        assert "moving camera" in driver.find_element(By.ID, "note").text

        driver.find_element(By.ID, "stop").click()
        wait_until(driver, lambda: not live_sessions(viewer_server), "stop to delete the session", 30)
        assert driver.find_element(By.TAG_NAME, "body").get_attribute("data-state") == "idle"


def test_a_counting_line_drawn_on_the_video_counts_on_the_live_session(
    viewer_server: LiveServer, camera_clip: Path
) -> None:
    """*Draw counting line*, two clicks on the video: the live session counts on that line (PATCH, in the sent
    frames' pixels), every result shows its totals; *Clear line* removes it; a session opened after (Stop, then
    Start) is opened with the line the page holds."""
    from selenium.webdriver.common.action_chains import ActionChains

    with chromium(camera_clip) as driver:
        driver.get(f"{viewer_server.url}/viewer")
        driver.find_element(By.ID, "camera").click()
        wait_until(driver, lambda: counter(driver, "results") >= 3, "3 results")
        (first,) = live_sessions(viewer_server)
        video = driver.find_element(By.ID, "video")
        width, height = driver.execute_script(
            "const v = document.getElementById('video'); return [v.videoWidth, v.videoHeight];")
        rect = video.rect  # CSS pixels; clicks are offsets from the element's centre
        driver.find_element(By.ID, "line").click()
        ActionChains(driver).move_to_element_with_offset(video, 0, -int(rect["height"] * 0.4)).click() \
            .move_to_element_with_offset(video, 0, int(rect["height"] * 0.4)).click().perform()

        def counting() -> bool:
            (session,) = live_sessions(viewer_server)
            return session["session_id"] == first["session_id"] and len(session["options"]["counters"]) == 1

        wait_until(driver, counting, "the session to take the line")
        (line,) = live_sessions(viewer_server)[0]["options"]["counters"]
        (x1, y1), (x2, y2) = line["points"]
        # a vertical line down the middle of the frame, in the pixels of the frames sent (at most 960 a side)
        scale = min(1.0, 960 / max(width, height))
        assert abs(x1 - width * scale / 2) < 3 and abs(x2 - width * scale / 2) < 3, line
        assert abs(y1 - height * scale * 0.1) < 3 and abs(y2 - height * scale * 0.9) < 3, line
        wait_until(driver, lambda: driver.execute_script(
            "const r = window.gsdtViewer.viewer.lastResult; return r !== null && r.counts.length === 1;"),
            "a result with the line's counts")
        assert " / " in driver.find_element(By.ID, "count").text

        driver.find_element(By.ID, "line-clear").click()
        wait_until(driver, lambda: live_sessions(viewer_server)[0]["options"]["counters"] == [], "the line cleared")
        assert driver.find_element(By.ID, "line-clear").get_attribute("disabled") is not None

        driver.find_element(By.ID, "line").click()  # a line again, then a new session: opened with it
        ActionChains(driver).move_to_element_with_offset(video, -20, 0).click() \
            .move_to_element_with_offset(video, 20, 0).click().perform()
        wait_until(driver, lambda: len(live_sessions(viewer_server)[0]["options"]["counters"]) == 1, "a new line")
        driver.find_element(By.ID, "stop").click()
        wait_until(driver, lambda: not live_sessions(viewer_server), "stop to delete the session", 30)
        driver.find_element(By.ID, "camera").click()
        wait_until(driver, lambda: [len(s["options"]["counters"]) for s in live_sessions(viewer_server)] == [1],
                   "the new session opened with the line")
        driver.find_element(By.ID, "stop").click()
        wait_until(driver, lambda: not live_sessions(viewer_server), "stop to delete the session", 30)


def test_video_file_mode_runs_to_the_end(viewer_server: LiveServer, webm_clip: Path) -> None:
    with chromium() as driver:
        driver.get(f"{viewer_server.url}/viewer")
        driver.find_element(By.ID, "file").send_keys(str(webm_clip))
        wait_until(driver, lambda: counter(driver, "results") >= 3 and counter(driver, "tracks-drawn") > 0,
                   "3 results, the last with tracks")
        assert_boxes_drawn(overlay_pixels(driver))
        # the file ends: the page sends {"type": "end"}, the server answers what is queued, says end, closes 1000
        wait_until(driver, lambda: driver.find_element(By.TAG_NAME, "body").get_attribute("data-state") == "ended",
                   "the end of the file")
        results = counter(driver, "results")
        note = driver.find_element(By.ID, "note").text
        assert f"stream ended: {results} frames processed, 0 dropped" == note, (note, results)
        assert results >= 5 and counter(driver, "boxes-drawn") > 0
        assert driver.find_element(By.ID, "error").get_attribute("hidden") is not None, page_state(driver)


def test_api_key_for_rest_and_websocket(bundled_engine: Engine, camera_clip: Path) -> None:
    with LiveServer(Settings(api_keys=("viewer-key",)), bundled_engine) as live, chromium(camera_clip) as driver:
        driver.get(f"{live.url}/viewer")  # the page itself is public
        driver.find_element(By.ID, "camera").click()
        wait_until(driver, lambda: "401" in driver.find_element(By.ID, "error").text, "the 401 shown", 60,
                   page_error_ends=False)
        assert "unauthorized" in driver.find_element(By.ID, "error").text
        assert driver.find_element(By.TAG_NAME, "body").get_attribute("data-state") == "error"

        driver.find_element(By.ID, "key").send_keys("viewer-key")
        driver.find_element(By.ID, "camera").click()
        # REST with the Bearer header, then the WebSocket with the key as its subprotocol
        wait_until(driver, lambda: counter(driver, "results") >= 3, "3 results with the key")
        assert live_sessions(live, "viewer-key")[0]["streaming"]


def body_state(driver: WebDriver) -> str:
    return driver.find_element(By.TAG_NAME, "body").get_attribute("data-state") or ""


@pytest.mark.parametrize("store", ["redis", "memory"])
def test_webcam_stream_carries_on_through_a_server_restart(
    bundled_engine: Engine, camera_clip: Path, store: str
) -> None:
    # A rolling restart under the page: the server drains (1012), stops, and another starts on the same address.
    # With a session store the page opens the same session's stream again (its ids go on); without one the
    # session died with the server (4404) and the page opens a new one. Either way it streams on, no error.
    with contextlib.ExitStack() as stack:
        settings = Settings()
        if store == "redis":
            redis_server = stack.enter_context(RedisServer())
            settings = Settings(redis_url=redis_server.url, redis_retry_s=0.2)
        first = stack.enter_context(LiveServer(settings, bundled_engine))
        driver = stack.enter_context(chromium(camera_clip))
        driver.get(f"{first.url}/viewer")
        driver.find_element(By.ID, "camera").click()
        wait_until(driver, lambda: counter(driver, "results") >= 6, "6 results before the restart")
        (before,) = live_sessions(first)

        # a slow page (CPU throttled 8x, as a busy host makes it): its JPEG encoder is still busy with a frame of
        # the closed stream when the new one opens (a race that once stalled the new stream)
        driver.execute_cdp_cmd("Emulation.setCPUThrottlingRate", {"rate": 8})
        first.server.handle_exit(signal.SIGTERM, None)  # as `docker stop`: drain, then stop
        wait_until(driver, lambda: body_state(driver) == "reconnecting", "the page reconnecting", 60)
        wait_for(lambda: not first.running, "the first server to stop")
        first.stop()
        answered = counter(driver, "results")
        with LiveServer(settings, bundled_engine, port=first.port) as second:
            wait_until(driver, lambda: counter(driver, "results") >= answered + 6 and body_state(driver) == "streaming",
                       "6 results after the restart")
            (after,) = live_sessions(second)
            note = driver.find_element(By.ID, "note").text
            assert driver.find_element(By.ID, "error").get_attribute("hidden") is not None, page_state(driver)
            if store == "redis":
                assert after["session_id"] == before["session_id"], (before, after)
                assert after["frames_processed"] > before["frames_processed"], (before, after)
                assert counter(driver, "resumes") == 1, page_state(driver)
                assert "carried on" in note, note
            else:
                assert after["session_id"] != before["session_id"], (before, after)
                assert counter(driver, "resumes") == 0, page_state(driver)
                assert "no session store" in note and "a new session" in note, note
