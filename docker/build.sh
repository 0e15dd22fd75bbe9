#!/usr/bin/env bash
# Builds the gsdt CPU image with docker or podman (whichever works here) and prints its name as the last line.
#
#   docker/build.sh [--offline] [--tag NAME] [--base IMAGE] [--no-cache] [--keep-work]
#
#   (default)    BASE=python:3.11-slim from a registry, packages from the index (PyPI + PyTorch's CPU index),
#                the repository root as build context (see .dockerignore).
#   --offline    an air-gapped build: the base is made here (Debian bookworm minbase with python3, python3-venv
#                and ca-certificates, by mmdebstrap or else debootstrap; no apt lists, docs but the copyrights,
#                man pages or translations) and imported as $GSDT_BASE_TAG (localhost/gsdt-base:bookworm); every wheel
#                (docker/requirements.txt, trackeval, the torch CPU wheel) is prepared on the host into a
#                wheelhouse; the image is built from those alone (pip --no-index) with no network at all.
#   --base IMAGE use IMAGE as BASE (with --offline: no bootstrap, e.g. a base imported by an earlier run).
#   --tag NAME   the image name (default gsdt:local).
#   --no-cache   build every step afresh and keep no intermediate layers (CI).
#   --keep-work  keep the temporary work folder (/tmp/gsdt-build.*) for inspection.
# Environment: DEBIAN_MIRROR (default: the first Debian mirror in this host's apt sources), GSDT_BOOTSTRAP=mmdebstrap|debootstrap,
# PYTHON (the host python that prepares the wheelhouse; default the project's .venv), TORCH_INDEX_URL,
# REQUIRE_MODEL=1 (fail without the bundled model), GSDT_BASE_TAG (the name given to the base made by --offline),
# GSDT_ENGINE / GSDT_PODMAN_* (see docker/engine.sh).
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
ROOT=$(cd "$HERE/.." && pwd)
# shellcheck source=docker/engine.sh
. "$HERE/engine.sh"

TAG=gsdt:local
OFFLINE=0
BASE=
KEEP=0
NO_CACHE=0
while [ $# -gt 0 ]; do
    case "$1" in
        --offline) OFFLINE=1 ;;
        --tag) TAG=${2:?--tag needs a name}; shift ;;
        --tag=*) TAG=${1#--tag=} ;;
        --base) BASE=${2:?--base needs an image}; shift ;;
        --base=*) BASE=${1#--base=} ;;
        --keep-work) KEEP=1 ;;
        --no-cache) NO_CACHE=1 ;;
        -h|--help) sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "build.sh: unknown argument: $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

say() { echo "build: $*" >&2; }
detect_engine
if [ "$NO_CACHE" = 1 ]; then
    BUILD_OPTS+=(--no-cache)
    [ "$ENGINE" = podman ] && BUILD_OPTS+=(--layers=false)
