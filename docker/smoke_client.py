"""The client side of docker/smoke.sh: drives a running gsdt service from the host (httpx and websockets).

    python docker/smoke_client.py --url http://127.0.0.1:8000 --frames tests/data/MOT17-05-FRCNN/img1 \
        [--expect-ids] [--bench 30] [--stop-cmd "podman stop -t 10 NAME"]

1. waits for ``/readyz`` (``--ready-timeout``);
2. one session over REST: every frame posted as ``image/jpeg``; each response must have the documented structure
   (``frame_index`` counting from 1, ``tracks`` of ``{track_id, box[4], score, state}``);
3. one session over the WebSocket: the same frames in lock step, one JSON result per frame, in order, then
   ``{"type": "end"}``; REST and WebSocket must give the same ids and boxes (same model, same frames);
4. with ``--expect-ids`` (the bundled model is inside) the frames must give at least one track id;
5. ``--bench N``: the latency of one frame over REST (keep-alive connection) and over the WebSocket, N frames
   each after a warm-up, median and p90 in ms, printed as ``latency ...`` lines;
6. ``--stop-cmd``: a frame is posted and, while it is in flight, the command stops the server; the frame must
   still get its full 200 answer (graceful shutdown), and the command must finish within ``--stop-timeout``.
Exits non-zero with a ``smoke: FAIL`` line at the first problem.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
from websockets.sync.client import connect as ws_connect

STATES = {"tracked", "tentative"}  # api_schemas.TrackState


class SmokeFailure(Exception):
    pass


def log(message: str) -> None:
    print(f"smoke: {message}", flush=True)


def check(condition: bool, message: str) -> None:
    if not condition:
        raise SmokeFailure(message)


def wait_ready(client: httpx.Client, timeout_s: float) -> float:
    start = time.monotonic()
    last = "no answer"
    while time.monotonic() - start < timeout_s:
        try:
            r = client.get("/readyz", timeout=2.0)
            if r.status_code == 200 and r.json().get("ready") is True:
                return time.monotonic() - start
            last = f"HTTP {r.status_code} {r.text[:200]}"
        except httpx.HTTPError as exc:
            last = f"{type(exc).__name__}: {exc}"
        time.sleep(0.5)
    raise SmokeFailure(f"/readyz not ready after {timeout_s:.0f} s (last: {last})")


def check_result(result: dict[str, Any], expected_index: int, where: str) -> list[tuple[int, tuple[float, ...]]]:
    """The documented structure of one frame result; returns its (track_id, box) pairs."""
    check(isinstance(result, dict), f"{where}: result is not a JSON object: {result!r}")
    check(result.get("frame_index") == expected_index,
          f"{where}: frame_index {result.get('frame_index')!r}, expected {expected_index}")
    tracks = result.get("tracks")
    if not isinstance(tracks, list):
        raise SmokeFailure(f"{where}: 'tracks' is not a list: {tracks!r}")
    out = []
    for t in tracks:
        check(isinstance(t, dict) and {"track_id", "box", "score", "state"} <= set(t),
              f"{where}: track without track_id/box/score/state: {t!r}")
        check(isinstance(t["track_id"], int), f"{where}: track_id not an int: {t!r}")
        box = t["box"]
        check(isinstance(box, list) and len(box) == 4 and all(isinstance(v, (int, float)) for v in box),
              f"{where}: box is not [x1, y1, x2, y2]: {t!r}")
        check(box[2] >= box[0] and box[3] >= box[1], f"{where}: box with x2 < x1 or y2 < y1: {t!r}")
        check(isinstance(t["score"], (int, float)), f"{where}: score not a number: {t!r}")
        check(t["state"] in STATES, f"{where}: state not one of {sorted(STATES)}: {t!r}")
        out.append((t["track_id"], tuple(round(float(v), 2) for v in box)))
    return out


SESSION_OPTIONS: dict[str, Any] = {}


def new_session(client: httpx.Client) -> str:
    r = client.post("/v1/sessions", json=SESSION_OPTIONS) if SESSION_OPTIONS else client.post("/v1/sessions")
    check(r.status_code == 201, f"POST /v1/sessions: HTTP {r.status_code} {r.text[:300]}")
    sid = r.json().get("session_id")
    check(isinstance(sid, str) and bool(sid), f"POST /v1/sessions: no session_id in {r.text[:300]}")
    return sid


def post_frame(client: httpx.Client, sid: str, jpeg: bytes) -> dict[str, Any]:
    r = client.post(f"/v1/sessions/{sid}/frames", content=jpeg, headers={"Content-Type": "image/jpeg"})
    check(r.status_code == 200, f"POST frames: HTTP {r.status_code} {r.text[:300]}")
    return r.json()


def ws_url(base: str, sid: str) -> str:
    scheme = "wss" if base.startswith("https") else "ws"
    return f"{scheme}://{base.split('://', 1)[1].rstrip('/')}/v1/sessions/{sid}/stream"


def run_rest(client: httpx.Client, frames: list[bytes]) -> list[list[tuple[int, tuple[float, ...]]]]:
    sid = new_session(client)
    results = []
    for i, jpeg in enumerate(frames, 1):
        results.append(check_result(post_frame(client, sid, jpeg), i, f"REST frame {i}"))
    client.delete(f"/v1/sessions/{sid}")
    return results


def run_ws(client: httpx.Client, base: str, frames: list[bytes]) -> list[list[tuple[int, tuple[float, ...]]]]:
    sid = new_session(client)
    results = []
    with ws_connect(ws_url(base, sid), max_size=None, open_timeout=10) as ws:
        for i, jpeg in enumerate(frames, 1):
            ws.send(jpeg)
            message = ws.recv(timeout=60)
            if not isinstance(message, str):
                raise SmokeFailure(f"WebSocket frame {i}: expected a JSON text result, got binary")
            result = json.loads(message)
            check(result.get("type", "result") == "result", f"WebSocket frame {i}: not a result: {message[:300]}")
            check(not result.get("dropped_frames"), f"WebSocket frame {i}: frames dropped in lock step: {result}")
            results.append(check_result(result, i, f"WebSocket frame {i}"))
        ws.send(json.dumps({"type": "end"}))
        end = json.loads(ws.recv(timeout=30))
        check(end.get("type") == "end" and end.get("frames_processed") == len(frames),
              f"WebSocket end: expected type=end with frames_processed={len(frames)}, got {end}")
    client.delete(f"/v1/sessions/{sid}")
    return results


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def bench(client: httpx.Client, base: str, frames: list[bytes], n: int, warmup: int = 3) -> None:
    def summary(kind: str, ms: list[float], server_ms: list[float]) -> None:
        log(f"latency {kind}: median {statistics.median(ms):.1f} ms, p90 {percentile(ms, 0.9):.1f} ms "
            f"over {len(ms)} frames (server-side total median {statistics.median(server_ms):.1f} ms)")

    def server_total(result: dict[str, Any]) -> float:
        timings = result.get("timings_ms") or {}
        return float(timings.get("total", sum(timings.values())))

    sid = new_session(client)
    ms, server = [], []
    for i in range(warmup + n):
        jpeg = frames[i % len(frames)]
        t0 = time.perf_counter()
        result = post_frame(client, sid, jpeg)
        if i >= warmup:
            ms.append((time.perf_counter() - t0) * 1000.0)
            server.append(server_total(result))
    client.delete(f"/v1/sessions/{sid}")
    summary("REST", ms, server)

    sid = new_session(client)
    ms, server = [], []
    with ws_connect(ws_url(base, sid), max_size=None) as ws:
        for i in range(warmup + n):
            t0 = time.perf_counter()
            ws.send(frames[i % len(frames)])
            result = json.loads(ws.recv(timeout=60))
            if i >= warmup:
                ms.append((time.perf_counter() - t0) * 1000.0)
                server.append(server_total(result))
        ws.send(json.dumps({"type": "end"}))
        ws.recv(timeout=30)
    client.delete(f"/v1/sessions/{sid}")
    summary("WebSocket", ms, server)


def stop_with_frame_in_flight(client: httpx.Client, frames: list[bytes], stop_cmd: str, timeout_s: float) -> None:
    sid = new_session(client)
    post_frame(client, sid, frames[0])  # the model is warm: the next frame's time is the steady one
    outcome: dict[str, Any] = {}
    sent = threading.Event()

    class Marking(httpx.ByteStream):
        def __iter__(self) -> Iterator[bytes]:
            yield from super().__iter__()
            sent.set()  # the whole body has been handed to the socket: the frame is in flight

    def in_flight() -> None:
        try:
            r = client.post(f"/v1/sessions/{sid}/frames", content=Marking(frames[1]),
                            headers={"Content-Type": "image/jpeg", "Content-Length": str(len(frames[1]))})
            outcome["status"], outcome["body"] = r.status_code, r.text
        except httpx.HTTPError as exc:
            outcome["error"] = f"{type(exc).__name__}: {exc}"
        finally:
            outcome["done_at"] = time.monotonic()

    thread = threading.Thread(target=in_flight, daemon=True)
    thread.start()
    check(sent.wait(10), "the in-flight frame was never sent")
    stop_at = time.monotonic()
    log(f"stopping the server with a frame in flight: {stop_cmd}")
    proc = subprocess.run(shlex.split(stop_cmd), capture_output=True, text=True, timeout=timeout_s + 30)
    stop_s = time.monotonic() - stop_at
    thread.join(30)
    check(proc.returncode == 0, f"stop command failed ({proc.returncode}): {proc.stderr.strip()}")
    check("error" not in outcome, f"the frame in flight at SIGTERM was lost: {outcome.get('error')}")
    check(outcome.get("status") == 200, f"the frame in flight at SIGTERM got HTTP {outcome.get('status')}: "
                                        f"{str(outcome.get('body'))[:300]}")
    check_result(json.loads(outcome["body"]), 2, "frame in flight at SIGTERM")
    answered_after = outcome["done_at"] - stop_at
    log(f"frame in flight at SIGTERM answered 200 ({answered_after * 1000:.0f} ms after the stop began)")
    check(stop_s < timeout_s, f"stopping took {stop_s:.1f} s (limit {timeout_s:.0f} s)")
    log(f"server stopped in {stop_s:.1f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", required=True)
    parser.add_argument("--frames", type=Path, required=True, help="folder of JPEG frames, in name order")
    parser.add_argument("--n", type=int, default=6, help="frames per session (default 6)")
    parser.add_argument("--expect-ids", action="store_true", help="require at least one track id")
    parser.add_argument("--ready-timeout", type=float, default=180.0)
    parser.add_argument("--bench", type=int, default=0, metavar="N", help="latency over N frames per transport")
    parser.add_argument("--stop-cmd", default=None, help="command that stops the server (run with a frame in flight)")
    parser.add_argument("--stop-timeout", type=float, default=10.0)
    parser.add_argument("--only-stop", action="store_true", help="skip the REST/WebSocket checks, only --stop-cmd")
    parser.add_argument("--det-thresh", type=float, default=None, help="session detection threshold")
    parser.add_argument("--api-key", default=None)
    args = parser.parse_args(argv)

    paths = sorted(args.frames.glob("*.jpg"))[: args.n]
    if not paths:
        log(f"FAIL no *.jpg frames in {args.frames}")
        return 2
    frames = [p.read_bytes() for p in paths]
    if args.det_thresh is not None:
        SESSION_OPTIONS["det_thresh"] = args.det_thresh
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
    try:
        with httpx.Client(base_url=args.url, timeout=60.0, headers=headers) as client:
            log(f"/readyz ready after {wait_ready(client, args.ready_timeout):.1f} s")
            if not args.only_stop:
                rest = run_rest(client, frames)
                ids = sorted({tid for frame in rest for tid, _ in frame})
                log(f"REST: {len(rest)} frames, tracks per frame {[len(f) for f in rest]}, ids {ids}")
                ws = run_ws(client, args.url, frames)
                log(f"WebSocket: {len(ws)} frames, tracks per frame {[len(f) for f in ws]}")
                check(ws == rest, "REST and WebSocket sessions on the same frames disagree:\n"
                                  f"  REST {rest}\n  WS   {ws}")
                log("REST and WebSocket results are identical")
                if args.expect_ids:
                    check(bool(ids), "the model found no track on real frames")
                    log(f"track ids come back: {ids}")
                else:
                    log("ids may be empty (random weights): checked the response structure only")
                if args.bench:
                    bench(client, args.url, frames, args.bench)
            if args.stop_cmd:
                stop_with_frame_in_flight(client, frames, args.stop_cmd, args.stop_timeout)
    except SmokeFailure as exc:
        log(f"FAIL {exc}")
        return 1
    log("client checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
