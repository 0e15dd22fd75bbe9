#!/usr/bin/env bash
# Smoke test of a built gsdt image against the running container, from the host.
#
#   docker/smoke.sh IMAGE [--bench N] [--port PORT] [--weights CHECKPOINT] [--det-thresh T]
#
# 1. inside the image: exactly one OpenCV (pip list), no gcc/cc or other build tools, not root (id -u), the whole
#    stack imports, whether the bundled model is there (docker/image_check.py);
# 2. starts the container as it is meant to run behind other apps (read-only root filesystem, a tmpfs /tmp, the
#    image's own user, settings from GSDT_* variables) and waits for /readyz; without a bundled model a
#    randomly initialised checkpoint is mounted and named by GSDT_WEIGHTS (ids may then be empty); --weights
#    mounts CHECKPOINT instead (a trained one: ids must come back); --det-thresh sets the sessions' threshold;
# 3. streams real frames (tests/data/MOT17-05-FRCNN/img1) over REST and over the WebSocket with the project's
#    python (httpx, websockets): the result structure always, the same results on both, ids when the bundled
#    model is inside (docker/smoke_client.py); --bench N adds the latency of one frame;
# 4. runs the image's HEALTHCHECK command; sends SIGUSR1 (every thread's stack in the container's log) and checks
#    that it still answers /readyz;
# 5. stops the container (SIGTERM) while a frame is in flight: the frame is answered, the container exits 0
#    within 10 s;
# 6. prints the image size.
# Environment: PYTHON (default the project's .venv), GSDT_ENGINE / GSDT_PODMAN_* (docker/engine.sh).
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
ROOT=$(cd "$HERE/.." && pwd)
# shellcheck source=docker/engine.sh
. "$HERE/engine.sh"

IMAGE=
BENCH=0
PORT=
WEIGHTS=
CLIENT_OPTS=()
while [ $# -gt 0 ]; do
    case "$1" in
        --bench) BENCH=${2:?--bench needs a count}; shift ;;
        --port) PORT=${2:?--port needs a number}; shift ;;
        --weights) WEIGHTS=${2:?--weights needs a checkpoint}; shift ;;
        --det-thresh) CLIENT_OPTS+=(--det-thresh "${2:?--det-thresh needs a value}"); shift ;;
        -h|--help) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        -*) echo "smoke.sh: unknown option $1" >&2; exit 2 ;;
        *) IMAGE=$1 ;;
    esac
    shift
done
[ -n "$IMAGE" ] || { echo "usage: docker/smoke.sh IMAGE [--bench N] [--port PORT] [--weights CHECKPOINT] [--det-thresh T]" >&2; exit 2; }
[ -z "$WEIGHTS" ] || [ -f "$WEIGHTS" ] || { echo "smoke.sh: no checkpoint $WEIGHTS" >&2; exit 2; }

say() { echo "smoke: $*"; }
fail() { echo "smoke: FAIL $*"; exit 1; }
detect_engine
PY=${PYTHON:-$ROOT/.venv/bin/python}
[ -x "$PY" ] || PY=python3
FRAMES=$ROOT/tests/data/MOT17-05-FRCNN/img1
[ -d "$FRAMES" ] || fail "no test frames at $FRAMES"
"${ENGINE_CMD[@]}" image inspect "$IMAGE" >/dev/null 2>&1 || fail "no image $IMAGE"
say "engine: ${ENGINE_CMD[*]}; image: $IMAGE"

NAME=gsdt-smoke-$$
WORK=$(mktemp -d /tmp/gsdt-smoke.XXXXXX)
cleanup() {
    "${ENGINE_CMD[@]}" rm -f "$NAME" >/dev/null 2>&1 || true
    rm -rf "$WORK"
}
trap cleanup EXIT

# One-off commands in the image: the image's user, no healthcheck timer.
in_image() {
    local hc=()
    [ "$ENGINE" = podman ] && hc=(--no-healthcheck)
    "${ENGINE_CMD[@]}" run --rm "${hc[@]}" "${RUN_OPTS[@]}" --entrypoint /bin/sh "$IMAGE" -c "$1"
}