fi
say "engine: ${ENGINE_CMD[*]}"
start=$(date +%s)
TORCH_INDEX_URL=${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
BUILD_ARGS=(--build-arg "REQUIRE_MODEL=${REQUIRE_MODEL:-0}" --build-arg "TORCH_INDEX_URL=$TORCH_INDEX_URL")
[ -f "$ROOT/gsdt_core/weights/gsdt_light.pt" ] || say "WARNING: no bundled model (gsdt_core/weights/gsdt_light.pt): the image will need GSDT_WEIGHTS"

if [ "$OFFLINE" = 0 ]; then
    [ -n "$BASE" ] && BUILD_ARGS+=(--build-arg "BASE=$BASE")
    net=()
    [ "$ENGINE" = podman ] && [ -n "${GSDT_PODMAN_NETWORK-host}" ] && net=(--network "${GSDT_PODMAN_NETWORK-host}")
    "${ENGINE_CMD[@]}" build "${BUILD_OPTS[@]}" "${net[@]}" "${BUILD_ARGS[@]}" -f "$ROOT/docker/Dockerfile" -t "$TAG" "$ROOT" >&2
else
    df_avail=$(df -Pk /tmp | awk 'NR == 2 { print int($4 / 1048576) }')
    [ "$df_avail" -ge 4 ] || { say "need about 4 GB free under /tmp, have ${df_avail} GB"; exit 1; }
    WORK=$(mktemp -d /tmp/gsdt-build.XXXXXX)
    cleanup() {
        if [ "$KEEP" = 1 ]; then say "work folder kept: $WORK"; else rm -rf "$WORK"; fi
    }
    trap cleanup EXIT
    CTX=$WORK/context
    mkdir -p "$CTX/docker" "$CTX/wheelhouse"

    if [ -z "$BASE" ]; then
        t0=$(date +%s)
        # The mirror this host's apt already uses (deb822 .sources or a classic sources.list), unless given.
        mirror=${DEBIAN_MIRROR:-$(awk '/^URIs:/ { print $2; exit }' /etc/apt/sources.list.d/*.sources 2>/dev/null || true)}
        [ -n "$mirror" ] || mirror=$(awk '/^deb / { print $2; exit }' /etc/apt/sources.list 2>/dev/null || true)
        [ -n "$mirror" ] || { say "no Debian mirror in /etc/apt sources: set DEBIAN_MIRROR"; exit 1; }
        pkgs=python3,python3-venv,ca-certificates
        # What a slim base leaves out: documentation (but the copyright files), man and info pages, translations.
        slim=(path-exclude=/usr/share/doc/* path-include=/usr/share/doc/*/copyright path-exclude=/usr/share/man/*
              path-exclude=/usr/share/info/* path-exclude=/usr/share/locale/* path-include=/usr/share/locale/locale.alias)
        tool=${GSDT_BOOTSTRAP:-$(command -v mmdebstrap >/dev/null && echo mmdebstrap || echo debootstrap)}
        command -v "$tool" >/dev/null || { say "$tool is missing (apt-get install mmdebstrap or debootstrap)"; exit 1; }
        say "base: $tool bookworm minbase ($pkgs) from $mirror"
        if [ "$tool" = mmdebstrap ]; then
            # mmdebstrap: the same minbase as debootstrap, with apt's parallel downloads and one dpkg run (~3x faster).
            # No Recommends (debootstrap installs none either); dpkg without fsync (a throwaway build root).
            mmopts=(--aptopt="APT::Install-Recommends \"false\"" --dpkgopt=force-unsafe-io)
            for opt in "${slim[@]}"; do mmopts+=("--dpkgopt=$opt"); done
            # merged /usr as debootstrap makes it (usr-is-merged), not the usrmerge package and its perl (~50 MB).
            hooks=/usr/share/mmdebstrap/hooks/merged-usr
            [ -d "$hooks" ] && mmopts+=("--hook-dir=$hooks")
            mmdebstrap --variant=minbase --mode=root --include="$pkgs" "${mmopts[@]}" \
                bookworm "$WORK/rootfs" "$mirror" > "$WORK/bootstrap.log" 2>&1 \
                || { tail -20 "$WORK/bootstrap.log" >&2; say "mmdebstrap failed"; exit 1; }
        else
            debootstrap --variant=minbase --include="$pkgs" bookworm "$WORK/rootfs" "$mirror" \
                > "$WORK/bootstrap.log" 2>&1 || { tail -20 "$WORK/bootstrap.log" >&2; say "debootstrap failed"; exit 1; }
            mkdir -p "$WORK/rootfs/etc/dpkg/dpkg.cfg.d"
            printf '%s\n' "${slim[@]}" > "$WORK/rootfs/etc/dpkg/dpkg.cfg.d/90-slim"
            # The same slimming after the fact, and no package caches or lists.
            rm -rf "$WORK"/rootfs/var/cache/apt/archives/*.deb "$WORK"/rootfs/var/cache/apt/*.bin \
                   "$WORK"/rootfs/var/lib/apt/lists/* "$WORK"/rootfs/usr/share/man/* "$WORK"/rootfs/usr/share/info/*
            find "$WORK/rootfs/usr/share/doc" -mindepth 1 ! -type d ! -name copyright -delete
            find "$WORK/rootfs/usr/share/locale" -mindepth 1 -maxdepth 1 ! -name locale.alias -exec rm -rf {} +
        fi
        BASE=${GSDT_BASE_TAG:-localhost/gsdt-base:bookworm}
        tar -C "$WORK/rootfs" -c . | "${ENGINE_CMD[@]}" import \
            --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
            --change 'CMD ["/bin/bash"]' - "$BASE" >/dev/null
        rm -rf "$WORK/rootfs"
        say "base: $BASE ($(human_mb "$(image_size_bytes "$BASE")"), $(( $(date +%s) - t0 )) s)"
    fi

    t0=$(date +%s)
    PY=${PYTHON:-$ROOT/.venv/bin/python}
    [ -x "$PY" ] || PY=python3
    links=()
    if ls /opt/wheels/torch-*+cpu-*.whl >/dev/null 2>&1; then
        links=(--find-links /opt/wheels)
    else
        links=(--extra-index-url "$TORCH_INDEX_URL")
    fi
    # Every pinned distribution as a wheel (pip wheel also builds the few published only as sdists).
    "$PY" -m pip wheel -q --no-deps "${links[@]}" -w "$CTX/wheelhouse" \
        -r "$ROOT/docker/requirements.txt" trackeval==1.3.0 2>&1 | grep -v 'is ignored: it is neither' >&2 || true
    n=$(find "$CTX/wheelhouse" -name '*.whl' | wc -l)
    want=$(( $(grep -c '^[A-Za-z0-9]' "$ROOT/docker/requirements.txt") + 1 ))
    [ "$n" -eq "$want" ] || { say "wheelhouse has $n wheels, expected $want"; exit 1; }
    say "wheelhouse: $n wheels, $(du -sh "$CTX/wheelhouse" | cut -f1), $(( $(date +%s) - t0 )) s"

    # The build context: the project's sources and the container files, nothing else.
    tar -C "$ROOT" --exclude=__pycache__ --exclude='*.pyc' -c pyproject.toml gsdt_core service api_schemas \
        $( [ -f "$ROOT/README.md" ] && echo README.md ) | tar -C "$CTX" -x
    cp "$ROOT"/docker/{Dockerfile,requirements.txt,healthcheck.py,image_check.py} "$CTX/docker/"
    BUILD_ARGS+=(--build-arg "BASE=$BASE" --build-arg WHEELHOUSE=wheelhouse)
    "${ENGINE_CMD[@]}" build "${BUILD_OPTS[@]}" --network none "${BUILD_ARGS[@]}" \
        -f "$CTX/docker/Dockerfile" -t "$TAG" "$CTX" >&2
fi

size=$(image_size_bytes "$TAG")
say "built $TAG in $(( $(date +%s) - start )) s, image size $(human_mb "$size")"
echo "$TAG"
