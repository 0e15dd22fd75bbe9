# shellcheck shell=bash
# Sourced by docker/build.sh and docker/smoke.sh: picks the container engine and its flags.
#
# ENGINE: docker when a docker engine answers (`docker info`; a docker CLI without a daemon does not count), else
# podman. GSDT_ENGINE=docker|podman forces one.
# With podman, the flags this kind of host needs (runc: crun fails on hybrid cgroups; cgroupfs: no systemd; host
# network; explicit ulimits) are the defaults; GSDT_PODMAN_RUNTIME, GSDT_PODMAN_CGROUP_MANAGER and
# GSDT_PODMAN_NETWORK change them ("" leaves the engine's own default).

detect_engine() {
    if [ -n "${GSDT_ENGINE:-}" ]; then
        ENGINE=$GSDT_ENGINE
    elif command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1; then
        ENGINE=docker
    elif command -v podman >/dev/null 2>&1; then
        ENGINE=podman
    else
        echo "no container engine: neither a running docker engine (docker info) nor podman" >&2
        return 1
    fi
    ENGINE_CMD=("$ENGINE")
    BUILD_OPTS=()
    RUN_OPTS=()
    if [ "$ENGINE" = podman ]; then
        local runtime=${GSDT_PODMAN_RUNTIME-runc} cgroups=${GSDT_PODMAN_CGROUP_MANAGER-cgroupfs}
        local network=${GSDT_PODMAN_NETWORK-host}
        [ -n "$cgroups" ] && ENGINE_CMD+=(--cgroup-manager "$cgroups")
        [ -n "$runtime" ] && ENGINE_CMD+=(--runtime "$runtime")
        # --format docker: the OCI image format has no HEALTHCHECK (podman would drop it with a warning).
        BUILD_OPTS+=(--format docker --ulimit nofile=20000:20000 --ulimit nproc=4096:4096)
        RUN_OPTS+=(--ulimit nofile=20000:20000 --ulimit nproc=4096:4096)
        [ -n "$network" ] && RUN_OPTS+=(--network "$network")
    else
        RUN_OPTS+=(--network host)
    fi
}

# Image size in bytes (as the engine reports it).
image_size_bytes() {
    "${ENGINE_CMD[@]}" image inspect --format '{{.Size}}' "$1"
}

human_mb() {
    awk -v b="$1" 'BEGIN { printf "%.0f MB", b / 1000000 }'
}
