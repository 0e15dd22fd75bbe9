"""REST sessions and frames against a live server, compared with the engine run in-process."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Iterator

import cv2
import httpx
import numpy as np

from api_schemas import FrameResponse, SessionInfo, SessionOptions, pack, unpack
from gsdt_core.pipeline import Engine, StreamOptions
from service.client import TrackingClient

from service_helpers import LiveServer, assert_same_run, assert_same_tracks, decode_images, run_in_process

JPEG = {"Content-Type": "image/jpeg"}


def _session(url: str, **options: object) -> str:
    response = httpx.post(f"{url}/v1/sessions", json=options or None)
    assert response.status_code == 201, response.text
    return response.json()["session_id"]


def test_rest_session_gives_the_same_tracks_as_in_process(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    expected = run_in_process(engine, tud_images, StreamOptions(fps=25))
    sid = _session(server.url, fps=25)
    got = []
    with httpx.Client(base_url=server.url) as http:
        for index, jpeg in enumerate(tud_jpegs, start=1):
            response = http.post(f"/v1/sessions/{sid}/frames", content=jpeg, headers=JPEG)
            assert response.status_code == 200, response.text
            assert response.headers["content-type"] == "application/json"
            result = FrameResponse.model_validate_json(response.content)
            assert result.frame_index == index and result.session_id == sid and not result.replayed
            assert {"image_decode", "queue", "backbone", "engine", "total"} <= set(result.timings_ms)
            got.append(result)
        info = SessionInfo.model_validate_json(http.get(f"/v1/sessions/{sid}").content)
    assert_same_run(got, expected)
    assert info.frames_processed == info.last_frame_index == len(tud_jpegs)
    assert info.live_tracks > 0


def test_frames_resized_on_the_decode_thread_give_the_same_tracks(
    make_server, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    # GSDT_RESIZE_IN_DECODER (the GPU default): the resize runs ahead of the batch; the tracks do not change.
    live = make_server(resize_in_decoder=True)
    expected = run_in_process(engine, tud_images[:12], StreamOptions(fps=25))
    sid = _session(live.url, fps=25)
    got = []
    with httpx.Client(base_url=live.url) as http:
        for jpeg in tud_jpegs[:12]:
            response = http.post(f"/v1/sessions/{sid}/frames", content=jpeg, headers=JPEG)
            assert response.status_code == 200, response.text
            result = FrameResponse.model_validate_json(response.content)
            assert result.timings_ms["resize"] > 0.0  # done, and on the decode thread
            got.append(result)
    assert_same_run(got, expected)


def test_msgpack_envelopes_and_results(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    """Raw arrays and image bytes in msgpack envelopes, with frame_index and timestamp; msgpack results."""
    expected = run_in_process(engine, tud_images[:4])
    sid = _session(server.url)
    got = []
    with httpx.Client(base_url=server.url, headers={"Accept": "application/msgpack"}) as http:
        for index, (jpeg, image) in enumerate(zip(tud_jpegs[:4], tud_images[:4], strict=True), start=1):
            if index % 2:
                envelope = {"array": image.tobytes(), "shape": list(image.shape), "frame_index": index}
            else:
                envelope = {"image": jpeg, "frame_index": index, "timestamp": 100.0 + index}
            response = http.post(
                f"/v1/sessions/{sid}/frames",
                content=pack(envelope),
                headers={"Content-Type": "application/msgpack"},
            )
            assert response.status_code == 200, response.text
            assert response.headers["content-type"] == "application/msgpack"
            result = FrameResponse.model_validate(unpack(response.content))
            assert result.frame_index == index
            assert result.timestamp == (None if index % 2 else 100.0 + index)
            got.append(result)
    assert_same_run(got, expected)


def test_rgb_raw_array_is_converted(server: LiveServer, engine: Engine, tud_images: list[np.ndarray]) -> None:
    expected = run_in_process(engine, tud_images[:2])
    sid = _session(server.url)
    with TrackingClient(server.url) as client:
        got = []
        for image in tud_images[:2]:
            rgb = np.ascontiguousarray(image[:, :, ::-1])
            body = pack({"array": rgb.tobytes(), "shape": list(rgb.shape), "channel_order": "rgb"})
            response = httpx.post(
                f"{server.url}/v1/sessions/{sid}/frames", content=body, headers={"Content-Type": "application/msgpack"}
            )
            assert response.status_code == 200, response.text
            got.append(FrameResponse.model_validate_json(response.content))
        client.delete_session(sid)
    assert_same_run(got, expected)


def test_frame_order_409_and_idempotent_replay(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    sid = _session(server.url)
    url = f"{server.url}/v1/sessions/{sid}/frames"
    with httpx.Client() as http:
        ahead = http.post(url, params={"frame_index": 2}, content=tud_jpegs[0], headers=JPEG)
        assert ahead.status_code == 409
        body = ahead.json()
        assert body["error"] == "frame_order" and body["expected_frame_index"] == 1 and body["received"] == 2

        first = http.post(url, params={"frame_index": 1}, content=tud_jpegs[0], headers=JPEG)
        second = http.post(url, params={"frame_index": 2}, content=tud_jpegs[1], headers=JPEG)
        assert first.status_code == second.status_code == 200

        replay = http.post(url, params={"frame_index": 2}, content=tud_jpegs[1], headers=JPEG)
        assert replay.status_code == 200
        original, repeated = second.json(), replay.json()
        assert repeated["replayed"] is True and original["replayed"] is False
        assert repeated["frame_index"] == 2 and repeated["tracks"] == original["tracks"]
        assert repeated["timings_ms"] == original["timings_ms"]  # the cached result, not a new run

        back = http.post(url, params={"frame_index": 1}, content=tud_jpegs[0], headers=JPEG)
        skip = http.post(url, params={"frame_index": 5}, content=tud_jpegs[2], headers=JPEG)
        for response in (back, skip):
            assert response.status_code == 409
            assert response.json()["expected_frame_index"] == 3
        info = http.get(f"{server.url}/v1/sessions/{sid}").json()
        assert info["frames_processed"] == 2 and info["last_frame_index"] == 2

        # without frame_index, frames are numbered as they arrive
        third = http.post(url, content=tud_jpegs[2], headers=JPEG)
        assert third.status_code == 200 and third.json()["frame_index"] == 3
        # the envelope's index counts the same as the query parameter
        fourth = http.post(
            url, content=pack({"image": tud_jpegs[3], "frame_index": 5}),
            headers={"Content-Type": "application/msgpack"},
        )
        assert fourth.status_code == 409 and fourth.json()["expected_frame_index"] == 4


def _post_indexed(url: str, jpegs: list[bytes], index: int, answers: dict[int, httpx.Response]) -> None:
    """POST frame ``index`` of ``jpegs`` with its frame_index on a connection of its own (run it on a thread to
    have several requests of one session in flight); its answer goes into ``answers``."""
    with httpx.Client(timeout=60) as http:
        answers[index] = http.post(url, params={"frame_index": index}, content=jpegs[index - 1], headers=JPEG)


def test_a_frame_that_comes_before_its_predecessor_waits_for_it(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    # Two requests of one session in flight on two connections, the later frame first (it was sent, or decoded,
    # first): it waits for frame 1 instead of a 409, and the run is the in-process one.
    expected = run_in_process(engine, tud_images[:2])
    sid = _session(server.url)
    url = f"{server.url}/v1/sessions/{sid}/frames"
    answers: dict[int, httpx.Response] = {}
    second = threading.Thread(target=_post_indexed, args=(url, tud_jpegs, 2, answers))
    second.start()
    time.sleep(0.2)  # frame 2 is in, waiting (alone it would be refused after 0.5 s)
    _post_indexed(url, tud_jpegs, 1, answers)
    second.join(60)
    assert answers[1].status_code == answers[2].status_code == 200, (answers[1].text, answers[2].text)
    got = [FrameResponse.model_validate_json(answers[i].content) for i in (1, 2)]
    assert [g.frame_index for g in got] == [1, 2]
    assert_same_run(got, expected)


def test_deleting_a_session_answers_its_frames_waiting_for_their_turn_at_once(
    server: LiveServer, tud_jpegs: list[bytes]
) -> None:
    # Frame 1's upload stalls half-way (so a request of the session stays in flight) while frame 3 waits for its
    # turn. DELETE must answer frame 3 (404) at once, not when its wait ends (10 s) or frame 1 goes on.
    sid = _session(server.url)
    url = f"{server.url}/v1/sessions/{sid}/frames"
    release = threading.Event()
    answers: dict[int, httpx.Response] = {}

    def stalled_upload() -> Iterator[bytes]:
        yield tud_jpegs[0][:1000]
        release.wait(60)
        yield tud_jpegs[0][1000:]

    def post_first() -> None:
        with httpx.Client(timeout=60) as http:
            answers[1] = http.post(url, params={"frame_index": 1}, content=stalled_upload(), headers=JPEG)

    first = threading.Thread(target=post_first)
    first.start()
    third = threading.Thread(target=_post_indexed, args=(url, tud_jpegs, 3, answers))
    third.start()
    time.sleep(0.5)  # frame 3 is in and waiting for frames 1 and 2
    assert httpx.delete(f"{server.url}/v1/sessions/{sid}").status_code == 204
    third.join(5.0)  # well before its 10 s limit: woken by the DELETE, not by frame 1, which is still stalled
    answered_while_stalled = 3 in answers
    release.set()
    first.join(30)
    third.join(30)
    assert answered_while_stalled, "frame 3 was not answered within 5 s of the DELETE"
    assert answers[3].status_code == 404 and answers[3].json()["error"] == "session_not_found", answers[3].text
    assert answers[1].status_code == 404, answers[1].text


def test_pipelined_rest_frames_with_their_index_track_as_in_process(
    server: LiveServer, engine: Engine, tud_jpegs: list[bytes], tud_images: list[np.ndarray]
) -> None:
    # An asyncio client with 4 frames in flight (what the README suggests for REST throughput): in order.
    frames = len(tud_jpegs)
    expected = run_in_process(engine, tud_images)
    sid = _session(server.url)

    async def run() -> list[FrameResponse]:
        window = asyncio.Semaphore(4)
        async with httpx.AsyncClient(base_url=server.url, timeout=60) as http:
            async def send(index: int) -> FrameResponse:
                async with window:
                    response = await http.post(f"/v1/sessions/{sid}/frames", params={"frame_index": index},
                                               content=tud_jpegs[index - 1], headers=JPEG)
                assert response.status_code == 200, response.text
                return FrameResponse.model_validate_json(response.content)

            return list(await asyncio.gather(*(send(i) for i in range(1, frames + 1))))

    got = asyncio.run(run())
    assert [g.frame_index for g in got] == list(range(1, frames + 1))
    assert_same_run(got, expected)


def test_a_frame_whose_predecessor_never_comes_is_refused(server: LiveServer, tud_jpegs: list[bytes]) -> None:
    sid = _session(server.url)
    url = f"{server.url}/v1/sessions/{sid}/frames"
    with httpx.Client(timeout=60) as http:
        start = time.monotonic()
        gap = http.post(url, params={"frame_index": 2}, content=tud_jpegs[1], headers=JPEG)
        waited = time.monotonic() - start
        assert gap.status_code == 409 and gap.json()["expected_frame_index"] == 1, gap.text
        assert waited < 5.0, f"refused after {waited:.1f} s: with no other request in flight it waits 0.5 s"
        far = http.post(url, params={"frame_index": 50}, content=tud_jpegs[1], headers=JPEG)  # past the window
        assert far.status_code == 409 and far.json()["expected_frame_index"] == 1
        assert http.get(f"{server.url}/v1/sessions/{sid}").json()["frames_processed"] == 0
        assert http.post(url, params={"frame_index": 1}, content=tud_jpegs[0], headers=JPEG).status_code == 200

    # frames 3 and 4 in flight together, frame 2 never sent: each waits only while a request that is not waiting
    # itself is in flight, so both are refused soon, not after the 10 s limit
    answers: dict[int, httpx.Response] = {}
    start = time.monotonic()
    threads = [threading.Thread(target=_post_indexed, args=(url, tud_jpegs, i, answers)) for i in (3, 4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    waited = time.monotonic() - start
    for index in (3, 4):
        assert answers[index].status_code == 409 and answers[index].json()["expected_frame_index"] == 2
    assert waited < 5.0, f"refused after {waited:.1f} s"


def test_two_parallel_sessions_are_independent(
    server: LiveServer,
    engine: Engine,
    tud_jpegs: list[bytes],
    tud_images: list[np.ndarray],
    mot_jpegs: list[bytes],
    mot_images: list[np.ndarray],
) -> None:
    expected = {
        "tud": run_in_process(engine, tud_images[:4], StreamOptions(fps=25)),
        "mot": run_in_process(engine, mot_images, StreamOptions(fps=14)),
    }
    inputs = {"tud": (tud_jpegs[:4], 25.0), "mot": (mot_jpegs, 14.0)}
    got: dict[str, list[FrameResponse]] = {}
    errors: list[BaseException] = []

    def feed(name: str) -> None:
        try:
            frames, fps = inputs[name]
            with TrackingClient(server.url) as client:
                session = client.create_session(SessionOptions(fps=fps))
                got[name] = [client.track(session.session_id, f, frame_index=i) for i, f in enumerate(frames, 1)]
        except BaseException as exc:  # noqa: BLE001 - a thread's failure, reported below
            errors.append(exc)

    threads = [threading.Thread(target=feed, args=(name,)) for name in inputs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    for name in inputs:
        assert_same_run(got[name], expected[name])
    ids_tud = {t.track_id for r in got["tud"] for t in r.tracks}
    ids_mot = {t.track_id for r in got["mot"] for t in r.tracks}
    assert min(ids_tud) == 1 and min(ids_mot) == 1  # each session numbers its own tracks


def _webp(image: np.ndarray, quality: int) -> bytes:
    ok, data = cv2.imencode(".webp", image, [cv2.IMWRITE_WEBP_QUALITY, quality])
    assert ok, "this OpenCV cannot write WebP"
    return data.tobytes()


def test_webp_frames_of_each_kind_track_as_their_pixels_do(
    server: LiveServer, engine: Engine, tud_images: list[np.ndarray]
) -> None:
    # lossy (chunk VP8), lossless (VP8L) and lossy with an alpha channel (VP8X): each sized from its header, then
    # decoded; the tracks are the in-process run on the decoded pixels (alpha dropped)
    bgra = cv2.cvtColor(tud_images[2], cv2.COLOR_BGR2BGRA)
    bgra[:40, :40, 3] = 0  # an alpha that is not all opaque: the encoder writes VP8X
    frames = [_webp(tud_images[0], 90), _webp(tud_images[1], 101), _webp(bgra, 90)]
    assert [f[12:16] for f in frames] == [b"VP8 ", b"VP8L", b"VP8X"]
    expected = run_in_process(engine, decode_images(frames))
    sid = _session(server.url)
    with TrackingClient(server.url) as client:  # the client sends WebP bytes as image/webp
        got = [client.track(sid, frame) for frame in frames]
    assert [g.frame_index for g in got] == [1, 2, 3]
    assert_same_run(got, expected)
    assert sum(len(e.tracks) for e in expected) > 0


def test_grey_and_four_channel_images_are_converted(
    server: LiveServer, engine: Engine, tud_images: list[np.ndarray]
) -> None:
    grey = cv2.cvtColor(tud_images[0], cv2.COLOR_BGR2GRAY)
    bgra = cv2.cvtColor(tud_images[1], cv2.COLOR_BGR2BGRA)
    bgra[:, :, 3] = 128
    as_bgr = [cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), tud_images[1]]
    expected = run_in_process(engine, as_bgr)
    cases = [
        (cv2.imencode(".png", grey)[1].tobytes(), "image/png"),
        (cv2.imencode(".png", bgra)[1].tobytes(), "image/png"),
    ]
    for as_array in (False, True):
        sid = _session(server.url)
        got = []
        for (png, ctype), array in zip(cases, (grey, bgra), strict=True):
            if as_array:
                body, ctype = pack({"array": array.tobytes(), "shape": list(array.shape)}), "application/msgpack"
            else:
                body = png
            response = httpx.post(f"{server.url}/v1/sessions/{sid}/frames", content=body,
                                  headers={"Content-Type": ctype})
            assert response.status_code == 200, response.text
            got.append(FrameResponse.model_validate_json(response.content))
        for g, e in zip(got, expected, strict=True):
            assert_same_tracks(g.tracks, e.tracks)
    assert sum(len(e.tracks) for e in expected) > 0


def test_session_lifecycle_and_options(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url) as http:
        created = http.post("/v1/sessions", json={"fps": 12.5, "layer": 0, "det_thresh": 0.3})
        assert created.status_code == 201
        sid = created.json()["session_id"]
        assert created.json()["options"]["layer"] == 0 and created.json()["options"]["fps"] == 12.5
        listed = http.get("/v1/sessions").json()
        assert sid in [s["session_id"] for s in listed["sessions"]] and listed["max_sessions"] == 64
        packed = http.get(f"/v1/sessions/{sid}", headers={"Accept": "application/msgpack"})
        assert packed.headers["content-type"] == "application/msgpack"
        assert unpack(packed.content)["session_id"] == sid
        # Accept is read by its q-values: q=0 refuses msgpack, a higher q for JSON prefers it
        for accept, ctype in (("application/msgpack;q=0, application/json", "application/json"),
                              ("application/json;q=0.9, application/x-msgpack;q=0.5", "application/json"),
                              ("application/msgpack;q=0.5, */*;q=0.1", "application/msgpack"),
                              ("application/json;q=0.5, application/msgpack", "application/msgpack"),
                              ("*/*", "application/json")):
            negotiated = http.get(f"/v1/sessions/{sid}", headers={"Accept": accept})
            assert negotiated.status_code == 200 and negotiated.headers["content-type"] == ctype, accept
        assert http.delete(f"/v1/sessions/{sid}").status_code == 204
        for response in (http.get(f"/v1/sessions/{sid}"), http.delete(f"/v1/sessions/{sid}")):
            assert response.status_code == 404 and response.json()["error"] == "session_not_found"

        for bad in ({"fps": 0}, {"det_thresh": 1.5}, {"layer": -1}, {"unknown": 1}, {"layer": 2}, {"fps": True},
                    {"camera_motion": "yes"}):
            refused = http.post("/v1/sessions", json=bad)
            assert refused.status_code == 422, bad
            assert refused.json()["error"] == "invalid_request" and refused.json()["detail"]
        assert "the model has 1 GNN layers" in http.post("/v1/sessions", json={"layer": 2}).json()["detail"]


def test_session_bodies_that_are_not_json_are_refused_as_such(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url) as http:
        sid = _session(server.url, fps=10)
        for method, path in (("POST", "/v1/sessions"), ("PATCH", f"/v1/sessions/{sid}")):
            for ctype, body in (("text/plain", b'{"det_thresh": 0.5}'),
                                ("application/x-www-form-urlencoded", b"det_thresh=0.5"),
                                ("application/msgpack", pack({"det_thresh": 0.5}))):
                refused = http.request(method, path, content=body, headers={"Content-Type": ctype})
                assert refused.status_code == 415, (method, ctype, refused.text)
                assert refused.json() == {
                    "error": "unsupported_media_type",
                    "detail": f"the body is a JSON object and must be sent as application/json, not {ctype}",
                    "expected": "application/json", "received": ctype,
                }
            broken = http.request(method, path, content=b"{det_thresh: 0.5}",
                                  headers={"Content-Type": "application/json"})
            assert broken.status_code == 422 and broken.json()["error"] == "invalid_request"
            assert broken.json()["detail"] == (
                "body: not valid JSON: Expecting property name enclosed in double quotes at character 1"
            )
        # nothing was changed or opened by the refusals
        assert http.get(f"/v1/sessions/{sid}").json()["options"]["det_thresh"] is None
        assert [s["session_id"] for s in http.get("/v1/sessions").json()["sessions"]].count(sid) == 1
        assert http.patch(f"/v1/sessions/{sid}", json={"det_thresh": 0.5}).json()["options"]["det_thresh"] == 0.5


def test_health_probes_answer_head(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url) as http:
        for path in ("/healthz", "/readyz"):
            head = http.head(path)
            assert head.status_code == 200 and head.content == b"", path
            assert head.headers["content-type"] == "application/json"
