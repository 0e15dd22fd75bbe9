"""Sessions that survive a replica: redis-server, three `gsdt serve` processes and haproxy with the shipped
docker/haproxy.cfg, all on 127.0.0.1 and started here.

A client streams the bundled TUD-Stadtmitte clip (39 frames, the bundled light model) through the proxy; the
replica holding its session is killed with SIGKILL while a frame is in flight; the client retries that frame_index
and another replica answers it from the session's snapshot in Redis. The run's tracks must equal a run without the
kill, frame for frame (ids included, and the session's line and zone counts), and the tracker must have applied
each frame once. The same over a
WebSocket that reconnects and resumes after its last acknowledged frame; through a rolling restart, drained and with
the drain timing out; a PATCH sent to a replica that does not hold the stream; and with Redis killed and restarted
mid-stream (frames keep coming, /readyz says degraded, snapshots resume).
"""

from __future__ import annotations

import asyncio
import json
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from api_schemas import FrameResponse, OnFull, StreamEnd
from service.client import StreamClient, StreamClosed, stream_frames_async

from cluster_helpers import HAProxy, RedisServer, Replica
from service_helpers import assert_same_tracks, metrics

SEQUENCE = Path(__file__).resolve().parents[2] / "gsdt_core" / "samples" / "TUD-Stadtmitte-141-179" / "img1"
KILL_AT = 16  # the frame in flight when the holder is killed
JPEG = {"Content-Type": "image/jpeg"}
RETRY_S = 60.0  # how long a client keeps retrying one frame (failover takes ~1-3 s)
# every session counts on lines and a zone where the clip's people cross: the counts live in the snapshot too
COUNTERS = [{"name": f"x{x}", "kind": "line", "points": [[x, 0], [x, 480]]} for x in (160, 400, 460)] + [
    {"name": "lower-left", "kind": "zone", "points": [[0, 200], [300, 200], [300, 480], [0, 480]]}]
SESSION = {"fps": 25, "counters": COUNTERS}


@dataclass
class Cluster:
    redis: RedisServer
    replicas: list[Replica]
    proxy: HAProxy
    frames: list[bytes]
    reference: list[FrameResponse] = field(default_factory=list)

    def replica(self, name: str) -> Replica:
        return next(r for r in self.replicas if r.name == name)

    def holder(self, session_id: str) -> Replica:
        """The replica whose own list has the session streaming, or the one that answered its last frame."""
        for replica in self.replicas:
            if not replica.alive:
                continue
            listed = httpx.get(f"{replica.url}/v1/sessions", timeout=10).json()["sessions"]
            if any(s["session_id"] == session_id and s["streaming"] for s in listed):
                return replica
        raise AssertionError(f"no replica streams session {session_id}")

    def revive(self) -> None:
        """Start every killed or stopped replica again (same port) and wait until the proxy sees all three. A
        replica sent SIGTERM is waited for first: it drains, then exits."""
        for replica in self.replicas:
            if replica.terminated:
                replica.wait_exit(30)
            if not replica.alive:
                replica.start()
        for replica in self.replicas:
            replica.wait_ready()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # haproxy: rise 2 at 1 s
            seen = {httpx.get(f"{self.proxy.url}/healthz", timeout=5).headers.get("x-gsdt-replica")
                    for _ in range(9)}
            if seen == {"gsdt1", "gsdt2", "gsdt3"}:
                return
            time.sleep(0.2)
        raise AssertionError(f"the proxy does not route to all three replicas again: {seen}")


@pytest.fixture(scope="module")
def cluster() -> Iterator[Cluster]:
    frames = [p.read_bytes() for p in sorted(SEQUENCE.glob("*.jpg"))]
    assert len(frames) == 39
    with RedisServer() as redis_server:
        replicas = [Replica(f"gsdt{i}", redis_server.url, GSDT_INPUT_SIZE="512x384") for i in (1, 2, 3)]
        try:
            for replica in replicas:  # start all three, then wait: they load the model side by side
                replica.start()
            for replica in replicas:
                replica.wait_ready()
            proxy = HAProxy(replicas)
            checked = proxy.check()
            assert checked.returncode == 0, checked.stdout + checked.stderr
            with proxy:  # __enter__ starts it (once: a second haproxy would share the port and leak)
                yield Cluster(redis_server, replicas, proxy, frames)
        finally:
            for replica in replicas:
                replica.stop()


