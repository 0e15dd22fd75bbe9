#!/usr/bin/env bash
# One frame's latency from the host: the service in the container against `gsdt serve` run directly.
#
#   docker/latency.sh IMAGE [--frames N] [--rounds R]
#
# Same weights (the bundled model, else one randomly initialised checkpoint for both), same settings, one server
# at a time, alternating container / host for R rounds (default 2) of N frames (default 20) per transport, each
# after a warm-up; prints docker/smoke_client.py's `latency` lines per round and the medians over the rounds.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
ROOT=$(cd "$HERE/.." && pwd)
# shellcheck source=docker/engine.sh
. "$HERE/engine.sh"
IMAGE=
N=20
ROUNDS=2
while [ $# -gt 0 ]; do
    case "$1" in
        --frames) N=$2; shift ;;
        --rounds) ROUNDS=$2; shift ;;
        -*) echo "latency.sh: unknown option $1" >&2; exit 2 ;;
        *) IMAGE=$1 ;;
    esac
    shift
done
[ -n "$IMAGE" ] || { echo "usage: docker/latency.sh IMAGE [--frames N] [--rounds R]" >&2; exit 2; }
detect_engine
PY=${PYTHON:-$ROOT/.venv/bin/python}
FRAMES=$ROOT/tests/data/MOT17-05-FRCNN/img1
WORK=$(mktemp -d /tmp/gsdt-latency.XXXXXX)
NAME=gsdt-latency-$$
HOST_PID=
cleanup() {
    [ -n "$HOST_PID" ] && kill "$HOST_PID" 2>/dev/null || true
    "${ENGINE_CMD[@]}" rm -f "$NAME" >/dev/null 2>&1 || true
    rm -rf "$WORK"
}
trap cleanup EXIT
PORT=$("$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')

weights_host=
weights_ctr=()
if ! "$PY" -c 'from gsdt_core.weights import DEFAULT_WEIGHTS as w; raise SystemExit(not w.is_file())'; then
    chmod 755 "$WORK"
    "$PY" - "$WORK/random_light.pt" <<'PY'
import sys, torch
from gsdt_core.config import light_config
from gsdt_core.models.checkpoint import save_checkpoint
from gsdt_core.models.factory import build_model
torch.manual_seed(0)
save_checkpoint(build_model(light_config()).eval(), sys.argv[1])
PY
    chmod 644 "$WORK/random_light.pt"
    weights_host=$WORK/random_light.pt
    weights_ctr=(-v "$WORK/random_light.pt:/models/w.pt:ro" -e GSDT_WEIGHTS=/models/w.pt)
    echo "latency: no bundled model: both servers load the same randomly initialised light checkpoint"
fi

bench() {  # $1: label
    "$PY" "$HERE/smoke_client.py" --url "http://127.0.0.1:$PORT" --frames "$FRAMES" --bench "$N" \
        | grep 'latency' | sed "s/^smoke: /latency: $1 /" | tee -a "$WORK/results"
}

for round in $(seq "$ROUNDS"); do
    "${ENGINE_CMD[@]}" run -d --name "$NAME" "${RUN_OPTS[@]}" -e GSDT_PORT="$PORT" -e GSDT_LOG_LEVEL=warning \
        "${weights_ctr[@]}" "$IMAGE" 2> >(grep -v 'unable to get systemd connection' >&2) >/dev/null
    bench "round $round container:" || { "${ENGINE_CMD[@]}" logs "$NAME" 2>&1 | tail -20 >&2; exit 1; }
    "${ENGINE_CMD[@]}" stop -t 10 "$NAME" >/dev/null 2>&1
    "${ENGINE_CMD[@]}" rm -f "$NAME" >/dev/null 2>&1

    env GSDT_PORT="$PORT" GSDT_LOG_LEVEL=warning ${weights_host:+GSDT_WEIGHTS="$weights_host"} \
        "$ROOT/.venv/bin/gsdt" serve > "$WORK/host.log" 2>&1 &
    HOST_PID=$!
    bench "round $round host:     " || { tail -20 "$WORK/host.log" >&2; exit 1; }
    kill -TERM "$HOST_PID"; wait "$HOST_PID" || true; HOST_PID=
done

"$PY" - "$WORK/results" <<'PY'
import re, statistics, sys
rows = {}
for line in open(sys.argv[1]):
    m = re.search(r"(container|host):\s+latency (REST|WebSocket): median ([\d.]+) ms.*server-side total median ([\d.]+)", line)
    if m:
        rows.setdefault((m.group(1), m.group(2)), []).append((float(m.group(3)), float(m.group(4))))
print("latency: medians over the rounds; 'outside the model' = round trip - the server's own total for the frame")
for transport in ("REST", "WebSocket"):
    out = []
    for where in ("container", "host"):
        trips = rows[(where, transport)]
        rt = statistics.median(t for t, _ in trips)
        overhead = statistics.median(t - s for t, s in trips)
        out.append(f"{where} {rt:6.1f} ms (outside the model {overhead:4.1f} ms)")
    print(f"latency: {transport:9s} " + " | ".join(out).replace("host", "gsdt serve on the host"))
PY
