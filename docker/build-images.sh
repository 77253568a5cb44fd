#!/usr/bin/env bash
# `make images`: every image compose.yaml runs, tagged twinloop/{core,agent,router}:<tag>.
#   online  (a public base image can be pulled): python:3.11-slim-bookworm + PyPI + torch's CPU build;
#           the router is the public eclipse/zenoh image
#   offline (nothing can be pulled, as on an air-gapped machine): a Debian base from debootstrap, a
#           wheelhouse fetched on the host and served on loopback, and the project's Python router
# Environment:
#   TWINLOOP_IMAGES=online|offline   force a path (default auto)
#   TWINLOOP_IMAGE_TAG=T             the images' tag (default the project's version, which compose.yaml runs)
#   TWINLOOP_IMAGES_COLD=1           build from nothing: the first image without the layer cache, and a fresh
#                                    offline base image under its own tag (`make images-cold`: the check that a
#                                    cold build still works)
# One build at a time on this machine (the tags are the engine's, not the checkout's): a second waits for the
# first. Each build step is printed as it starts; a failed build prints its own last lines and exits 1.
# Ends with each image's build time and size.
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=$(python3 -c 'import tomllib; print(tomllib.load(open("pyproject.toml", "rb"))["project"]["version"])')
TAG=${TWINLOOP_IMAGE_TAG:-$VERSION}
COLD=${TWINLOOP_IMAGES_COLD:-0}
PY_BASE=${PY_BASE:-python:3.11-slim-bookworm}
ZENOH_IMAGE=${ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
OFFLINE_BASE=twinloop/base:bookworm
WHEEL_PORT=${TWINLOOP_WHEEL_PORT:-38947}   # fixed: it is part of the pip layer's cache key
MODE=${TWINLOOP_IMAGES:-auto}
LOCK=${TWINLOOP_IMAGES_LOCK:-/tmp/twinloop-images.lock}
LOCK_WAIT_S=3600                            # a cold build takes minutes; a lock held longer is a hung build
mkdir -p build/images-logs

exec 9>"$LOCK"
if ! flock -n 9; then
    echo "images: another image build holds $LOCK: waiting for it (at most $LOCK_WAIT_S s)"
    flock -w "$LOCK_WAIT_S" 9 || { echo "images: $LOCK still held after $LOCK_WAIT_S s" >&2; exit 1; }
fi

have() { docker image inspect "$1" >/dev/null 2>&1; }
pullable() { have "$1" || timeout 120 docker pull -q "$1" >/dev/null 2>&1; }
size() { docker image inspect -f '{{.Size}}' "$1" | awk '{printf "%.2f GB", $1/1e9}'; }

if [ "$MODE" = auto ]; then
    if pullable "$PY_BASE" && pullable "$ZENOH_IMAGE"; then MODE=online; else MODE=offline; fi
fi
cache=()
[ "$COLD" = 1 ] && cache=(--no-cache) && OFFLINE_BASE=twinloop/base:bookworm-$TAG
echo "images: $MODE path, tag $TAG$([ "$COLD" = 1 ] && echo ', cold (no layer cache)')"

steps() {  # the builder's step lines (classic "Step N/M : ...", BuildKit "#N [stage i/n] ..."), timed
    local t0=$SECONDS line
    while IFS= read -r line; do
        case $line in
        "Step "*|"#"[0-9]*" ["*) printf '    %4d s  %.120s\n' $((SECONDS - t0)) "$line" ;;
        esac
    done
}

build() {  # build TAG ARGS...
    local tag=$1 start=$SECONDS log
    shift
    log=build/images-logs/${tag//[\/:]/_}.log
    echo "  $tag: building (full log: $log)"
    # each --label is a step of its own for the classic builder: two, what the image is and which version
    local labels=(--label "org.opencontainers.image.title=${tag%%:*}" --label "org.opencontainers.image.version=$VERSION")
    if ! docker build "${cache[@]}" "${labels[@]}" "$@" -t "$tag" . 2>&1 | tee "$log" | steps; then
        echo "images: building $tag failed; its last lines:" >&2
        tail -40 "$log" >&2
        exit 1
    fi
    echo "  $tag: $((SECONDS - start)) s, $(size "$tag")"
    cache=()  # a cold build's later images reuse the stages its first one just built, as a warm build would
}

case "$MODE" in
online)
    build "twinloop/core:$TAG" -f docker/Dockerfile --target core --build-arg BASE_IMAGE="$PY_BASE"
    build "twinloop/agent:$TAG" -f docker/Dockerfile --target agent --build-arg BASE_IMAGE="$PY_BASE"
    build "twinloop/router:$TAG" -f docker/router.Dockerfile --build-arg ZENOH_IMAGE="$ZENOH_IMAGE"
    ;;
offline)
    if [ "$COLD" = 1 ] || ! have "$OFFLINE_BASE"; then
        start=$SECONDS
        echo "  $OFFLINE_BASE: debootstrap"
        docker/base-image.sh "$OFFLINE_BASE"
        echo "  $OFFLINE_BASE: $((SECONDS - start)) s"
    fi
    stamp=$(cat docker/requirements-*.txt docker/wheelhouse.py | cksum | cut -d' ' -f1)
    if [ "$(cat build/wheelhouse/.fetched 2>/dev/null)" != "$stamp" ]; then
        start=$SECONDS
        rm -rf build/wheelhouse
        python3 docker/wheelhouse.py fetch build/wheelhouse && echo "$stamp" > build/wheelhouse/.fetched
        echo "  wheelhouse: $((SECONDS - start)) s, $(du -sh build/wheelhouse | cut -f1)"
    fi
    python3 docker/wheelhouse.py serve "$WHEEL_PORT" build/wheelhouse >/dev/null 2>&1 &
    SERVER=$!
    trap 'kill $SERVER 2>/dev/null || true' EXIT
    for _ in $(seq 50); do
        python3 -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:$WHEEL_PORT/', timeout=1)" 2>/dev/null && break
        sleep 0.1
    done
    links="http://127.0.0.1:$WHEEL_PORT/core/ http://127.0.0.1:$WHEEL_PORT/torch/ http://127.0.0.1:$WHEEL_PORT/cuda/"
    args=(-f docker/Dockerfile --network host --build-arg BASE_IMAGE="$OFFLINE_BASE" --build-arg PIP_NO_INDEX=1
          --build-arg PIP_FIND_LINKS="$links")
    build "twinloop/core:$TAG" "${args[@]}" --target core
    build "twinloop/router:$TAG" "${args[@]}" --target router-python
    build "twinloop/agent:$TAG" "${args[@]}" --target agent
    ;;
*)
    echo "TWINLOOP_IMAGES must be auto, online or offline (got $MODE)" >&2
    exit 2
    ;;
esac
echo "images: every image built in $SECONDS s"