def connect_stream(cluster: Cluster, session_id: str) -> StreamClient | None:
    """A WebSocket to the session through the proxy (on_full=wait); None while the proxy has no replica for it."""
    try:
        return StreamClient.connect(cluster.proxy.url, session_id, on_full=OnFull.WAIT, open_timeout_s=5)
    except Exception:  # noqa: BLE001  # between replicas: the caller tries again
        time.sleep(0.1)
        return None


def post_frame(http: httpx.Client, session_id: str, index: int, jpeg: bytes) -> tuple[dict[str, Any], str, list[str]]:
    """POST one frame with its frame_index, retrying what a failover gives (no answer, 502/503/504, a 409
    session_conflict) until a replica answers it: (the result, the replica that answered, the failed attempts)."""
    failures: list[str] = []
    deadline = time.monotonic() + RETRY_S
    while True:
        assert time.monotonic() < deadline, f"frame {index} not answered in {RETRY_S} s: {failures}"
        try:
            response = http.post(f"/v1/sessions/{session_id}/frames", params={"frame_index": index}, content=jpeg,
                                 headers=JPEG)
        except httpx.TransportError as exc:
            failures.append(type(exc).__name__)
            time.sleep(0.1)
            continue
        if response.status_code in (502, 503, 504) or (
            response.status_code == 409 and response.json().get("error") == "session_conflict"
        ):
            failures.append(str(response.status_code))
            time.sleep(0.1)
            continue
        assert response.status_code == 200, response.text
        return response.json(), response.headers["x-gsdt-replica"], failures


def frames_processed(cluster: Cluster, session_id: str) -> int:
    info = httpx.get(f"{cluster.proxy.url}/v1/sessions/{session_id}", timeout=30)
    assert info.status_code == 200, info.text
    return int(info.json()["frames_processed"])


def assert_same_results(got: list[FrameResponse], expected: list[FrameResponse]) -> None:
    """Frames 1..39 in order, each with ``expected``'s tracks (ids included) and counts."""
    assert [r.frame_index for r in got] == list(range(1, 40))
    for result, want in zip(got, expected, strict=True):
        assert_same_tracks(result.tracks, want.tracks, atol=1e-3)
        assert (result.counts, result.count_events) == (want.counts, want.count_events), result.frame_index


def assert_same_as_reference(cluster: Cluster, got: list[FrameResponse]) -> None:
    assert_same_results(got, cluster.reference)
    assert sum(len(r.tracks) for r in cluster.reference) > 0, "the reference tracked nothing: the test would be void"
    assert sum(len(r.count_events) for r in cluster.reference) >= 2, "the reference counted nothing"


def _report(request: pytest.FixtureRequest, line: str) -> None:
    """A line on the terminal, past pytest's capture (the figures the README quotes come from here)."""
    reporter = request.config.pluginmanager.get_plugin("terminalreporter")
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    if reporter is None or capture is None:
        return
    with capture.global_and_fixture_disabled():
        reporter.write_line(line)


@pytest.fixture(scope="module")
def reference(cluster: Cluster, request: pytest.FixtureRequest) -> list[FrameResponse]:
    """The clip through the proxy without a kill; prints what the snapshots cost."""
    with httpx.Client(base_url=cluster.proxy.url, timeout=60) as http:
        session_id = http.post("/v1/sessions", json=SESSION).json()["session_id"]
        answered = [post_frame(http, session_id, i, jpeg) for i, jpeg in enumerate(cluster.frames, start=1)]
        assert {replica for _, replica, _ in answered} == {answered[0][1]}, "one session, one replica"
        assert all(not failures for _, _, failures in answered)
        cluster.reference = [FrameResponse.model_validate(body) for body, _, _ in answered]
        # what Redis holds for it, and what the write costs per frame
        key = f"gsdt:session:{session_id}"
        memory = cluster.redis.client().memory_usage(key)
        fields = cluster.redis.client().hgetall(key)
        store_ms = [r.timings_ms["store"] for r in cluster.reference]
        total_ms = [r.timings_ms["total"] for r in cluster.reference]
        line = (
            f"\nsession store cost (TUD-Stadtmitte, 39 frames, light model at 512x384): Redis MEMORY USAGE "
            f"{memory} bytes for the session (state {len(fields[b'state'])} B, fields {len(fields[b'meta'])} B); "
            f"snapshot write per frame: mean {statistics.mean(store_ms):.2f} ms, median "
            f"{statistics.median(store_ms):.2f} ms, max {max(store_ms):.2f} ms (frame total median "
            f"{statistics.median(total_ms):.1f} ms)"
        )
        _report(request, line)
        assert memory is not None and memory > len(fields[b"state"])
        assert frames_processed(cluster, session_id) == 39
        http.delete(f"/v1/sessions/{session_id}")
    return cluster.reference