# 1. Inside the image.
inside=$(in_image '
    echo "uid $(id -u) user $(id -un)"
    echo "opencv: $(pip list --format=freeze 2>/dev/null | grep -i "^opencv" | tr "\n" " ")"
    for tool in gcc cc; do command -v "$tool" >/dev/null 2>&1 && echo "build tool: $tool at $(command -v $tool)"; done
    python /opt/gsdt/image_check.py --stage final 2>/dev/null
') || { echo "$inside"; fail "checks inside the image"; }
echo "$inside" | sed 's/^/smoke:   /'
uid=$(echo "$inside" | awk '/^uid /{print $2}')
[ -n "$uid" ] && [ "$uid" != 0 ] || fail "the image runs as root (id -u = ${uid:-?})"
[ "$(echo "$inside" | grep '^opencv:' | wc -w)" = 2 ] && echo "$inside" | grep -q '^opencv: opencv-python-headless==' \
    || fail "expected exactly one OpenCV (opencv-python-headless) in pip list"
echo "$inside" | grep -q '^build tool:' && fail "build tools in the image"
say "inside the image: uid $uid (not root), one OpenCV (headless), no gcc/cc"

# 2. Start it.
if [ -z "$PORT" ]; then
    PORT=$("$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
fi
RUN_ARGS=(-d --name "$NAME" "${RUN_OPTS[@]}" --read-only --tmpfs /tmp -e GSDT_PORT="$PORT" -e GSDT_LOG_LEVEL=info)
EXPECT_IDS=()
if [ -n "$WEIGHTS" ]; then
    chmod 755 "$WORK"
    cp "$WEIGHTS" "$WORK/weights.pt" && chmod 644 "$WORK/weights.pt"
    RUN_ARGS+=(-v "$WORK/weights.pt:/models/weights.pt:ro" -e GSDT_WEIGHTS=/models/weights.pt)
    EXPECT_IDS=(--expect-ids)
    say "checkpoint $WEIGHTS mounted (GSDT_WEIGHTS): ids must come back"
elif echo "$inside" | grep -q 'image-check: ok   bundled model'; then
    EXPECT_IDS=(--expect-ids)
    say "bundled model inside: ids must come back"
else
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
    RUN_ARGS+=(-v "$WORK/random_light.pt:/models/random_light.pt:ro" -e GSDT_WEIGHTS=/models/random_light.pt)
    say "no bundled model: mounted a randomly initialised light checkpoint (GSDT_WEIGHTS); ids may be empty"
fi
t0=$(date +%s)
# podman without systemd logs an error about healthcheck timers on run and rm: known and harmless, filtered.
"${ENGINE_CMD[@]}" run "${RUN_ARGS[@]}" "$IMAGE" 2> >(grep -v 'unable to get systemd connection' >&2) >/dev/null
say "container $NAME started on port $PORT (pid 1: $("${ENGINE_CMD[@]}" exec "$NAME" cat /proc/1/cmdline | tr '\0' ' '))"

# 3. The client side: REST, WebSocket, ids, latency.
set +e
"$PY" "$HERE/smoke_client.py" --url "http://127.0.0.1:$PORT" --frames "$FRAMES" "${EXPECT_IDS[@]}" --bench "$BENCH" \
    "${CLIENT_OPTS[@]}"
rc=$?
set -e
logs_and_fail() {
    say "container logs:"; "${ENGINE_CMD[@]}" logs "$NAME" 2>&1 | tail -40 | sed 's/^/smoke:   | /'
    fail "$1 (container: $("${ENGINE_CMD[@]}" inspect --format '{{.State.Status}} {{.State.ExitCode}}' "$NAME" 2>&1))"
}
[ "$rc" = 0 ] || logs_and_fail "client checks (rc $rc)"

# 4. The image's HEALTHCHECK.
if [ "$ENGINE" = podman ]; then
    health=$("${ENGINE_CMD[@]}" healthcheck run "$NAME" 2>&1) || logs_and_fail "HEALTHCHECK: ${health:-unhealthy}"
    health=${health:-healthy}
else
    health=starting
    for _ in $(seq 60); do
        health=$(docker inspect --format '{{.State.Health.Status}}' "$NAME")
        [ "$health" = starting ] || break
        sleep 2
    done
    [ "$health" = healthy ] || logs_and_fail "HEALTHCHECK: $health"
fi
say "HEALTHCHECK: $health"
"${ENGINE_CMD[@]}" kill -s USR1 "$NAME" >/dev/null
dumped=0
for _ in $(seq 20); do
    dumps=$("${ENGINE_CMD[@]}" logs "$NAME" 2>&1 | grep -c 'most recent call first' || true)
    [ "$dumps" -ge 2 ] && { dumped=1; break; }
    sleep 0.5
done
[ "$dumped" = 1 ] || logs_and_fail "SIGUSR1: no thread stacks in the container's log"
"$PY" -c "import httpx, sys; sys.exit(httpx.get('http://127.0.0.1:$PORT/readyz', timeout=10).status_code != 200)" \
    || logs_and_fail "not ready after SIGUSR1"
say "SIGUSR1: $dumps thread stacks in the log, still ready"

# 5. SIGTERM with a frame in flight.
set +e
"$PY" "$HERE/smoke_client.py" --url "http://127.0.0.1:$PORT" --frames "$FRAMES" --only-stop \
    --stop-cmd "${ENGINE_CMD[*]} stop -t 10 $NAME" --stop-timeout 10
rc=$?
set -e
[ "$rc" = 0 ] || logs_and_fail "graceful stop (rc $rc)"
state=$("${ENGINE_CMD[@]}" inspect --format '{{.State.Status}} {{.State.ExitCode}}' "$NAME")
say "container logs (last lines):"
"${ENGINE_CMD[@]}" logs "$NAME" 2>&1 | tail -5 | sed 's/^/smoke:   | /'
read -r status code <<< "$state"
[ "$status" = exited ] || fail "container not exited after SIGTERM: $state"
[ "$code" = 0 ] || fail "container exited with $code after SIGTERM (expected 0)"
say "SIGTERM: exit code 0 within 10 s (container up $(( $(date +%s) - t0 )) s in all)"

# 6. Size.
size=$(image_size_bytes "$IMAGE")
say "image size: $(human_mb "$size") ($size bytes)"
say "passed"