def test_rest_stream_survives_the_replica_holding_it_killed(
    cluster: Cluster, reference: list[FrameResponse], request: pytest.FixtureRequest
) -> None:
    with httpx.Client(base_url=cluster.proxy.url, timeout=60) as http:
        created = http.post("/v1/sessions", json=SESSION)
        assert created.status_code == 201
        session_id = created.json()["session_id"]
        got: list[FrameResponse] = []
        for index in range(1, KILL_AT):
            body, holder, failures = post_frame(http, session_id, index, cluster.frames[index - 1])
            assert not failures
            got.append(FrameResponse.model_validate(body))
        victim = cluster.replica(holder)
        # frame KILL_AT in flight, and the replica holding the session killed while it works on it
        in_flight: dict[str, Any] = {}
        sender = threading.Thread(
            target=lambda: in_flight.update(
                zip(("body", "replica", "failures"),
                    post_frame(http, session_id, KILL_AT, cluster.frames[KILL_AT - 1]), strict=True)
            )
        )
        sender.start()
        time.sleep(0.01)  # a frame takes ~30 ms here: the kill lands while it is being decoded or tracked
        victim.kill()
        sender.join(RETRY_S + 10)
        assert in_flight, "the frame in flight at the kill was never answered"
        got.append(FrameResponse.model_validate(in_flight["body"]))
        answered_by = [(KILL_AT, in_flight["replica"], in_flight["failures"])]
        for index in range(KILL_AT + 1, 40):
            body, replica, failures = post_frame(http, session_id, index, cluster.frames[index - 1])
            answered_by.append((index, replica, failures))
            got.append(FrameResponse.model_validate(body))
        # the client saw the crash (no answer, 502 or 503) on the frame in flight -- or, where that frame was
        # answered just before the kill, on the next one -- and retried it until another replica answered; the
        # session then stays on that replica
        first = next(i for i, (_, replica, _) in enumerate(answered_by) if replica != victim.name)
        assert first <= 1, answered_by
        if first == 0:  # the frame in flight failed for the client and was retried (a later one may have moved
            # without a failure: HAProxy redispatches a connection the dead replica refuses)
            assert answered_by[0][2], f"frame {KILL_AT} moved without the client seeing a failure"
        successor = cluster.replica(answered_by[first][1])
        assert {replica for _, replica, _ in answered_by[first:]} == {successor.name}
        moved = got[answered_by[first][0] - 1]
        _report(request, f"\nREST failover: {victim.name} killed with frame {KILL_AT} in flight; frame "
                f"{moved.frame_index} answered by {successor.name} after {answered_by[first][2]} "
                f"(replayed from the snapshot: {moved.replayed})")
        assert_same_as_reference(cluster, got)
        # each frame applied once: the tracker counted 39 steps (a frame applied twice would make it 40)
        assert frames_processed(cluster, session_id) == 39
        assert metrics(successor.url)["gsdt_store_loads_total"] >= 1
        assert http.delete(f"/v1/sessions/{session_id}").status_code == 204
        assert http.get(f"/v1/sessions/{session_id}").status_code == 404
        assert cluster.redis.client().exists(f"gsdt:session:{session_id}") == 0
    cluster.revive()


def test_websocket_stream_resumes_on_another_replica(
    cluster: Cluster, reference: list[FrameResponse], request: pytest.FixtureRequest
) -> None:
    with httpx.Client(base_url=cluster.proxy.url, timeout=60) as http:
        session_id = http.post("/v1/sessions", json=SESSION).json()["session_id"]
    got: dict[int, FrameResponse] = {}
    replayed: list[int] = []
    reconnects = 0
    in_flight_at_break: set[int] = set()
    victim: Replica | None = None
    next_index = 1
    deadline = time.monotonic() + 120
    while next_index <= 39:
        assert time.monotonic() < deadline, f"the stream did not finish: at frame {next_index}"
        stream = connect_stream(cluster, session_id)
        if stream is None:
            continue
        try:
            with stream:
                # one frame in flight: the client resends from the frame after its last acknowledged one, which
                # the new replica either processes or, when the killed one had written it, replays
                while next_index <= 39:
                    stream.send(cluster.frames[next_index - 1], frame_index=next_index)
                    if next_index == KILL_AT and victim is None:
                        victim = cluster.holder(session_id)
                        time.sleep(0.05)
                        victim.kill()
                    message = stream.recv(timeout_s=60)
                    assert isinstance(message, FrameResponse), message
                    assert message.frame_index == next_index
                    if message.replayed:
                        replayed.append(next_index)
                    got[next_index] = message
                    next_index += 1
                stream.end()
                end = stream.recv(timeout_s=60)
                assert isinstance(end, StreamEnd) and end.last_frame_index == 39
        except (StreamClosed, TimeoutError, OSError):
            reconnects += 1
            in_flight_at_break.add(next_index)
            time.sleep(0.1)
    assert victim is not None and reconnects >= 1
    _report(request, f"\nWebSocket failover: {victim.name} killed with frame {KILL_AT} in flight; {reconnects} "
            f"reconnect(s); frames replayed from the snapshot: {replayed}")
    # only a frame in flight when the connection broke can have been answered twice (from the snapshot)
    assert set(replayed) <= in_flight_at_break
    assert_same_as_reference(cluster, [got[i] for i in range(1, 40)])
    assert frames_processed(cluster, session_id) == 39
    cluster.revive()


def test_websocket_stream_carries_on_through_a_rolling_restart(
    cluster: Cluster, reference: list[FrameResponse], request: pytest.FixtureRequest
) -> None:
    """SIGTERM (not a crash) to the replica holding a stream with 4 frames in flight: it answers what it received
    and closes 1012 with the frame to resume after; the client reconnects through the proxy and goes on. Nothing
    is lost and nothing is answered twice: no frame comes back replayed."""
    with httpx.Client(base_url=cluster.proxy.url, timeout=60) as http:
        session_id = http.post("/v1/sessions", json=SESSION).json()["session_id"]
    got: dict[int, FrameResponse] = {}
    closes: list[tuple[int | None, dict[str, Any]]] = []
    stopped: Replica | None = None

    def accept(message: object) -> None:
        assert isinstance(message, FrameResponse), message
        assert message.frame_index == max(got, default=0) + 1 and not message.replayed, (
            f"frame {message.frame_index} (replayed: {message.replayed}) after {max(got, default=0)}; "
            f"closes {closes}; the stopped replica's log ends:\n"
            f"{stopped.output()[-4000:] if stopped is not None else ''}")
        got[message.frame_index] = message

    deadline = time.monotonic() + 120
    while len(got) < 39:
        assert time.monotonic() < deadline, f"the stream did not finish: {sorted(got)[-1:]} answered"
        next_index = max(got, default=0) + 1  # after the last acknowledged frame
        stream = connect_stream(cluster, session_id)
        if stream is None:
            continue
        try:
            with stream:
                try:
                    sent = next_index - 1
                    while len(got) < 39:
                        while sent < 39 and sent - max(got, default=0) < 4:  # up to 4 frames in flight
                            sent += 1
                            stream.send(cluster.frames[sent - 1], frame_index=sent)
                            if sent == KILL_AT and stopped is None:
                                stopped = cluster.holder(session_id)
                                stopped.terminate()
                        accept(stream.recv(timeout_s=60))
                    stream.end()
                    end = stream.recv(timeout_s=60)
                    assert isinstance(end, StreamEnd) and end.last_frame_index == 39
                except StreamClosed:
                    # a send can meet the close before the results sent ahead of it are read (frame 16 once came
                    # back replayed on the new connection when they were not): those results count
                    for message in stream.remaining():
                        accept(message)
                    raise
        except StreamClosed as exc:
            closes.append((exc.code, json.loads(exc.reason) if exc.reason.startswith("{") else {}))
            time.sleep(0.1)
    assert stopped is not None
    drained = [reason for code, reason in closes if code == 1012 and "last_frame_index" in reason]
    assert drained, f"no drained close: {closes}"
    last = drained[0]["last_frame_index"]
    assert drained[0]["error"] == "shutting_down" and KILL_AT - 4 <= last <= 39
    _report(request, f"\nWebSocket rolling restart: {stopped.name} sent SIGTERM with frame {KILL_AT} sent and 4 in "
            f"flight; closes {[code for code, _ in closes]}, the drained one after frame {last}; no frame replayed")
    assert_same_as_reference(cluster, [got[i] for i in range(1, 40)])
    assert frames_processed(cluster, session_id) == 39
    assert stopped.wait_exit(30) == 0  # drained, then a clean exit
    cluster.revive()


@pytest.mark.parametrize("transport", ["ws", "rest"])
def test_gsdt_stream_carries_on_when_its_replica_goes(cluster: Cluster, tmp_path: Path, transport: str) -> None:
    """`gsdt stream` through the proxy, the replica holding its session stopped after 5 frames: over --ws sent
    SIGTERM (a rolling restart: the command reconnects and resends what was unanswered), over REST SIGKILLed (a
    crash: the command retries the frame). Either way it writes the rows of a run without it, byte for byte."""
    sample = SEQUENCE.parent
    flags = ["--ws", "--window", "4"] if transport == "ws" else []

    def stream(out: Path) -> subprocess.Popen[str]:
        return subprocess.Popen(
            [sys.executable, "-m", "service.cli", "stream", str(sample), "--url", cluster.proxy.url, *flags,
             "-o", str(out), "--no-progress"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )

    plain = stream(tmp_path / "plain.txt")
    output, _ = plain.communicate(timeout=120)
    assert plain.returncode == 0, output
    restarted = stream(tmp_path / "restarted.txt")
    stopped: Replica | None = None
    deadline = time.monotonic() + 60
    while stopped is None and time.monotonic() < deadline and restarted.poll() is None:
        for replica in cluster.replicas:
            if not replica.alive:
                continue
            listed = httpx.get(f"{replica.url}/v1/sessions", timeout=10).json()["sessions"]
            if any((s["streaming"] or transport == "rest") and s["frames_processed"] >= 5 for s in listed):
                stopped = replica
                if transport == "ws":
                    replica.terminate()
                else:
                    replica.kill()
                break
        time.sleep(0.02)
    output, _ = restarted.communicate(timeout=120)
    assert stopped is not None, "the stream ended before a replica could be stopped"
    assert restarted.returncode == 0, output
    if transport == "ws":
        assert "reconnecting" in output and "shutting_down" in output, output
        assert stopped.wait_exit(30) == 0
    assert (tmp_path / "restarted.txt").read_bytes() == (tmp_path / "plain.txt").read_bytes()
    assert len((tmp_path / "plain.txt").read_text().splitlines()) > 39  # people in most of the 39 frames
    cluster.revive()


def test_stream_frames_async_carries_on_through_a_rolling_restart(cluster: Cluster,
                                                                   reference: list[FrameResponse]) -> None:
    """``stream_frames_async`` through the proxy, 4 frames unanswered at a time, the replica holding the stream sent
    SIGTERM after 5 results: it reconnects after the 1012 and every frame comes once, in order, as in the run
    without the restart, the tracker having applied each once."""
    with httpx.Client(base_url=cluster.proxy.url, timeout=60) as http:
        session_id = http.post("/v1/sessions", json=SESSION).json()["session_id"]
    closes: list[int | None] = []
    stopped: list[Replica] = []

    async def run() -> list[FrameResponse]:
        got: list[FrameResponse] = []
        frames = enumerate(cluster.frames, start=1)
        async for message in stream_frames_async(cluster.proxy.url, session_id, frames, window=4,
                                                 on_reconnect=lambda closed, _: closes.append(closed.code)):
            if isinstance(message, StreamEnd):
                break
            assert isinstance(message, FrameResponse), message
            got.append(message)
            if len(got) == 5 and not stopped:
                stopped.append(await asyncio.to_thread(cluster.holder, session_id))
                stopped[0].terminate()
        return got

    got = asyncio.run(run())
    assert stopped and 1012 in closes, closes
    assert not any(r.replayed for r in got), [r.frame_index for r in got if r.replayed]
    assert_same_as_reference(cluster, got)
    assert frames_processed(cluster, session_id) == 39
    assert stopped[0].wait_exit(30) == 0
    cluster.revive()


PATCH_AT = 10  # the frame after which the session's thresholds are raised
RAISED = {"det_thresh": 0.5, "high_thresh": 0.5, "new_track_thresh": 0.6}


def _stream_patched_after(cluster: Cluster, http: httpx.Client, elsewhere: bool) -> tuple[list[FrameResponse],
                                                                                            set[str], str]:
    """The clip over REST through the proxy, the thresholds PATCHed after frame ``PATCH_AT`` through the proxy
    (to the replica holding the session) or, ``elsewhere``, straight to another replica: (the results, the
    replicas that answered frames, the session)."""
    session_id = http.post("/v1/sessions", json=SESSION).json()["session_id"]
    got, answered = [], set()
    for index, jpeg in enumerate(cluster.frames, start=1):
        body, replica, failures = post_frame(http, session_id, index, jpeg)
        assert not failures, failures
        got.append(FrameResponse.model_validate(body))
        answered.add(replica)
        if index == PATCH_AT:
            base = cluster.proxy.url
            if elsewhere:
                base = next(r.url for r in cluster.replicas if r.name not in answered)
            patched = httpx.patch(f"{base}/v1/sessions/{session_id}", json=RAISED, timeout=30)
            assert patched.status_code == 200, patched.text
            assert {k: patched.json()["options"][k] for k in RAISED} == RAISED
            # through the proxy it names the replica that answered; straight to one, it does not
            assert patched.headers.get("x-gsdt-replica") == (None if elsewhere else replica)
    return got, answered, session_id


@pytest.fixture(scope="module")
def patched_at_holder(cluster: Cluster) -> list[FrameResponse]:
    """The clip over REST with the thresholds PATCHed after frame ``PATCH_AT`` through the proxy (the holder)."""
    with httpx.Client(base_url=cluster.proxy.url, timeout=60) as http:
        expected, holders, _ = _stream_patched_after(cluster, http, elsewhere=False)
    assert len(holders) == 1
    return expected


def test_a_patch_sent_to_a_replica_not_holding_the_session_is_what_the_holder_goes_on_with(
        cluster: Cluster, reference: list[FrameResponse], patched_at_holder: list[FrameResponse]) -> None:
    """A PATCH that reaches a replica other than the one streaming the session (a client that bypasses the
    proxy, or a proxy that moved the id meanwhile): that replica loads the session from Redis, changes it and
    writes it back; the holder sees the newer version before its next frame and goes on from it. The frames'
    results are those of the same PATCH sent to the holder, and every frame is applied once."""
    with httpx.Client(base_url=cluster.proxy.url, timeout=60) as http:
        got, answered, session_id = _stream_patched_after(cluster, http, elsewhere=True)
    assert len(answered) == 1  # the frames stayed with the session's replica
    assert_same_results(got, patched_at_holder)
    tracked = [len(r.tracks) for r in got]
    unpatched = [len(r.tracks) for r in reference]
    assert tracked[:PATCH_AT] == unpatched[:PATCH_AT] and sum(tracked) < sum(unpatched)  # raised after frame 10
    info = httpx.get(f"{cluster.proxy.url}/v1/sessions/{session_id}", timeout=30).json()
    assert {k: info["options"][k] for k in RAISED} == RAISED and info["frames_processed"] == 39


def test_a_patch_elsewhere_costs_a_websocket_stream_one_reconnect_and_nothing_else(
        cluster: Cluster, reference: list[FrameResponse], patched_at_holder: list[FrameResponse]) -> None:
    """The same PATCH after frame 10, straight to another replica, while the session streams over a WebSocket
    (one frame unanswered at a time): the stream holds its session attached, so its next frame meets the newer
    version only when it writes its snapshot, a 409: the stream is closed 4409 with that frame unanswered, the
    SDK reconnects (the session's replica loads the patched one) and sends it again. The results are those of
    the PATCH sent to the holder, every frame applied once."""
    with httpx.Client(base_url=cluster.proxy.url, timeout=60) as http:
        session_id = http.post("/v1/sessions", json=SESSION).json()["session_id"]
    closes: list[int | None] = []

    async def run() -> list[FrameResponse]:
        got: list[FrameResponse] = []
        async for message in stream_frames_async(cluster.proxy.url, session_id, enumerate(cluster.frames, start=1),
                                                 window=1, on_reconnect=lambda closed, _: closes.append(closed.code)):
            if isinstance(message, StreamEnd):
                break
            assert isinstance(message, FrameResponse), message
            got.append(message)
            if message.frame_index == PATCH_AT:
                holder = await asyncio.to_thread(cluster.holder, session_id)
                other = next(r for r in cluster.replicas if r is not holder)
                async with httpx.AsyncClient(timeout=30) as http:
                    patched = await http.patch(f"{other.url}/v1/sessions/{session_id}", json=RAISED)
                assert patched.status_code == 200, patched.text
        return got

    got = asyncio.run(run())
    assert closes == [4409], closes
    assert not any(r.replayed for r in got)
    assert_same_results(got, patched_at_holder)
    assert sum(len(r.tracks) for r in got) < sum(len(r.tracks) for r in reference)
    assert frames_processed(cluster, session_id) == 39


def _session_held_by(http: httpx.Client, name: str) -> str:
    """A new session whose requests the proxy's hash sends to replica ``name`` (each new id: one in three)."""
    for _ in range(60):
        session_id = http.post("/v1/sessions", json=SESSION).json()["session_id"]
        if http.get(f"/v1/sessions/{session_id}").headers.get("x-gsdt-replica") == name:
            return session_id
        http.delete(f"/v1/sessions/{session_id}")
    raise AssertionError(f"60 new sessions and none routed to {name}")


def test_a_stream_still_busy_when_the_drain_times_out_loses_nothing(
    cluster: Cluster, reference: list[FrameResponse], request: pytest.FixtureRequest
) -> None:
    """The other way a drain ends: the replica holding a stream, restarted with ``GSDT_DRAIN_TIMEOUT_S=0``, is sent
    SIGTERM with 4 frames unanswered. It does not wait for them: the stream is closed 1012 at once with the last
    frame it has a result for, the frames after it are resent to another replica, and the one the worker was
    busy with when the close came (written to Redis, its result never sent) may come back replayed. Every frame
    comes once, in order, as in the run without the restart, and the tracker applied each once."""
    impatient = cluster.replica("gsdt3")
    impatient.terminate()
    assert impatient.wait_exit(30) == 0
    impatient.env["GSDT_DRAIN_TIMEOUT_S"] = "0"
    try:
        cluster.revive()
        with httpx.Client(base_url=cluster.proxy.url, timeout=60) as http:
            session_id = _session_held_by(http, impatient.name)
        closes: list[tuple[int | None, str]] = []
        stopped = False

        async def run() -> list[FrameResponse]:
            nonlocal stopped
            got: list[FrameResponse] = []
            frames = enumerate(cluster.frames, start=1)
            async for message in stream_frames_async(
                    cluster.proxy.url, session_id, frames, window=4,
                    on_reconnect=lambda closed, _: closes.append((closed.code, closed.reason))):
                if isinstance(message, StreamEnd):
                    break
                assert isinstance(message, FrameResponse), message
                got.append(message)
                if len(got) == 5 and not stopped:  # at once: the frames sent after it are still unanswered
                    impatient.terminate()
                    stopped = True
            return got

        got = asyncio.run(run())
        assert stopped and [code for code, _ in closes][:1] == [1012], closes
        assert impatient.wait_exit(30) == 0
        log = impatient.output()  # the stream it held was closed by the timeout, not after its frames
        assert "1 stream(s) were still busy after 0 s and were closed" in log, log[-3000:]
        last = json.loads(closes[0][1])["last_frame_index"]
        assert 5 <= last < 39, closes
        replayed = [r.frame_index for r in got if r.replayed]
        _report(request, f"\nWebSocket drain timeout: {impatient.name} (GSDT_DRAIN_TIMEOUT_S=0) sent SIGTERM after 5 "
                f"results; closed 1012 at once after frame {last}; frames replayed from the snapshot: {replayed}")
        assert replayed in ([], [last + 1]), replayed
        assert_same_as_reference(cluster, got)
        assert frames_processed(cluster, session_id) == 39
    finally:
        impatient.env.pop("GSDT_DRAIN_TIMEOUT_S")
        impatient.terminate()
        impatient.wait_exit(30)
        cluster.revive()


def test_redis_killed_and_restarted_mid_stream(cluster: Cluster, reference: list[FrameResponse]) -> None:
    with httpx.Client(base_url=cluster.proxy.url, timeout=60) as http:
        session_id = http.post("/v1/sessions", json=SESSION).json()["session_id"]
        got: list[FrameResponse] = []
        for index in range(1, 11):
            body, holder, _ = post_frame(http, session_id, index, cluster.frames[index - 1])
            got.append(FrameResponse.model_validate(body))
        cluster.redis.kill()
        for index in range(11, 21):  # served from memory by the replica that holds it
            body, replica, failures = post_frame(http, session_id, index, cluster.frames[index - 1])
            assert not failures and replica == holder
            assert "store" not in body["timings_ms"]  # no snapshot written
            got.append(FrameResponse.model_validate(body))
        for replica in cluster.replicas:  # degraded, still ready: the balancer keeps every replica
            deadline = time.monotonic() + 10  # each replica's watcher pings every 0.2 s
            while True:
                ready = httpx.get(f"{replica.url}/readyz", timeout=10)
                assert ready.status_code == 200
                body = ready.json()
                if body["degraded"] or time.monotonic() > deadline:
                    break
                time.sleep(0.05)
            assert body["ready"] is True and body["degraded"] is True and body["store"] == "down"
            assert any("session store" in reason for reason in body["reasons"])
            counts = metrics(replica.url)
            assert counts["gsdt_store_up"] == 0
            # the watcher's ping or a frame's write noticed first
            assert sum(v for k, v in counts.items() if k.startswith("gsdt_store_errors_total")) >= 1
        # a session that this replica does not hold cannot be had meanwhile: a clear 503, not a wrong 404
        other = next(r for r in cluster.replicas if r.name != holder)
        missing = httpx.get(f"{other.url}/v1/sessions/{session_id}", timeout=10)
        assert missing.status_code == 503 and missing.json()["error"] == "store_unavailable"
        cluster.redis.start()  # same port, empty (no persistence)
        deadline = time.monotonic() + 30
        while httpx.get(f"{cluster.replica(holder).url}/readyz", timeout=10).json()["degraded"]:
            assert time.monotonic() < deadline, "the replica did not see Redis back"
            time.sleep(0.1)
        # the watcher wrote the skipped snapshot back, and frames write theirs again
        key = f"gsdt:session:{session_id}"
        deadline = time.monotonic() + 10
        while not cluster.redis.client().exists(key):
            assert time.monotonic() < deadline, "the session's snapshot was not written back"
            time.sleep(0.05)
        for index in range(21, 31):
            body, replica, _ = post_frame(http, session_id, index, cluster.frames[index - 1])
            assert "store" in body["timings_ms"]
            got.append(FrameResponse.model_validate(body))
        # and the resumed snapshots are real: kill the holder, another replica carries on from them
        cluster.replica(holder).kill()
        for index in range(31, 40):
            body, replica, _ = post_frame(http, session_id, index, cluster.frames[index - 1])
            assert replica != holder
            got.append(FrameResponse.model_validate(body))
        assert_same_as_reference(cluster, got)
        assert frames_processed(cluster, session_id) == 39
    cluster.revive()
